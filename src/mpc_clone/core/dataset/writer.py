"""Writing a dataset file: its root attributes (:func:`dataset_header`), crash-safe appending
(:class:`DatasetWriter`) and what a resumed file must share with the run that resumes it.

Crash safety: an episode is written under ``/_partial/<name>`` and moved into ``/episodes`` only
when all its datasets are written, then the file is flushed. A killed writer leaves complete
episodes and, at worst, a ``/_partial`` group that readers ignore and ``--resume`` deletes.
"""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from mpc_clone import __version__
from mpc_clone.core.dataset.reader import stop_statistics
from mpc_clone.core.dataset.schema import (
    ASSETS,
    EPISODES,
    OPTIONAL_FILE_ATTRS,
    OPTIONAL_STEP_FIELDS,
    PARTIAL,
    REFERENCE,
    SCHEMA_VERSION,
    SKIPPED,
    STEP_FIELDS,
    DatasetError,
    EpisodeRecord,
    episode_name,
    header_json,
)
from mpc_clone.core.robot import Robot

if TYPE_CHECKING:  # an annotation only: the header reads the expert's plant and parameters
    from mpc_clone.core.experts import ExpertSpecProtocol

# what a file must share with the run that resumes it
RESUME_KEYS = ("schema_version", "robot_sha256", "seed", "origin", "round", "profile", "profile_params")
RESUME_KEYS += ("actuation", "shard", "episodes_planned", "expert_params", "control_period", "site", "perturbation")
RESUME_KEYS += ("task",)


def resume_mismatch(attrs, header: dict) -> str | None:
    """Why a file with header ``attrs`` cannot be resumed by a run writing ``header`` (None: it can);
    a JSON record (the expert's, the profile's...) by the fields that differ."""
    for key in RESUME_KEYS:
        have = attrs.get(key, OPTIONAL_FILE_ATTRS.get(key))
        want = header.get(key, OPTIONAL_FILE_ATTRS.get(key))
        if have is None or str(have) != str(want):
            fields = _record_diff(have, want)
            if fields:
                return (f"its {key} differ from this run's in {fields} (write to another file, or remove this"
                        " one to start it again)")  # fmt: skip
            return f"its {key} is {have} but this run asks for {want}"
    return None


def _record_diff(have: Any, want: Any, most: int = 4) -> str | None:
    """``field: file's -> this run's`` for the top-level fields two JSON objects differ in; None when
    either is not one."""
    try:
        a, b = json.loads(str(have)), json.loads(str(want))
    except (TypeError, ValueError):
        return None
    if not isinstance(a, dict) or not isinstance(b, dict):
        return None
    keys = [k for k in sorted(set(a) | set(b)) if a.get(k, "(absent)") != b.get(k, "(absent)")]
    shown = [f"{k}: {json.dumps(a.get(k, '(absent)'))} -> {json.dumps(b.get(k, '(absent)'))}" for k in keys[:most]]
    return ", ".join(shown) + (f" and {len(keys) - most} more" if len(keys) > most else "") if keys else None


def dataset_header(
    robot: Robot,
    expert: ExpertSpecProtocol,
    *,
    seed: int,
    origin: str,
    profile: str,
    profile_params: str,
    episodes_planned: int,
    round: int = 0,
    shard: str = "0/1",
    perturbation: Any = None,
    task: Any = None,
) -> dict[str, Any]:
    """The root attributes of a dataset file (the schema above), for every writer (generation,
    relabelling, DAgger rounds): the robot, the plant and expert, and what made the file.

    Args:
        robot: the arm (its :meth:`~mpc_clone.core.robot.Robot.header_attrs`).
        expert: the plant and the expert that labelled the data (any kind; its record is
            ``expert_params``, which :func:`mpc_clone.core.experts.registry.expert_spec_from_header`
            reads back).
        seed: the run's seed.
        origin: one of :data:`ORIGINS`.
        profile: the generation profile's name (``relabel``, ``dagger`` for those writers).
        profile_params: JSON text of what else the labels depend on (:func:`header_json`).
        episodes_planned: episodes the run means to write (all shards).
        round: the DAgger round (0 for expert data).
        shard: ``"i/N"``.
        perturbation: the plant's :class:`~mpc_clone.core.perturbation.PerturbationSpec` (domain
            randomisation), recorded as the ``perturbation`` attribute (JSON) unless it is none.
        task: the episodes' :class:`~mpc_clone.core.task.TaskSpec`, recorded as the ``task``
            attribute (JSON) unless it is reach (a reach file's header is what it was).
    """
    extra = {} if perturbation is None or perturbation.is_none else {"perturbation": perturbation.to_json()}
    if task is not None and not task.is_reach:
        extra["task"] = task.to_json()
    return {
        "schema_version": SCHEMA_VERSION,
        **robot.header_attrs(),
        "actuation": expert.actuation,
        "control_period": expert.control_period,
        "expert_params": expert.to_json(),
        "seed": seed,
        "origin": origin,
        "round": round,
        "profile": profile,
        "profile_params": profile_params,
        "episodes_planned": episodes_planned,
        "shard": shard,
        "package_version": __version__,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        **extra,
    }


