"""Expert demonstrations in HDF5: schema, crash-safe writer, reader, validation.

Schema (version 1), documented in ``docs/dataset.md``::

    /                      attrs: schema_version, robot_mjcf, robot_sha256, site, n_joints,
                                  actuation, control_period, expert_params (JSON), seed, profile,
                                  profile_params (JSON), episodes_planned, shard, package_version,
                                  created_at, complete; optional: robot_joints (JSON list, an
                                  explicit joint selection), robot_non_arm, stop_reasons (JSON),
                                  target_rejection (JSON)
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
        attrs: index, seed, ik_residual, ik_converged, reached, final_error, unstable, q0, qd0,
               stop_reason, stop_detail, stop_step, target_draws, target_rejected_{ik,contact,path}
    /skipped/000043        an episode the profile dropped (the paper keeps only reached ones):
        attrs: index, final_error, reason, stop_reason, ...  (no data; lets --resume skip it)

Crash safety: an episode is written under ``/_partial/<name>`` and moved into ``/episodes`` only
when all its datasets are written, then the file is flushed. A killed writer leaves complete
episodes and, at worst, a ``/_partial`` group that readers ignore and ``--resume`` deletes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from mpc_clone import __version__
from mpc_clone.core.errors import InputError
from mpc_clone.core.robot import Robot, RobotModelError, decode_assets, model_sha256

if TYPE_CHECKING:  # an annotation only: the header reads the expert's plant and parameters
    from mpc_clone.core.expert import ExpertSpec

SCHEMA_VERSION = 1
EPISODES, SKIPPED, PARTIAL = "episodes", "skipped", "_partial"
# where the episodes of a file come from: the expert's own rollouts, rollouts with DART noise on
# the executed action, perturbed copies of demonstration states (relabelled noise, copy r), or
# states a policy visited (DAgger round r); all labelled by the expert at the recorded state
ORIGINS = ("expert", "dart", "relabel", "dagger")
OPTIONAL_FILE_ATTRS = {"origin": "expert", "round": 0, "robot_assets": "", "robot_joints": "", "robot_non_arm": "hold"}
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

    def __len__(self) -> int:
        return len(self.states)

    @property
    def key(self) -> EpisodeKey:
        a = self.attrs
        return (str(a.get("origin", "expert")), int(a.get("round", 0)), int(a.get("seed", 0)), int(self.index))


def _key(head: dict, g: h5py.Group) -> EpisodeKey:
    origin = str(g.attrs.get("origin", head.get("origin", "expert")))
    rnd = int(g.attrs.get("round", head.get("round", 0)))
    return origin, rnd, int(g.attrs.get("seed", head["seed"])), int(g.attrs.get("index", -1))


def describe_key(key: EpisodeKey) -> str:
    origin, rnd, seed, index = key
    label = {"dagger": f" round {rnd}", "relabel": f" copy {rnd}"}.get(origin, "")
    return f"{origin}{label} seed {seed} episode {index}"


# ---------------------------------------------------------------------- writing
# what a file must share with the run that resumes it
RESUME_KEYS = ("schema_version", "robot_sha256", "seed", "origin", "round", "profile", "profile_params")
RESUME_KEYS += ("actuation", "shard", "episodes_planned", "expert_params", "control_period", "site")


def resume_mismatch(attrs, header: dict) -> str | None:
    """Why a file with header ``attrs`` cannot be resumed by a run writing ``header`` (None: it can)."""
    for key in RESUME_KEYS:
        have = attrs.get(key, OPTIONAL_FILE_ATTRS.get(key))
        want = header.get(key, OPTIONAL_FILE_ATTRS.get(key))
        if have is None or str(have) != str(want):
            return f"its {key} is {have} but this run asks for {want}"
    return None


def dataset_header(
    robot: Robot,
    expert: ExpertSpec,
    *,
    seed: int,
    origin: str,
    profile: str,
    profile_params: str,
    episodes_planned: int,
    round: int = 0,
    shard: str = "0/1",
) -> dict[str, Any]:
    """The root attributes of a dataset file (the schema above), for every writer (generation,
    relabelling, DAgger rounds): the robot, the plant and expert, and what made the file.

    Args:
        robot: the arm (its :meth:`~mpc_clone.core.robot.Robot.header_attrs`).
        expert: the plant and the expert that labelled the data.
        seed: the run's seed.
        origin: one of :data:`ORIGINS`.
        profile: the generation profile's name (``relabel``, ``dagger`` for those writers).
        profile_params: JSON text of what else the labels depend on (:func:`header_json`).
        episodes_planned: episodes the run means to write (all shards).
        round: the DAgger round (0 for expert data).
        shard: ``"i/N"``.
    """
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
        g.create_dataset("q_target", data=np.asarray(rec.q_target, dtype="float64"))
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


# ---------------------------------------------------------------------- reading
def resolve_paths(path: str | Path | Iterable[str | Path]) -> list[Path]:
    """One file, a list of files, or a directory of shard files (``*.h5``, sorted)."""
    if isinstance(path, (str, Path)):
        items = [Path(path)]
    else:
        items = [Path(p) for p in path]
    out: list[Path] = []
    for p in items:
        if p.is_dir():
            shards = sorted(p.glob("*.h5")) + sorted(p.glob("*.hdf5"))
            if not shards:
                raise DatasetError(f"directory {p} holds no .h5 shard files")
            out.extend(shards)
        elif p.is_file():
            out.append(p)
        else:
            raise DatasetError(f"dataset not found: {p}")
    if not out:
        raise DatasetError("no dataset files given")
    return out


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path} is not a readable HDF5 file ({exc})") from exc


def _header(f: h5py.File, path: Path) -> dict:
    if "schema_version" not in f.attrs:
        raise DatasetError(f"{path}: no schema_version attribute: not an mpc-clone dataset")
    version = int(f.attrs["schema_version"])
    if version != SCHEMA_VERSION:
        raise DatasetError(f"{path}: unknown schema version {version} (this mpc-clone reads {SCHEMA_VERSION})")
    missing = [k for k in FILE_ATTRS if k not in f.attrs]
    if missing:
        raise DatasetError(f"{path}: missing file attributes {missing}")
    if EPISODES not in f:
        raise DatasetError(f"{path}: no /{EPISODES} group")
    head = {k: f.attrs[k] for k in f.attrs}
    head = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in head.items()}
    if ASSETS in f:
        head[ASSETS] = bytes(f[ASSETS][()]).decode()
    for k, default in OPTIONAL_FILE_ATTRS.items():
        head.setdefault(k, default)
    if head["origin"] not in ORIGINS:
        raise DatasetError(f"{path}: unknown origin {head['origin']!r} (known: {ORIGINS})")
    return head


@dataclass
class DatasetInfo:
    paths: list[Path]
    header: dict  # attributes of the first file (shards agree on robot, schema, seed, profile)
    episodes: int
    samples: int
    valid_samples: int
    skipped: int
    reached: int
    complete: bool
    origins: dict[str, int] = field(default_factory=dict)  # "expert", "dart", "dagger round 2" -> episodes
    keys_digest: str = ""  # sha256 over the sorted (key, steps) of every episode
    # episodes (kept and skipped) that ended 1 cm or more from their target, by stop reason
    stop_reasons: dict[str, int] = field(default_factory=dict)
    target_rejection: dict = field(default_factory=dict)  # target draws, kept, rejection rate, by reason

    @property
    def n_joints(self) -> int:
        return int(self.header["n_joints"])

    @property
    def fingerprint(self) -> str:
        """Short hash naming this data (robot, expert, the exact episode set) for run tags."""
        h = hashlib.sha256()
        for key in ("robot_sha256", "seed", "profile", "profile_params", "actuation", "expert_params"):
            h.update(str(self.header.get(key)).encode())
        h.update(f"{self.episodes}:{self.samples}:{self.keys_digest}".encode())
        return h.hexdigest()[:16]


def _check_episode(g: h5py.Group, n: int, where: str) -> int:
    t = None
    for key, (dtype, tail) in STEP_FIELDS.items():
        if key not in g:
            raise DatasetError(f"{where}: missing dataset {key!r}")
        ds = g[key]
        want = tail(n)
        if ds.ndim != 1 + len(want) or tuple(ds.shape[1:]) != want:
            raise DatasetError(f"{where}/{key}: shape {ds.shape}, expected (T, {', '.join(map(str, want))})"[:200])
        if np.dtype(ds.dtype) != np.dtype(dtype):
            raise DatasetError(f"{where}/{key}: dtype {ds.dtype}, expected {dtype}")
        if t is None:
            t = ds.shape[0]
            if t == 0:
                raise DatasetError(f"{where}: an episode of 0 steps")
        elif ds.shape[0] != t:
            raise DatasetError(f"{where}/{key}: {ds.shape[0]} steps, other datasets have {t}")
        if ds.dtype.kind == "f":
            data = ds[()]
            if not np.all(np.isfinite(data)):
                bad = int(np.count_nonzero(~np.isfinite(data)))
                raise DatasetError(f"{where}/{key}: {bad} NaN/inf values")
    if "q_target" not in g or tuple(g["q_target"].shape) != (n,):
        raise DatasetError(f"{where}: missing or misshapen q_target (expected ({n},))")
    if not np.all(np.isfinite(g["q_target"][()])):
        raise DatasetError(f"{where}/q_target: NaN/inf values")
    return int(t)


# files read together must agree on these: one arm, one plant, labels from one expert
AGREE_ACROSS_FILES = ("robot_sha256", "site", "n_joints", "actuation", "control_period", "expert_params")


def validate(path: str | Path | Iterable[str | Path]) -> DatasetInfo:
    """Check schema version, attributes, shapes, dtypes, NaN/inf, joint count, robot hash, that
    files read together agree (:data:`AGREE_ACROSS_FILES`), that no episode appears twice and that
    there is at least one episode."""
    paths = resolve_paths(path)
    first: dict | None = None
    episodes = samples = valid = skipped = reached = 0
    complete = True
    seen: dict[EpisodeKey, Path] = {}
    lengths: dict[EpisodeKey, int] = {}
    origins: dict[str, int] = {}
    for p in paths:
        with _open(p) as f:
            head = _header(f, p)
            n = int(head["n_joints"])
            robot_hash = stored_robot_sha256(head, p)
            if robot_hash != head["robot_sha256"]:
                raise DatasetError(
                    f"{p}: robot_sha256 does not match the stored MJCF and assets (file edited or corrupt)"
                )
            if first is None:
                first = head
            else:
                for key in AGREE_ACROSS_FILES:
                    if str(head[key]) != str(first[key]):
                        raise DatasetError(
                            f"{p}: {key} {str(head[key])[:80]!r} differs from {paths[0]}'s {str(first[key])[:80]!r}"
                        )
            complete &= bool(head.get("complete", False))
            for name, g in f[EPISODES].items():
                where = f"{p}:/{EPISODES}/{name}"
                if not isinstance(g, h5py.Group):
                    raise DatasetError(f"{where}: not a group")
                t = _check_episode(g, n, where)
                key = _key(head, g)
                if key in seen:
                    raise DatasetError(f"{where}: {describe_key(key)} also in {seen[key]}")
                seen[key] = p
                lengths[key] = t
                origin = key[0] + (f" round {key[1]}" if key[0] == "dagger" else "")
                origins[origin] = origins.get(origin, 0) + 1
                episodes += 1
                samples += t
                valid += int(np.count_nonzero(g["valid"][()]))
                reached += int(bool(g.attrs.get("reached", False)))
            skipped += len(f[SKIPPED]) if SKIPPED in f else 0
    assert first is not None
    if episodes == 0:
        where = paths[0] if len(paths) == 1 else f"{len(paths)} files"
        raise DatasetError(f"{where}: the dataset holds no episodes")
    digest = hashlib.sha256(repr(sorted(lengths.items())).encode()).hexdigest()
    stops = stop_statistics(paths)
    return DatasetInfo(
        paths, first, episodes, samples, valid, skipped, reached, complete, origins, digest,
        stops["stop_reasons"], stops["target_rejection"],
    )  # fmt: skip


def stored_robot_sha256(head: dict, where: str | Path) -> str:
    """The hash of the robot a header stores (MJCF text, assets, joint selection), recomputed."""
    try:
        assets = decode_assets(head.get(ASSETS))
    except RobotModelError as exc:
        raise DatasetError(f"{where}: {exc}") from exc
    joints = str(head.get("robot_joints") or "")
    try:
        selection = json.loads(joints) if joints.strip() else None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{where}: robot_joints is not a JSON list ({exc})") from exc
    return model_sha256(str(head["robot_mjcf"]), assets, selection, str(head.get("robot_non_arm") or "hold"))


def stop_statistics(files: Iterable[str | Path | h5py.File]) -> dict:
    """``stop_reasons`` (episodes ending >= 1 cm away, kept or skipped, by reason) and
    ``target_rejection`` (target draws and rejections) over the episodes of ``files``; episodes
    written before stop reasons existed count as neither."""
    from mpc_clone.core.stall import count_reasons
    from mpc_clone.core.targets import REJECT_REASONS, rejection_summary

    reasons: list[str] = []
    draws: list[tuple[int, dict[str, int]]] = []
    for item in files:
        f = item if isinstance(item, h5py.File) else _open(Path(item))
        try:
            for group in (EPISODES, SKIPPED):
                if group not in f:
                    continue
                for g in f[group].values():
                    a = g.attrs
                    reasons.append(str(a.get("stop_reason", "")))
                    if "target_draws" in a:
                        rej = {k: int(a.get(f"target_rejected_{k}", 0)) for k in REJECT_REASONS}
                        draws.append((int(a["target_draws"]), rej))
        finally:
            if not isinstance(item, h5py.File):
                f.close()
    return {"stop_reasons": count_reasons(reasons), "target_rejection": rejection_summary(draws) if draws else {}}


def iter_episodes(path: str | Path | Iterable[str | Path], check: bool = True) -> Iterator[EpisodeRecord]:
    """Every kept episode of a file, list or shard directory, in episode-index order per file.

    Args:
        path: file, list of files or shard directory.
        check: validate each episode while reading (skip only for data :func:`validate` just passed).
    """
    for p in resolve_paths(path):
        with _open(p) as f:
            head = _header(f, p)
            n = int(head["n_joints"])
            for name in sorted(f[EPISODES]):
                g = f[EPISODES][name]
                if check:
                    _check_episode(g, n, f"{p}:/{EPISODES}/{name}")
                data = {key: g[key][()] for key in STEP_FIELDS}
                attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()}
                attrs["origin"], attrs["round"], attrs["seed"], _ = _key(head, g)
                yield EpisodeRecord(index=int(attrs["index"]), q_target=g["q_target"][()], attrs=attrs, **data)


def header_json(obj: dict) -> str:
    return json.dumps(obj, sort_keys=True)
