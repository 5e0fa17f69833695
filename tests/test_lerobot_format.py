"""LeRobot v3.0 export: every step read back from the parquet files equals the HDF5 file (0
difference), and the layout is the schema of LeRobot's own code (see the module docstring of
`mpc_clone.lerobot_format` for the files it was taken from). LeRobot cannot be installed next to
this project's torch, so its reading path is replayed here with pyarrow and pandas."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mpc_clone.core.dataset import DatasetError, DatasetWriter, EpisodeRecord, iter_episodes
from mpc_clone.core.errors import InputError
from mpc_clone.core.robot import Robot
from mpc_clone.lerobot_format import DEFAULT_TASK, QUANTILE_KEYS, SOURCES, export_lerobot, feature_stats

# LeRobot's DatasetInfo fields (src/lerobot/datasets/utils.py), "tools" being optional
INFO_KEYS = {
    "codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits",
}  # fmt: skip
# LeRobot's DEFAULT_FEATURES (src/lerobot/utils/constants.py)
DEFAULTS = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
EPISODE_COLUMNS = {
    "episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
    "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index",
}  # fmt: skip
STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(), "bool": pa.bool_()}


@pytest.fixture(scope="module")
def two_files(tiny_dataset, tmp_path_factory, paper_robot):
    """The tiny dataset (seed 0) and 3 more episodes of another seed: read together."""
    from mpc_clone.core.generation import PROFILES, generate

    other = tmp_path_factory.mktemp("lerobot") / "seed1.h5"
    generate(other, 3, seed=1, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=12))
    return [tiny_dataset, other]


@pytest.fixture(scope="module")
def exported(two_files, tmp_path_factory):
    out = tmp_path_factory.mktemp("lr") / "ds"
    info = export_lerobot(two_files, out)
    return out, info


def read_data(root: Path, info: dict) -> pa.Table:
    """LeRobot's load_nested_dataset: every data/*/*.parquet, sorted, concatenated."""
    paths = sorted((root / "data").glob("*/*.parquet"))
    assert paths and all(p.relative_to(root).as_posix().startswith("data/chunk-") for p in paths)
    return pa.concat_tables([pq.read_table(p) for p in paths])


def test_the_layout_is_lerobots_v3(exported, two_files):
    root, info = exported
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet"):  # fmt: skip
        assert (root / rel).is_file(), rel
    on_disk = json.loads((root / "meta/info.json").read_text())
    assert on_disk == info and set(info) == INFO_KEYS
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and isinstance(info["fps"], int)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["robot_type"] == "arm3dof"
    assert (info["total_episodes"], info["total_tasks"], info["splits"]) == (23, 1, {"train": "0:23"})
    features = info["features"]
    assert list(features)[-5:] == list(DEFAULTS) and all(features[k] == v for k, v in DEFAULTS.items())
    assert features["observation.state"]["shape"] == [6] and features["action"]["shape"] == [3]
    assert features["observation.state"]["names"][:2] == ["joint1.pos", "joint2.pos"]
    assert features["action"]["names"] == ["joint1.acc", "joint2.acc", "joint3.acc"]  # computed_torque labels
    assert not [k for k in features if "/" in k]  # LeRobot refuses '/' in feature names
    for name, ft in features.items():
        assert len(ft["names"] or [None] * ft["shape"][0]) == ft["shape"][0], name
    schema = read_data(root, info).schema
    assert schema.names == list(features)
    for name, ft in features.items():  # get_hf_features_from_features: (1,) scalar, (k,) fixed-size list
        want = ARROW[ft["dtype"]] if ft["shape"] == [1] else pa.list_(ARROW[ft["dtype"]], ft["shape"][0])
        assert schema.field(name).type == want, name
    tasks = pd.read_parquet(root / "meta/tasks.parquet")  # LeRobot's load_tasks + get_task_index
    tasks.index.name = "task"
    assert int(tasks.loc[DEFAULT_TASK].task_index) == 0 and len(tasks) == 1


def test_every_step_equals_the_hdf5_file(exported, two_files):
    root, info = exported
    table = read_data(root, info)
    fps = info["fps"]
    assert table.num_rows == info["total_frames"] == sum(len(r) for r in iter_episodes(two_files))
    np.testing.assert_array_equal(table.column("index").to_numpy(), np.arange(table.num_rows))
    episode_index = table.column("episode_index").to_numpy()
    for k, rec in enumerate(iter_episodes(two_files)):
        rows = np.nonzero(episode_index == k)[0]
        assert len(rows) == len(rec) and np.all(np.diff(rows) == 1)
        part = table.slice(int(rows[0]), len(rows))
        for name, src in SOURCES.items():
            col = part.column(name).combine_chunks()
            got = (
                col.flatten().to_numpy(zero_copy_only=False)
                if pa.types.is_fixed_size_list(col.type)
                else col.to_numpy(zero_copy_only=False)
            )
            want = getattr(rec, src)
            if src == "q_target":
                want = np.broadcast_to(want, (len(rec), len(want)))
            got = got.reshape(np.shape(want))
            assert got.dtype == want.dtype, name
            np.testing.assert_array_equal(got, want, err_msg=name)  # 0 difference
        frame = part.column("frame_index").to_numpy()
        np.testing.assert_array_equal(frame, np.arange(len(rec)))
        stamps = part.column("timestamp").to_numpy()
        np.testing.assert_array_equal(stamps, (frame / fps).astype(np.float32))
        assert np.all(np.abs(np.diff(stamps) - 1 / fps) <= 1e-4)  # LeRobot's timestamp check (tolerance_s)
        assert set(part.column("task_index").to_numpy()) == {0}


