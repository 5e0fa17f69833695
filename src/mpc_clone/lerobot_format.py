"""The demonstrations in LeRobot's dataset layout, codebase version v3.0 (state-only, no video).

``export_lerobot(data, out)`` writes the episodes of a dataset of this project (one HDF5 file, a
list, or a shard directory; see ``docs/dataset.md``) as::

    out/meta/info.json                               schema, fps, robot type, path templates, counts
    out/meta/stats.json                              per-feature min/max/mean/std/count/q01..q99
    out/meta/tasks.parquet                           the one task (index "task" -> task_index)
    out/meta/episodes/chunk-000/file-000.parquet     one row per episode: length, row range, stats
    out/data/chunk-000/file-000.parquet              one row per step, one row group per episode
    out/meta/mpc_clone.json                          (not LeRobot's) provenance: files, robot, expert

The schema was taken from LeRobot's own code (huggingface/lerobot, ``src/lerobot/``):

* ``datasets/utils.py``: ``DatasetInfo`` (the keys of ``info.json``, ``fps`` an int), the path
  templates ``DEFAULT_DATA_PATH`` / ``DEFAULT_EPISODES_PATH`` / ``DEFAULT_TASKS_PATH``,
  ``DEFAULT_CHUNK_SIZE`` 1000 and ``DEFAULT_DATA_FILE_SIZE_IN_MB`` 100;
* ``utils/constants.py``: ``DEFAULT_FEATURES`` (timestamp float32, frame_index, episode_index,
  index, task_index int64, all of shape (1,)) and the ``observation.state`` / ``action`` keys;
* ``datasets/dataset_metadata.py``: ``create`` (features = the user's then ``DEFAULT_FEATURES``),
  ``save_episode`` (``splits`` = ``{"train": "0:N"}``) and ``_save_episode_metadata`` (the episode
  row: ``episode_index, tasks, length, data/chunk_index, data/file_index, dataset_from_index,
  dataset_to_index, stats/<feature>/<stat>, meta/episodes/chunk_index, meta/episodes/file_index``);
* ``datasets/dataset_writer.py``: ``timestamp = frame_index / fps``, the global ``index``, one
  parquet row group per episode, snappy compression, a new file once one would pass the size limit;
* ``datasets/feature_utils.py``: ``get_hf_features_from_features`` (shape (1,) is a scalar column,
  shape (k,) a fixed-size list of k) and ``io_utils.py``: ``write_info`` / ``write_stats`` (JSON,
  indent 4), ``write_tasks`` (``pandas.DataFrame.to_parquet`` with the task strings as index);
* ``datasets/compute_stats.py``: ``compute_episode_stats`` (per episode and feature: min, max,
  mean, std, count and the quantiles 1, 10, 50, 90, 99 %; bool features as numbers) and
  ``aggregate_stats`` (the dataset's: count-weighted mean, pooled variance, min of mins, max of
  maxes, and for quantiles the envelope: the min over episodes for q <= 50, the max above);
* ``scripts/convert_dataset_v21_to_v30.py``: the same layout written in one pass.

Two deliberate differences in *how* stats are computed (the keys and meaning are LeRobot's): in
float64 (LeRobot accumulates float32 data in float32), and per-episode quantiles exactly
(``numpy.quantile``, linear) where LeRobot estimates them from a 5,000-bin histogram.

Features (``n`` arm joints): ``observation.state`` ``[q, qd]`` (2n, float32), ``action`` the
expert's label (n, float32: rad/s^2 under ``computed_torque``, N*m beyond gravity/Coriolis under
``bias``), ``observation.environment_state`` the Cartesian target (3), ``observation.ee_pos`` (3),
``observation.joint_target`` the episode's IK joint target (n, float64, the HDF5 ``q_target`` on
every step), and the rest of each step as recorded: ``applied_torque`` (n), ``mpc_solved`` (bool:
the HDF5 ``valid``), ``mpc_solve_time`` (s), ``saturated_substeps`` (int32). Every step of every
episode is written, values bit-identical to the HDF5 file; episodes in reading order (files in the
order given, shard directories sorted, episodes by index). LeRobot itself is not a dependency
(its package pins an older torch than this project's): the layout is checked by this project's
tests against the schema above.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone import __version__
from mpc_clone.core.dataset import iter_episodes, resolve_paths, validate
from mpc_clone.core.errors import InputError
from mpc_clone.core.robot import Robot

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000  # max files per chunk directory
DEFAULT_DATA_FILE_SIZE_IN_MB = 100  # a new data file once the current one would pass this
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200  # stated in info.json; no videos are written
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
INFO_PATH, STATS_PATH, TASKS_PATH, PROVENANCE_PATH = (
    "meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/mpc_clone.json",
)  # fmt: skip
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)
DEFAULT_TASK = "Move the end effector to the target position and hold it there."
# LeRobot feature <- HDF5 dataset of an episode
SOURCES = {
    "observation.state": "states",
    "observation.environment_state": "targets",
    "observation.ee_pos": "ee_pos",
    "observation.joint_target": "q_target",
    "action": "actions",
    "applied_torque": "torques",
    "mpc_solved": "valid",
    "mpc_solve_time": "solve_time",
    "saturated_substeps": "saturated",
}


def features_for(joints: list[str], actuation: str) -> dict[str, dict[str, Any]]:
    """The ``features`` of ``info.json`` (the dataset's own, then LeRobot's defaults)."""
    unit = "acc" if actuation == "computed_torque" else "torque"

    def vec(dtype: str, names: list[str]) -> dict[str, Any]:
        return {"dtype": dtype, "shape": [len(names)], "names": names}

    return {
        "observation.state": vec("float32", [f"{j}.pos" for j in joints] + [f"{j}.vel" for j in joints]),
        "observation.environment_state": vec("float32", ["target.x", "target.y", "target.z"]),
        "observation.ee_pos": vec("float32", ["ee.x", "ee.y", "ee.z"]),
        "observation.joint_target": vec("float64", [f"{j}.pos" for j in joints]),
        "action": vec("float32", [f"{j}.{unit}" for j in joints]),
        "applied_torque": vec("float32", [f"{j}.torque" for j in joints]),
        "mpc_solved": {"dtype": "bool", "shape": [1], "names": None},
        "mpc_solve_time": {"dtype": "float32", "shape": [1], "names": None},
        "saturated_substeps": {"dtype": "int32", "shape": [1], "names": None},
        **{k: dict(v) for k, v in DEFAULT_FEATURES.items()},
    }


def arrow_type(feature: dict[str, Any]):
    """The parquet column type LeRobot's ``get_hf_features_from_features`` gives a feature: a
    scalar for shape (1,), a fixed-size list for shape (k,)."""
    import pyarrow as pa

    scalar = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
              "bool": pa.bool_()}[feature["dtype"]]  # fmt: skip
    shape = feature["shape"]
    return scalar if list(shape) == [1] else pa.list_(scalar, int(shape[0]))


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-episode stats of one feature, ``(T, k)`` or ``(T,)`` -> arrays of shape (k,)
    or (1,) (``count`` always (1,)); fewer than 2 rows: quantiles = mean, as LeRobot."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(len(x), -1)
    stats = {
        "min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }  # fmt: skip
    for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
        stats[key] = np.quantile(x, q, axis=0) if len(x) >= 2 else stats["mean"].copy()
    return stats


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's ``aggregate_feature_stats`` of one feature over episodes."""
    means = np.stack([s["mean"] for s in per_episode])
    variances = np.stack([s["std"] ** 2 for s in per_episode])
    counts = np.stack([s["count"] for s in per_episode]).astype(np.float64)  # (E, 1)
    total = counts.sum(axis=0)
    mean = (means * counts).sum(axis=0) / total
    var = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
    out = {
        "min": np.min(np.stack([s["min"] for s in per_episode]), axis=0),
        "max": np.max(np.stack([s["max"] for s in per_episode]), axis=0),
        "mean": mean, "std": np.sqrt(var), "count": total.astype(np.int64),
    }  # fmt: skip
    for key in QUANTILE_KEYS:
        pick = np.min if int(key[1:]) <= 50 else np.max
        out[key] = pick(np.stack([s[key] for s in per_episode]), axis=0)
    return out


