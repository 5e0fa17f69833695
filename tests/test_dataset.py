"""Generation and the HDF5 dataset: determinism, shards, crash safety, validation."""

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import h5py
import numpy as np
import pytest

from mpc_clone.core.dataset import DatasetError, iter_episodes, validate
from mpc_clone.core.generation import PROFILES, generate, parse_shard
from mpc_clone.workflows.cli import main

SHORT = replace(PROFILES["coverage"], steps=30)


def _arrays(path):
    return {r.index: r for r in iter_episodes(path)}


def _assert_same(a, b):
    assert sorted(a) == sorted(b)
    for i in a:
        for key in ("states", "targets", "actions", "torques", "ee_pos", "valid", "saturated", "q_target"):
            np.testing.assert_array_equal(getattr(a[i], key), getattr(b[i], key), err_msg=f"episode {i} {key}")


@pytest.fixture(scope="module")
def one_worker_file(tmp_path_factory, paper_robot):
    path = tmp_path_factory.mktemp("gen") / "w1.h5"
    generate(path, 6, seed=5, robot=paper_robot, workers=1, profile=SHORT)
    return path


def test_same_seed_same_arrays_for_1_and_2_workers(one_worker_file, tmp_path, paper_robot):
    two = tmp_path / "w2.h5"
    generate(two, 6, seed=5, robot=paper_robot, workers=2, profile=SHORT)
    _assert_same(_arrays(one_worker_file), _arrays(two))


def test_shards_together_equal_the_single_file(one_worker_file, tmp_path, paper_robot):
    shards = tmp_path / "shards"
    for i in range(3):
        generate(shards / f"part{i}.h5", 6, seed=5, robot=paper_robot, shard=(i, 3), profile=SHORT)
    _assert_same(_arrays(one_worker_file), _arrays(shards))
    info = validate(shards)
    assert info.episodes == 6 and len(info.paths) == 3
    # a list of files is accepted too
    assert validate([shards / "part0.h5", shards / "part2.h5"]).episodes == 4


def test_schema_contents(one_worker_file, paper_robot):
    info = validate(one_worker_file)
    assert info.complete and info.episodes == 6 and info.samples == 6 * 30
    with h5py.File(one_worker_file) as f:
        assert f.attrs["robot_sha256"] == paper_robot.sha256
        assert f.attrs["robot_mjcf"] == paper_robot.xml
        g = f["episodes/000003"]
        assert g["states"].shape == (30, 6) and g["states"].dtype == np.float32
        assert g["actions"].shape == (30, 3) and g["q_target"].shape == (3,)
        assert g.attrs["index"] == 3 and "final_error" in g.attrs
        np.testing.assert_allclose(paper_robot.fk(g["q_target"][()]), g["targets"][0], atol=1e-4)
    rec = next(iter_episodes(one_worker_file))
    # random starts: the first state is the episode's q0
    np.testing.assert_allclose(rec.states[0, :3], rec.attrs["q0"], atol=1e-6)


def test_paper_profile_stops_at_2cm_and_records_dropped_episodes(tmp_path, paper_robot):
    prof = replace(PROFILES["paper"], steps=50)  # too short for some targets: those are dropped
    path = tmp_path / "paper.h5"
    res = generate(path, 6, seed=2, robot=paper_robot, profile=prof)
    info = validate(path)
    assert info.episodes + info.skipped == 6 and res.skipped == info.skipped
    for rec in iter_episodes(path):
        assert rec.attrs["reached"]
        err = np.linalg.norm(rec.ee_pos - rec.targets, axis=1)
        assert np.all(err >= 0.02)  # only steps before the first entry into 2 cm
        np.testing.assert_array_equal(rec.states[0], 0.0)
    # resume has nothing left to do: dropped episodes count as done
    again = generate(path, 6, seed=2, robot=paper_robot, profile=prof, resume=True)
    assert again.written == 0 and again.skipped == 0 and again.already_done == 6


def test_existing_file_is_never_overwritten(one_worker_file, paper_robot):
    before = one_worker_file.read_bytes()
    with pytest.raises(DatasetError, match="exists: pass --resume"):
        generate(one_worker_file, 6, seed=5, robot=paper_robot, profile=SHORT)
    assert one_worker_file.read_bytes() == before