def test_episode_index_and_stats(exported, two_files):
    root, info = exported
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pandas()
    features = info["features"]
    want_stats = {f"stats/{f}/{s}" for f in features for s in STATS}
    assert EPISODE_COLUMNS | want_stats <= set(episodes.columns)
    assert list(episodes["episode_index"]) == list(range(info["total_episodes"]))
    assert list(episodes["dataset_from_index"]) == [0, *episodes["dataset_to_index"][:-1]]  # contiguous ranges
    assert list(episodes["length"]) == list(episodes["dataset_to_index"] - episodes["dataset_from_index"])
    assert episodes["dataset_to_index"].iloc[-1] == info["total_frames"]
    assert all(list(t) == [DEFAULT_TASK] for t in episodes["tasks"])
    recs = list(iter_episodes(two_files))
    assert [(o, s, i) for o, s, i in zip(episodes["source.origin"], episodes["source.seed"], episodes["source.index"],
            strict=True)] == [(r.attrs["origin"], r.attrs["seed"], r.index) for r in recs]  # fmt: skip
    for k in (0, len(recs) - 1):  # per-episode stats: exact quantiles of the episode's rows
        actions = recs[k].actions.astype(np.float64)
        np.testing.assert_array_equal(episodes["stats/action/q50"][k], np.quantile(actions, 0.5, axis=0))
        assert list(episodes["stats/action/count"][k]) == [len(recs[k])]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(features) and all(set(s) == STATS for s in stats.values())
    table = read_data(root, info)
    state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False)).astype(np.float64)
    np.testing.assert_array_equal(stats["observation.state"]["min"], state.min(0))
    np.testing.assert_array_equal(stats["observation.state"]["max"], state.max(0))
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-9, atol=1e-12)
    assert stats["index"]["count"] == [info["total_frames"]] and stats["index"]["max"] == [info["total_frames"] - 1]
    per = [feature_stats(r.actions) for r in recs]  # the envelope of LeRobot's aggregate_stats
    for key in QUANTILE_KEYS:
        pick = np.min if int(key[1:]) <= 50 else np.max
        np.testing.assert_array_equal(stats["action"][key], pick([p[key] for p in per], axis=0))
    assert json.loads((root / "meta/mpc_clone.json").read_text())["robot"]["robot_sha256"] == Robot().sha256


def test_big_data_rolls_over_to_new_files(tiny_dataset, tmp_path):
    """A new data file once the current one would pass data_files_size_in_mb; no episode is split."""
    with h5py.File(tiny_dataset) as f:
        head = {k: f.attrs[k] for k in f.attrs if k not in ("complete", "stop_reasons", "target_rejection")}
    rng = np.random.default_rng(0)
    path, t = tmp_path / "big.h5", 500
    with DatasetWriter(path, head) as w:
        for i in range(40):  # 20,000 steps, about 2.8 MB of columns
            w.write_episode(EpisodeRecord(
                index=i, states=rng.normal(size=(t, 6)), targets=rng.normal(size=(t, 3)),
                actions=rng.normal(size=(t, 3)), torques=rng.normal(size=(t, 3)), ee_pos=rng.normal(size=(t, 3)),
                valid=rng.random(t) > 0.1, solve_time=rng.random(t), saturated=rng.integers(0, 5, t),
                q_target=rng.normal(size=3),
            ))  # fmt: skip
        w.finish()
    info = export_lerobot(path, tmp_path / "ds", data_file_size_mb=1)
    files = sorted((tmp_path / "ds" / "data" / "chunk-000").glob("*.parquet"))
    assert len(files) >= 2 and info["data_files_size_in_mb"] == 1
    episodes = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").to_pandas()
    for _, ep in episodes.iterrows():  # LeRobot's get_data_file_path finds each episode's rows whole
        data = pq.read_table(tmp_path / "ds" / info["data_path"].format(
            chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]))  # fmt: skip
        index = data.column("index").to_numpy()
        assert set(range(ep["dataset_from_index"], ep["dataset_to_index"])) <= set(index.tolist())
    assert sorted(episodes["data/file_index"].unique()) == list(range(len(files)))
    assert all(pq.ParquetFile(f).metadata.num_rows % t == 0 for f in files)


def test_bad_input_leaves_nothing_behind(tiny_dataset, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        export_lerobot(tiny_dataset, tmp_path / "full")
    with pytest.raises(DatasetError, match="not found"):
        export_lerobot(tmp_path / "missing.h5", tmp_path / "out")
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        export_lerobot(bad, tmp_path / "out")
    with pytest.raises(InputError, match="data_file_size_mb"):
        export_lerobot(tiny_dataset, tmp_path / "out", data_file_size_mb=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.h5", "full"]
    (tmp_path / "empty").mkdir()  # an existing empty folder is used
    export_lerobot(tiny_dataset, tmp_path / "empty")
    assert (tmp_path / "empty" / "meta" / "info.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.h5", "empty", "full"]
