"""Reading dataset files: one file, a list or a directory of shards; validation; the episodes.

Readers ignore a ``/_partial`` group (an episode a killed writer did not finish).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from mpc_clone.core.dataset.schema import (
    ASSETS,
    EPISODES,
    FILE_ATTRS,
    OPTIONAL_FILE_ATTRS,
    OPTIONAL_STEP_FIELDS,
    ORIGINS,
    REFERENCE,
    REFERENCE_FIELDS,
    SCHEMA_VERSION,
    SKIPPED,
    STEP_FIELDS,
    DatasetError,
    EpisodeKey,
    EpisodeRecord,
    describe_key,
    episode_key,
)
from mpc_clone.core.robot import ROBOT_ALLOW_CONTACT_KEY, RobotModelError, decode_assets, model_sha256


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


def read_header(path: str | Path) -> dict:
    """The root attributes of one dataset file, checked and decoded as :func:`validate` reads them
    (its ``header``), without reading the episodes."""
    p = Path(path)
    with _open(p) as f:
        return _header(f, p)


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
        if self.header.get("perturbation"):  # domain-randomised data; nominal data keep their fingerprint
            h.update(str(self.header["perturbation"]).encode())
        if self.header.get("task"):  # a moving task; reach data keep their fingerprint
            h.update(str(self.header["task"]).encode())
        h.update(f"{self.episodes}:{self.samples}:{self.keys_digest}".encode())
        return h.hexdigest()[:16]


def _check_episode(g: h5py.Group, n: int, where: str, moving: bool = False) -> int:
    """The steps of episode ``g`` after checking its datasets (and its reference: required when the
    file's task is a moving one, ``moving``)."""
    t = None
    fields = {**STEP_FIELDS, **{k: v for k, v in OPTIONAL_STEP_FIELDS.items() if k in g}}
    for key, (dtype, tail) in fields.items():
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
    if REFERENCE in g:
        _check_reference(g[REFERENCE], n, int(t), f"{where}/{REFERENCE}")
    elif moving:
        raise DatasetError(f"{where}: the file's task is a moving one but the episode has no /{REFERENCE} group")
    return int(t)


def _check_reference(r: h5py.Group, n: int, t: int, where: str) -> None:
    length = None
    for key, tail in REFERENCE_FIELDS.items():
        if key not in r:
            raise DatasetError(f"{where}: missing dataset {key!r}")
        ds, want = r[key], tail(n)
        if ds.ndim != 1 + len(want) or tuple(ds.shape[1:]) != want:
            raise DatasetError(f"{where}/{key}: shape {ds.shape}, expected (L, {', '.join(map(str, want))})")
        length = ds.shape[0] if length is None else length
        if ds.shape[0] != length or length < t:
            raise DatasetError(f"{where}/{key}: {ds.shape[0]} steps; the reference needs {max(length, t)} or more")
        if not np.all(np.isfinite(ds[()])):
            raise DatasetError(f"{where}/{key}: NaN/inf values")


def task_label(text: str) -> str:
    """The label of a header's ``task`` attribute (``reach`` when it is empty)."""
    return header_task({"task": text}).label


def header_task(head: dict):
    """The :class:`~mpc_clone.core.task.TaskSpec` a header records (reach when it records none)."""
    from mpc_clone.core.task import REACH, TaskSpec

    raw = head.get("task")
    if raw is None or (isinstance(raw, (str, bytes)) and not str(raw).strip()):
        return REACH
    try:
        record = json.loads(raw) if isinstance(raw, (str, bytes)) else dict(raw)
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise DatasetError(f"the dataset header's task is not a task record ({exc}): {raw!r}") from exc
    return TaskSpec.from_dict(record)


def read_reference(g: h5py.Group):
    """The :class:`~mpc_clone.core.task.Reference` an episode group stores (None: it has none)."""
    from mpc_clone.core.task import Reference

    if REFERENCE not in g:
        return None
    r = g[REFERENCE]
    attrs = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.attrs.items()}
    return Reference.from_arrays({k: r[k][()] for k in REFERENCE_FIELDS}, attrs)


# files read together must agree on these: one arm, one plant, labels from one expert, one task
AGREE_ACROSS_FILES = ("robot_sha256", "site", "n_joints", "actuation", "control_period", "expert_params", "task")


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
                    if key == "task" and str(head[key]) != str(first[key]):
                        raise DatasetError(
                            f"{p}: its episodes follow the task {task_label(head[key])}, those of {paths[0]}"
                            f" {task_label(first[key])}: files of different tasks are not read together"
                        )
                    if str(head[key]) != str(first[key]):
                        raise DatasetError(
                            f"{p}: {key} {str(head[key])[:80]!r} differs from {paths[0]}'s {str(first[key])[:80]!r}"
                        )
            complete &= bool(head.get("complete", False))
            for name, g in f[EPISODES].items():
                where = f"{p}:/{EPISODES}/{name}"
                if not isinstance(g, h5py.Group):
                    raise DatasetError(f"{where}: not a group")
                t = _check_episode(g, n, where, bool(head["task"]))
                key = episode_key(head, g)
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
    allow_text = str(head.get(ROBOT_ALLOW_CONTACT_KEY) or "")
    try:
        allow = [tuple(p) for p in json.loads(allow_text)] if allow_text.strip() else []
    except (json.JSONDecodeError, TypeError) as exc:
        raise DatasetError(f"{where}: {ROBOT_ALLOW_CONTACT_KEY} is not a JSON list of body pairs ({exc})") from exc
    non_arm = str(head.get("robot_non_arm") or "hold")
    return model_sha256(str(head["robot_mjcf"]), assets, selection, non_arm, allow)


def stop_statistics(files: Iterable[str | Path | h5py.File]) -> dict:
    """``stop_reasons`` (episodes ending >= 1 cm away, kept or skipped, by reason) and
    ``target_rejection`` (target draws and rejections) over the episodes of ``files``; episodes
    written before stop reasons existed count as neither."""
    from mpc_clone.core.stall import count_reasons
    from mpc_clone.core.targets import REJECT_REASONS, read_pairs_attr, rejection_summary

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
                        draws.append((int(a["target_draws"]), rej, read_pairs_attr(a)))
        finally:
            if not isinstance(item, h5py.File):
                f.close()
    return {"stop_reasons": count_reasons(reasons), "target_rejection": rejection_summary(draws) if draws else {}}


def episodes_without(path: str | Path | Iterable[str | Path], key: str) -> tuple[list[str], int]:
    """``(where, episodes)``: the kept episodes (``file:/episodes/name``) that hold no dataset
    ``key`` (an optional per-step field, :data:`OPTIONAL_STEP_FIELDS`), and how many episodes
    there are in all."""
    missing, total = [], 0
    for p in resolve_paths(path):
        with _open(p) as f:
            if EPISODES not in f:
                continue
            for name, g in f[EPISODES].items():
                total += 1
                if key not in g:
                    missing.append(f"{p}:/{EPISODES}/{name}")
    return missing, total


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
                    _check_episode(g, n, f"{p}:/{EPISODES}/{name}", bool(head["task"]))
                data = {key: g[key][()] for key in STEP_FIELDS}
                data.update({key: g[key][()] for key in OPTIONAL_STEP_FIELDS if key in g})
                attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()}
                attrs["origin"], attrs["round"], attrs["seed"], _ = episode_key(head, g)
                index, q_target = int(attrs["index"]), g["q_target"][()]
                yield EpisodeRecord(index=index, q_target=q_target, attrs=attrs, reference=read_reference(g), **data)