def test_resume_refuses_a_different_run(one_worker_file, paper_robot):
    before = one_worker_file.read_bytes()
    with pytest.raises(DatasetError, match="its seed is 5 but this run asks for 6"):
        generate(one_worker_file, 6, seed=6, robot=paper_robot, profile=SHORT, resume=True)
    from mpc_clone.core.expert import ExpertSpec

    # another expert: the fields that differ, not two records in full
    with pytest.raises(DatasetError, match=r"expert_params differ from this run's in assumed_delay: \"\(absent\)\""
                       r" -> 1, observer_gain: \"\(absent\)\" -> 0.2, offset_free: \"\(absent\)\" -> true \(write"):
        generate(one_worker_file, 6, seed=5, robot=paper_robot, profile=SHORT, resume=True,
                 expert=ExpertSpec(offset_free=True))  # fmt: skip
    assert one_worker_file.read_bytes() == before


def test_kill_9_then_resume(tmp_path, one_worker_file, paper_robot):
    """A real generator process is SIGKILLed mid-run; the file keeps only whole episodes."""
    path = tmp_path / "killed.h5"
    cmd = [sys.executable, "-m", "mpc_clone.workflows.cli", "generate", "--out", str(path)]
    cmd += ["--episodes", "60", "--seed", "5", "--steps", "30"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while time.time() < deadline and (not path.exists() or path.stat().st_size < 60_000):
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    info = validate(path)  # readable, every visible episode whole
    assert 0 < info.episodes < 60 and not info.complete
    for rec in iter_episodes(path):
        assert len(rec) == 30
    assert main(["generate", "--out", str(path), "--episodes", "60", "--seed", "5", "--steps", "30", "--resume"]) == 0
    done = validate(path)
    assert done.complete and done.episodes == 60
    recs = _arrays(path)
    assert sorted(recs) == list(range(60))
    # same arrays as an uninterrupted run of the same seed
    ref = _arrays(one_worker_file)
    _assert_same({i: recs[i] for i in ref}, ref)


def test_parse_shard():
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)


# ---------------------------------------------------------------------- broken files
def _copy(src, dst):
    dst.write_bytes(src.read_bytes())
    return dst


def _break(kind, path):
    if kind == "not_hdf5":
        path.write_text("states,targets,actions\n1,2,3\n")
    elif kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        with h5py.File(path, "a") as f:
            g = f["episodes/000002"]
            if kind == "missing_dataset":
                del g["actions"]
            elif kind == "wrong_shape":
                del g["actions"]
                g.create_dataset("actions", data=np.zeros((30, 2), dtype="float32"))
            elif kind == "nan":
                g["states"][4, 1] = np.nan
            elif kind == "schema_version":
                f.attrs["schema_version"] = 99
            elif kind == "robot_hash":
                f.attrs["robot_mjcf"] = "<mujoco/>"
            elif kind == "zero_steps":
                for key in list(g):
                    if key != "q_target":
                        data = g[key][()]
                        del g[key]
                        g.create_dataset(key, data=data[:0])
            elif kind == "no_episodes":
                for name in list(f["episodes"]):
                    del f["episodes"][name]


@pytest.mark.parametrize(
    "kind,message",
    [
        ("not_hdf5", "not a readable HDF5 file"),
        ("truncated", "not a readable HDF5 file"),
        ("missing_dataset", "000002: missing dataset 'actions'"),
        ("wrong_shape", "000002/actions: shape (30, 2), expected (T, 3)"),
        ("nan", "000002/states: 1 NaN/inf values"),
        ("schema_version", "unknown schema version 99"),
        ("robot_hash", "robot_sha256 does not match"),
        ("zero_steps", "000002: an episode of 0 steps"),
        ("no_episodes", "the dataset holds no episodes"),
    ],
)
def test_check_broken_files(kind, message, one_worker_file, tmp_path, capsys):
    path = _copy(one_worker_file, tmp_path / f"{kind}.h5")
    _break(kind, path)
    assert main(["check", str(path)]) == 2
    out = capsys.readouterr().out
    assert message in " ".join(out.split()), out
    assert "Traceback" not in out


