"""`mpc-clone export-data DATA ... --format lerobot --out DIR`: the LeRobot v3.0 dataset of the
inputs (read as one dataset), what it prints, and every refusal before any work, each one line,
exit 2, nothing left behind (tests/test_lerobot_format.py checks the layout and every step)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from mpc_clone.core.dataset import iter_episodes, validate
from mpc_clone.workflows.cli import main


def _files(root: Path) -> set[Path]:
    return set(root.rglob("*"))


def _refused(argv, capsys, *needles) -> None:
    assert main([str(a) for a in argv]) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    assert len([line for line in captured.out.splitlines() if line.strip()]) <= 3, captured.out
    flat = " ".join(captured.out.split())
    for needle in needles:
        assert needle in flat, (needle, captured.out)


def test_export_data_writes_the_lerobot_dataset_and_says_what_and_where(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "deep" / "lerobot"
    argv = ["export-data", str(tiny_dataset), str(tiny_dataset), "--format", "lerobot", "--out", str(out)]
    _refused(argv, capsys, "expert seed 0 episode 0 also in")  # read as one dataset: no episode twice
    assert _files(tmp_path) == set()
    argv = ["export-data", str(tiny_dataset), "--format", "lerobot", "--out", str(out), "--task", "reach it"]
    assert main(argv + ["--data-file-size-mb", "1"]) == 0
    flat = " ".join(capsys.readouterr().out.split())
    info = json.loads((out / "meta" / "info.json").read_text())
    ds = validate(tiny_dataset)
    assert info["total_episodes"] == ds.episodes == 20 and info["total_frames"] == ds.samples
    assert info["data_files_size_in_mb"] == 1 and info["fps"] == 20
    assert f"wrote 20 episodes ({ds.samples} frames at 20 fps, robot type arm3dof)" in flat and str(out) in flat
    table = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert table.num_rows == sum(len(r) for r in iter_episodes(tiny_dataset))
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pandas()
    assert list(tasks.index) == ["reach it"]
    assert sorted(p.name for p in out.parent.iterdir()) == ["lerobot"]  # no staging sibling left


def test_an_out_that_exists_is_refused(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "full"
    out.mkdir()
    (out / "keep.txt").write_text("keep me")
    argv = ["export-data", tiny_dataset, "--format", "lerobot", "--out", out]
    _refused(argv, capsys, f"--out {out} exists and is not empty")
    assert _files(tmp_path) == {out, out / "keep.txt"} and (out / "keep.txt").read_text() == "keep me"
    _refused(["export-data", tiny_dataset, "--format", "lerobot", "--out", out / "keep.txt"], capsys,
             "is a file, not a directory")  # fmt: skip
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty directory is fine
    assert main(["export-data", str(tiny_dataset), "--format", "lerobot", "--out", str(empty)]) == 0
    assert (empty / "meta" / "info.json").is_file()


@pytest.mark.parametrize("kind", ["json", "empty_h5", "missing", "directory"])
def test_a_non_dataset_input_is_named_and_nothing_is_written(kind, tiny_dataset, tmp_path, capsys):
    import h5py

    bad = tmp_path / {"json": "e.json", "empty_h5": "x.h5", "missing": "nope.h5", "directory": "shards"}[kind]
    if kind == "json":
        bad.write_text("{}")
    elif kind == "empty_h5":
        h5py.File(bad, "w").close()
    elif kind == "directory":
        bad.mkdir()
        (bad / "notes.txt").write_text("")
    needle = {
        "json": f"{bad} is not a readable HDF5 file",
        "empty_h5": f"{bad}: no schema_version attribute: not an mpc-clone dataset",
        "missing": f"dataset not found: {bad}",
        "directory": f"directory {bad} holds no .h5 shard files",
    }[kind]
    before = _files(tmp_path)
    out = tmp_path / "made" / "for" / "it"
    _refused(["export-data", tiny_dataset, bad, "--format", "lerobot", "--out", out], capsys, needle)
    assert _files(tmp_path) == before  # neither --out nor the parents it would have needed


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--data-file-size-mb", "0"], "--data-file-size-mb must be >= 1, got 0"),
        (["--task", " "], "--task must not be empty"),
        (["--format", "hdf5"], "argument --format: invalid choice: 'hdf5'"),
    ],
)
def test_bad_flags_are_refused_before_reading_the_data(flags, needle, tmp_path, capsys, monkeypatch):
    def reached(*args, **kwargs):
        raise AssertionError("the command read the data before refusing its flags")

    monkeypatch.setattr("mpc_clone.lerobot_format.validate", reached)
    argv = ["export-data", tmp_path / "any.h5", "--out", tmp_path / "out"]
    _refused(argv + (flags if "--format" in flags else ["--format", "lerobot", *flags]), capsys, needle)
    assert _files(tmp_path) == set()
