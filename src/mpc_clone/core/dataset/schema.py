"""The dataset file's schema: names, per-step fields, root attributes, the episode record and key.

The layout itself is documented in :mod:`mpc_clone.core.dataset` (and ``docs/dataset.md``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from mpc_clone.core.errors import InputError

SCHEMA_VERSION = 1
EPISODES, SKIPPED, PARTIAL = "episodes", "skipped", "_partial"
# where the episodes of a file come from: the expert's own rollouts, rollouts with DART noise on
# the executed action, perturbed copies of demonstration states (relabelled noise, copy r), or
# states a policy visited (DAgger round r); all labelled by the expert at the recorded state
ORIGINS = ("expert", "dart", "relabel", "dagger")
OPTIONAL_FILE_ATTRS = {"origin": "expert", "round": 0, "robot_assets": "", "robot_joints": "", "robot_non_arm": "hold"}
OPTIONAL_FILE_ATTRS["perturbation"] = ""  # JSON of the plant's PerturbationSpec; "": the nominal plant
OPTIONAL_FILE_ATTRS["task"] = ""  # JSON of the episodes' TaskSpec (core/task.py); "": reach (no reference)
REFERENCE = "reference"  # an episode's group of its moving reference (core/task.py: Reference.to_arrays)
REFERENCE_FIELDS = {  # name -> trailing shape as a function of n; float64, (L, ...) with L >= T
    "positions": lambda n: (3,),
    "joints": lambda n: (n,),
    "velocities": lambda n: (n,),
    "accelerations": lambda n: (n,),
}
ASSETS = "robot_assets"  # dataset holding the model's asset files (JSON, utf-8 bytes)
STEP_FIELDS = {  # name -> (dtype, trailing shape as a function of n)
    "states": ("float32", lambda n: (2 * n,)),
    "targets": ("float32", lambda n: (3,)),
    "actions": ("float32", lambda n: (n,)),
    "torques": ("float32", lambda n: (n,)),
    "ee_pos": ("float32", lambda n: (3,)),
    "valid": ("bool", lambda n: ()),
    "solve_time": ("float32", lambda n: ()),
    "saturated": ("int32", lambda n: ()),
}
# per-step fields an episode holds only when its expert gives them (name -> dtype, trailing shape)
OPTIONAL_STEP_FIELDS = {
    # the offset-free expert's disturbance estimate at each decision (float64: the exact numbers)
    "disturbance": ("float64", lambda n: (n,)),
    # with an assumed actuation delay: the state its MPC started from (the measured one carried
    # through the commands in flight); without one it is the measured state, and not stored
    "predicted": ("float64", lambda n: (2 * n,)),
}
FILE_ATTRS = (
    "schema_version",
    "robot_mjcf",
    "robot_sha256",
    "site",
    "n_joints",
    "actuation",
    "control_period",
    "expert_params",
    "seed",
    "profile",
    "profile_params",
    "episodes_planned",
    "shard",
    "package_version",
    "created_at",
)


class DatasetError(InputError):
    """A dataset file is missing, malformed or inconsistent; the message names the problem."""


def episode_name(index: int) -> str:
    return f"{index:06d}"


EpisodeKey = tuple[str, int, int, int]  # (origin, round, seed, index): unique across files


@dataclass
class EpisodeRecord:
    """One episode as written to / read from the file.

    ``attrs`` of a record read from a file always hold ``origin``, ``round`` and ``seed`` (taken
    from the file's header where the episode does not carry them), so :attr:`key` names it
    uniquely among files of different origins, rounds and seeds.
    """

    index: int
    states: np.ndarray
    targets: np.ndarray
    actions: np.ndarray
    torques: np.ndarray
    ee_pos: np.ndarray
    valid: np.ndarray
    solve_time: np.ndarray
    saturated: np.ndarray
    q_target: np.ndarray
    attrs: dict = field(default_factory=dict)
    # a moving task's per-episode Reference (core/task.py); None for the reach task
    reference: Any = None
    # (T, n) the offset-free expert's disturbance estimate per step; None for every other expert
    disturbance: np.ndarray | None = None
    # (T, 2n) the state the offset-free expert's MPC started from, when it assumes a delay; None otherwise
    predicted: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.states)

    @property
    def key(self) -> EpisodeKey:
        a = self.attrs
        return (str(a.get("origin", "expert")), int(a.get("round", 0)), int(a.get("seed", 0)), int(self.index))


def episode_key(head: dict, g: h5py.Group) -> EpisodeKey:
    """The key of the episode group ``g`` of a file with header ``head`` (the header fills what it lacks)."""
    origin = str(g.attrs.get("origin", head.get("origin", "expert")))
    rnd = int(g.attrs.get("round", head.get("round", 0)))
    return origin, rnd, int(g.attrs.get("seed", head["seed"])), int(g.attrs.get("index", -1))


def describe_key(key: EpisodeKey) -> str:
    origin, rnd, seed, index = key
    label = {"dagger": f" round {rnd}", "relabel": f" copy {rnd}"}.get(origin, "")
    return f"{origin}{label} seed {seed} episode {index}"


def header_json(obj: dict) -> str:
    """JSON text of a header attribute's value (sorted keys: the same text for the same content)."""
    return json.dumps(obj, sort_keys=True)