def _fps(control_period: float) -> int:
    fps = round(1.0 / control_period)
    if fps < 1 or abs(fps * control_period - 1.0) > 1e-9:
        raise InputError(
            f"LeRobot datasets need an integer fps; the data's control period {control_period} s gives"
            f" {1.0 / control_period:g} Hz"
        )
    return int(fps)


def _columns(rec, features: dict[str, dict], episode: int, start: int, fps: int) -> dict[str, np.ndarray]:
    t = len(rec)
    cols = {name: getattr(rec, src) for name, src in SOURCES.items() if src != "q_target"}
    cols["observation.joint_target"] = np.broadcast_to(rec.q_target, (t, len(rec.q_target)))
    frame = np.arange(t, dtype=np.int64)
    cols.update(
        timestamp=(frame / fps).astype(np.float32),  # LeRobot: frame_index / fps, stored as float32
        frame_index=frame, episode_index=np.full(t, episode, np.int64), index=start + frame,
        task_index=np.zeros(t, np.int64),
    )  # fmt: skip
    return {name: np.ascontiguousarray(cols[name], dtype=features[name]["dtype"]) for name in features}


def _table(cols: dict[str, np.ndarray], features: dict[str, dict]):
    import pyarrow as pa

    arrays = []
    for name, values in cols.items():
        typ = arrow_type(features[name])
        if pa.types.is_fixed_size_list(typ):
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), typ.value_type), type=typ))
        else:
            arrays.append(pa.array(values.reshape(-1), typ))
    return pa.Table.from_arrays(arrays, names=list(cols))