class DatasetWriter:
    """Appends episodes to one HDF5 file, crash-safely.

    Args:
        path: the file.
        header: file attributes (see ``FILE_ATTRS``); checked against the file on resume.
        resume: continue an existing file instead of creating a new one.
    """

    def __init__(self, path: str | Path, header: dict, resume: bool = False):
        self.path = Path(path)
        if self.path.exists() and not resume:
            raise DatasetError(f"{self.path} exists: pass --resume to complete it, or choose another --out")
        if resume and self.path.exists():
            try:
                self._f = h5py.File(self.path, "a")
            except OSError as exc:
                raise DatasetError(f"cannot resume {self.path}: not a readable HDF5 file ({exc})") from exc
            self._check_resume_header(header)
            if PARTIAL in self._f:
                del self._f[PARTIAL]  # an episode that was being written when the writer died
                self._f.flush()
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = h5py.File(self.path, "w")
            header = dict(header)
            assets = header.pop(ASSETS, "") or ""
            if assets:  # can exceed HDF5's 64 KB attribute limit: a dataset
                self._f.create_dataset(ASSETS, data=np.frombuffer(str(assets).encode(), dtype=np.uint8))
            for key, value in header.items():
                self._f.attrs[key] = value
            self._f.attrs["complete"] = False
            self._f.create_group(EPISODES)
            self._f.create_group(SKIPPED)
            self._f.flush()

    def _check_resume_header(self, header: dict) -> None:
        why = resume_mismatch(self._f.attrs, header)
        if why is not None:
            self._f.close()
            raise DatasetError(f"cannot resume {self.path}: {why}")

    def done_indices(self) -> set[int]:
        """Episode indices already written or skipped."""
        return {int(k) for k in self._f[EPISODES]} | {int(k) for k in self._f[SKIPPED]}

    def write_episode(self, rec: EpisodeRecord, name: str | None = None) -> None:
        """Write ``rec`` as ``/episodes/<name>`` (the 6-digit index by default; files whose
        episodes share indices, such as relabelled copies of several seeds, name them otherwise)."""
        name = name or episode_name(rec.index)
        partial = self._f.require_group(PARTIAL)
        if name in partial:
            del partial[name]
        g = partial.create_group(name)
        for key, (dtype, _) in STEP_FIELDS.items():
            # contiguous (no chunking, no compression): episodes are read whole, and float noise
            # barely compresses; small contiguous datasets are the fastest to read back
            g.create_dataset(key, data=np.asarray(getattr(rec, key)).astype(dtype))
        for key, (dtype, _) in OPTIONAL_STEP_FIELDS.items():
            value = getattr(rec, key, None)
            if value is not None:  # only an expert that gives it (the plain expert's files: as before)
                g.create_dataset(key, data=np.asarray(value).astype(dtype))
        g.create_dataset("q_target", data=np.asarray(rec.q_target, dtype="float64"))
        if rec.reference is not None:  # a moving task's reference, the whole padded length
            r = g.create_group(REFERENCE)
            for key, value in rec.reference.to_arrays().items():
                r.create_dataset(key, data=np.asarray(value, dtype="float64"))
            for key, value in rec.reference.attrs().items():
                r.attrs[key] = np.asarray(value, dtype=np.int64) if key == "segments" else value
        g.attrs["index"] = rec.index
        for key, value in rec.attrs.items():
            g.attrs[key] = value
        self._f.move(f"{PARTIAL}/{name}", f"{EPISODES}/{name}")
        self._f.flush()

    def write_skipped(self, index: int, final_error: float, reason: str, attrs: dict | None = None) -> None:
        g = self._f[SKIPPED].create_group(episode_name(index))
        g.attrs.update({**(attrs or {}), "index": index, "final_error": final_error, "reason": reason})
        self._f.flush()

    def finish(self) -> None:
        if PARTIAL in self._f:
            del self._f[PARTIAL]
        stops = stop_statistics([self._f])
        self._f.attrs["stop_reasons"] = header_json(stops["stop_reasons"])
        self._f.attrs["target_rejection"] = header_json(stops["target_rejection"])
        self._f.attrs["complete"] = True
        self._f.flush()

    def close(self) -> None:
        if self._f.id.valid:
            self._f.close()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