def test_check_good_file_prints_summary(one_worker_file, capsys):
    assert main(["check", str(one_worker_file)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "dataset ok" in out and "180 (180 valid for training)" in out and "coverage" in out
    assert "expert: 6" in out


def test_check_missing_path(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nope.h5")]) == 2
    assert "dataset not found" in capsys.readouterr().out


def test_unreachable_target_region_fails_before_any_file(tmp_path, two_link_path, capsys):
    out = tmp_path / "never.h5"
    args = ["generate", "--out", str(out), "--episodes", "2", "--seed", "0", "--robot", str(two_link_path)]
    assert main(args + ["--site", "tip", "--sampler", "cylindrical"]) == 2
    assert "joint-space sampler" in capsys.readouterr().out
    assert not out.exists()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["--episodes", "-1"], "--episodes must be >= 1, got -1"),
        (["--steps", "0"], "--steps must be >= 1, got 0"),
        (["--steps", "-5"], "--steps must be >= 1, got -5"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
        (["--workers", "-3"], "--workers must be >= 1, got -3"),
        (["--dart-noise", "-1"], "--dart-noise must be >= 0"),
    ],
)
def test_bad_generate_counts_exit_2_and_leave_no_file(flags, message, tmp_path, capsys):
    out = tmp_path / "bad.h5"
    base = {"--episodes": "2", "--seed": "0"}
    for flag, value in zip(flags[::2], flags[1::2], strict=True):
        base[flag] = value
    args = ["generate", "--out", str(out)] + [x for kv in base.items() for x in kv]
    assert main(args) == 2
    text = capsys.readouterr().out
    assert message in text and "Traceback" not in text
    assert not out.exists()


def test_dart_labels_are_the_clean_mpc_action_at_the_visited_state(tmp_path, paper_robot):
    from mpc_clone.core.expert import ExpertSpec, label_states

    prof = replace(SHORT, dart_noise=2.0)
    path = tmp_path / "dart.h5"
    generate(path, 2, seed=3, robot=paper_robot, profile=prof)
    generate(tmp_path / "clean.h5", 2, seed=3, robot=paper_robot, profile=SHORT)
    clean = _arrays(tmp_path / "clean.h5")
    spec = ExpertSpec()
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    for rec in iter_episodes(path):
        assert rec.attrs["origin"] == "dart"
        labels, solved = label_states(expert, sim, rec.q_target, rec.states.astype(float))
        assert solved.all()
        # the recorded label is the expert's action at that (float32-stored) state
        np.testing.assert_allclose(rec.actions, labels, atol=2e-3)
        # and the executed action was not the label: the trajectory left the clean one
        assert np.abs(rec.states[5:] - clean[rec.index].states[5:]).max() > 1e-3
    with h5py.File(path) as f:
        assert f.attrs["origin"] == "dart" and '"dart_noise": 2.0' in f.attrs["profile_params"]


def test_files_of_different_seeds_and_origins_are_read_together(one_worker_file, tmp_path, paper_robot):
    other = tmp_path / "seed6.h5"
    generate(other, 3, seed=6, robot=paper_robot, profile=SHORT)  # indices 0..2 again, another seed
    dart = tmp_path / "dart5.h5"
    generate(dart, 2, seed=5, robot=paper_robot, profile=replace(SHORT, dart_noise=1.0))  # same seed, DART
    info = validate([one_worker_file, other, dart])
    assert info.episodes == 11 and info.origins == {"expert": 9, "dart": 2}
    keys = [r.key for r in iter_episodes([one_worker_file, other, dart])]
    assert len(set(keys)) == 11 and ("expert", 0, 6, 0) in keys and ("dart", 0, 5, 0) in keys
    # the same file twice is refused: the same episode would count double
    with pytest.raises(DatasetError, match="expert seed 5 episode 0 also in"):
        validate([one_worker_file, _copy(one_worker_file, tmp_path / "copy.h5")])


def test_files_from_different_experts_are_not_mixed(one_worker_file, tmp_path, paper_robot):
    from mpc_clone.core.expert import ExpertSpec

    other = tmp_path / "margin.h5"
    generate(other, 2, seed=9, robot=paper_robot, profile=SHORT, expert=ExpertSpec(torque_margin=0.2))
    with pytest.raises(DatasetError, match="expert_params"):
        validate([one_worker_file, other])


def test_dart_episodes_run_to_the_horizon(tmp_path, paper_robot):
    """Noise that keeps the arm jittering near its target is no stall with a cause: the episode
    keeps its holding steps (a stall without a cause used to cut DART episodes short)."""
    path = tmp_path / "dart_full.h5"
    generate(path, 4, seed=1, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=120, dart_noise=1.0))
    assert [len(r) for r in iter_episodes(path)] == [120] * 4