def _prepare_out(out: Path) -> tuple[Path, list[Path]]:
    """The temporary sibling of ``out`` to write in, and the parent directories made for it."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out} exists and is not empty: choose another --out")
    made = [d for d in [out.parent, *out.parent.parents] if not d.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent)), made


def _take_back(tmp: Path, made: list[Path]) -> None:
    """Remove the temporary directory and the parents made for it (deepest first; a directory
    someone else filled meanwhile stays)."""
    shutil.rmtree(tmp, ignore_errors=True)
    for d in made:
        try:
            d.rmdir()
        except OSError:
            break


def export_lerobot(
    data_paths: str | Path | Iterable[str | Path],
    out_dir: str | Path,
    task: str = DEFAULT_TASK,
    data_file_size_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB,
) -> dict[str, Any]:
    """Write the demonstrations ``data_paths`` into ``out_dir`` in LeRobot's v3.0 layout.

    Args:
        data_paths: an HDF5 dataset of this project (file, list of files or shard directory).
        out_dir: the dataset root (created; refused when it exists and is not empty). Written in a
            temporary sibling and renamed at the end: an error or interrupt leaves nothing (nor the
            parent directories made for it).
        task: the natural-language task of every episode (``meta/tasks.parquet``).
        data_file_size_mb: start a new data file once the current one would pass this many MB
            (LeRobot's ``data_files_size_in_mb``, estimated from the uncompressed Arrow size).

    Returns:
        The ``info.json`` written.
    """
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    if int(data_file_size_mb) < 1:
        raise InputError(f"data_file_size_mb must be >= 1, got {data_file_size_mb}")
    if not str(task).strip():
        raise InputError("the task description must not be empty")
    info_h5 = validate(data_paths)  # one clear DatasetError before anything is written
    head = info_h5.header
    robot = Robot.from_header(head)
    fps = _fps(float(head["control_period"]))
    features = features_for([j.name for j in robot.joints], str(head["actuation"]))
    out = Path(out_dir)
    tmp, made = _prepare_out(out)
    try:
        writer, chunk, file, file_bytes, file_frames = None, 0, 0, 0, 0
        limit = int(data_file_size_mb) * 1024**2
        rows, per_feature, frames = [], {name: [] for name in features}, 0
        for k, rec in enumerate(iter_episodes(resolve_paths(data_paths), check=False)):
            cols = _columns(rec, features, k, frames, fps)
            table = _table(cols, features)
            average = file_bytes / file_frames if file_frames else 0.0
            if writer is not None and file_bytes + average * len(rec) >= limit:  # LeRobot's rule
                writer.close()
                writer, file_bytes, file_frames = None, 0, 0
                chunk, file = (chunk + 1, 0) if file == DEFAULT_CHUNK_SIZE - 1 else (chunk, file + 1)
            if writer is None:
                path = tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True)
            writer.write_table(table)  # one row group per episode
            file_bytes, file_frames = file_bytes + table.nbytes, file_frames + len(rec)
            stats = {name: feature_stats(values) for name, values in cols.items()}
            for name, st in stats.items():
                per_feature[name].append(st)
            a = rec.attrs
            rows.append({
                "episode_index": k, "tasks": [task], "length": len(rec),
                "data/chunk_index": chunk, "data/file_index": file,
                "dataset_from_index": frames, "dataset_to_index": frames + len(rec),
                **{f"stats/{name}/{key}": st[key].tolist() for name, st in stats.items() for key in STAT_KEYS},
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "source.origin": str(a["origin"]), "source.round": int(a["round"]), "source.seed": int(a["seed"]),
                "source.index": int(rec.index),
            })  # fmt: skip
            frames += len(rec)
        writer.close()
        path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path, compression="snappy", use_dictionary=True)
        pd.DataFrame({"task_index": [0]}, index=pd.Index([task], name="task")).to_parquet(tmp / TASKS_PATH)
        stats = {name: {k: v.tolist() for k, v in aggregate_stats(per_feature[name]).items()} for name in features}
        _write_json(tmp / STATS_PATH, stats)
        info = {
            "codebase_version": CODEBASE_VERSION, "fps": fps, "features": features,
            "total_episodes": len(rows), "total_frames": frames, "total_tasks": 1,
            "chunks_size": DEFAULT_CHUNK_SIZE, "data_files_size_in_mb": int(data_file_size_mb),
            "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB, "data_path": DATA_PATH, "video_path": None,
            "robot_type": robot.model.names.split(b"\0", 1)[0].decode() or "mujoco_arm",
            "splits": {"train": f"0:{len(rows)}"},
        }  # fmt: skip
        _write_json(tmp / INFO_PATH, info)
        _write_json(tmp / PROVENANCE_PATH, _provenance(info_h5, head, features, robot))
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(tmp, out)
    except BaseException:
        _take_back(tmp, made)
        raise
    return info


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False))  # LeRobot's write_json


def _provenance(info_h5, head: dict[str, Any], features: dict[str, dict], robot: Robot) -> dict[str, Any]:
    """What LeRobot's schema has no place for: the source files, the arm, the expert, the labels."""
    keep = ("actuation", "control_period", "expert_params", "profile", "profile_params", "seed", "schema_version")
    return {
        "written_by": f"mpc-clone {__version__}",
        "source_files": [str(p) for p in info_h5.paths],
        "source_fingerprint": info_h5.fingerprint,
        "feature_sources": {name: f"/episodes/*/{src}" for name, src in SOURCES.items() if name in features},
        "action_units": "rad/s^2 (joint acceleration)"
        if head["actuation"] == "computed_torque"
        else "N*m (beyond qfrc_bias)",
        "header": {k: head[k] for k in keep if k in head},
        "robot": robot.header_attrs(),  # Robot.from_header(...) rebuilds the arm
    }
