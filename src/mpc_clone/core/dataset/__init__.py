"""Expert demonstrations in HDF5: schema, crash-safe writer, reader, validation.

Schema (version 1), documented in ``docs/dataset.md``::

    /                      attrs: schema_version, robot_mjcf, robot_sha256, site, n_joints,
                                  actuation, control_period, expert_params (JSON), seed, profile,
                                  profile_params (JSON), episodes_planned, shard, package_version,
                                  created_at, complete; optional: robot_joints (JSON list, an
                                  explicit joint selection), robot_non_arm, stop_reasons (JSON),
                                  target_rejection (JSON), perturbation (JSON of the plant's
                                  PerturbationSpec, domain-randomised data only), task (JSON of
                                  the episodes' TaskSpec, moving tasks only: absent for reach)
    /robot_assets          uint8: JSON {name: {sha256, data (base64)}} of the model's mesh,
                           texture, height-field and skin files (absent when it uses none)
    /episodes/000042       one group per kept episode (6-digit zero-padded index)
        states   (T, 2n) float32   [q, qd] before the decision
        targets  (T, 3)  float32   Cartesian target
        actions  (T, n)  float32   MPC output u (the label)
        torques  (T, n)  float32   mean applied joint torque over the control period
        ee_pos   (T, 3)  float32   end-effector position before the decision
        valid    (T,)    bool      the MPC solved this step (training views keep only these)
        solve_time (T,)  float32   MPC wall time per step, s
        saturated  (T,)  int32     clamped (joint, substep) pairs in the period
        q_target (n,)    float64   the IK joint target of the episode
        disturbance (T, n) float64 optional: the offset-free expert's disturbance estimate that
                           each decision used (its observer's d); absent for every other expert
        predicted (T, 2n) float64 optional: the state that expert's MPC started from when it
                           assumes an actuation delay (the measured state carried through the
                           commands in flight); absent otherwise (it is the measured state)
        reference/       a moving task's reference (core/task.py; only in files with a task):
            positions (L, 3), joints (L, n), velocities (L, n), accelerations (L, n) float64
            per control step, L = T + 32 (read ahead by previews); attrs segments, lead_in, preview
        attrs: index, seed, ik_residual, ik_converged, reached, final_error, unstable, q0, qd0,
               stop_reason, stop_detail, stop_step, target_draws, target_rejected_{ik,contact,path}
    /skipped/000043        an episode the profile dropped (the paper keeps only reached ones):
        attrs: index, final_error, reason, stop_reason, ...  (no data; lets --resume skip it)

Crash safety: an episode is written under ``/_partial/<name>`` and moved into ``/episodes`` only
when all its datasets are written, then the file is flushed. A killed writer leaves complete
episodes and, at worst, a ``/_partial`` group that readers ignore and ``--resume`` deletes.

One module per job: :mod:`.schema` (names, fields, the episode record), :mod:`.writer` (the
header, crash-safe writing, resume checks), :mod:`.reader` (validation, reading).
"""

from mpc_clone.core.dataset.reader import (
    AGREE_ACROSS_FILES,
    DatasetInfo,
    episodes_without,
    header_task,
    iter_episodes,
    read_header,
    read_reference,
    resolve_paths,
    stop_statistics,
    stored_robot_sha256,
    task_label,
    validate,
)
from mpc_clone.core.dataset.schema import (
    ASSETS,
    EPISODES,
    FILE_ATTRS,
    OPTIONAL_FILE_ATTRS,
    OPTIONAL_STEP_FIELDS,
    ORIGINS,
    PARTIAL,
    REFERENCE,
    SCHEMA_VERSION,
    SKIPPED,
    STEP_FIELDS,
    DatasetError,
    EpisodeKey,
    EpisodeRecord,
    describe_key,
    episode_key,
    episode_name,
    header_json,
)
from mpc_clone.core.dataset.writer import RESUME_KEYS, DatasetWriter, dataset_header, resume_mismatch

__all__ = [
    "AGREE_ACROSS_FILES",
    "ASSETS",
    "EPISODES",
    "FILE_ATTRS",
    "OPTIONAL_FILE_ATTRS",
    "OPTIONAL_STEP_FIELDS",
    "ORIGINS",
    "PARTIAL",
    "REFERENCE",
    "RESUME_KEYS",
    "SCHEMA_VERSION",
    "SKIPPED",
    "STEP_FIELDS",
    "DatasetError",
    "DatasetInfo",
    "DatasetWriter",
    "EpisodeKey",
    "EpisodeRecord",
    "dataset_header",
    "describe_key",
    "episode_key",
    "episode_name",
    "episodes_without",
    "header_json",
    "header_task",
    "iter_episodes",
    "read_header",
    "read_reference",
    "resolve_paths",
    "resume_mismatch",
    "stop_statistics",
    "stored_robot_sha256",
    "task_label",
    "validate",
]
