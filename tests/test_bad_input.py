"""The bad-input table of issue 11, through the command line: each row ends with exit 2 and one message.

Rows and their tests:

* ``generate --episodes 0 / -1``, ``--steps 0 / -5``, ``--workers 0 / -3``: exit 2, no file left
  (test_dataset.py::test_bad_generate_counts_exit_2_and_leave_no_file);
* ``check`` on a file with 0 episodes or 0-step episodes
  (test_dataset.py::test_check_broken_files, kinds ``no_episodes`` and ``zero_steps``);
* ``fit`` on a 0-episode (or 0-step) file: here, ``test_fit_on_*``;
* ``evaluate --episodes 0 / -2``: here, ``test_bad_evaluate_counts_exit_2_and_write_nothing``;
* ``test --ckpt_path`` on another dataset or split: here, ``test_held_out_stages_*`` (refused
  unless ``--force_data true``).

The table of issue 23, below the line of that name, one test per row (each asserts the exit code,
at most 3 lines of output naming the problem, and that nothing was left behind; "before the work"
is asserted by making the work itself fail if it is reached): a negative seed, outputs that cannot
be written, Ctrl-C (a real SIGINT to the process group of ``generate`` and ``evaluate``), relabel's
``--out`` and message, corrupt or unchecked exports, manifests missing, ``evaluate --out`` over a
file, a policy on another robot (another arm, a longer forearm), export from another directory and
with MLflow down, an interrupted export, ``compose --out`` a file, ``dagger --betas 1.5`` and a
missing ``--config``, MLflow runs of interrupted commands (KILLED), ``benchmark train --epochs 0``,
and a genuine bug. The four fit/test/validate rows are the Lightning wing's (tests/test_train.py).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import mlflow
import numpy as np
import pytest

from mpc_clone.workflows.cli import main

CONFIG = str(Path(__file__).parent.parent / "configs" / "mlp_small.yaml")
TINY = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
TINY += ["--trainer.log_every_n_steps", "1"]  # 2 batches: no "smaller than the logging interval"
TINY += ["--trainer.callbacks.every_n_epochs", "null", "--trainer.callbacks.episodes", "2"]
TINY += ["--trainer.callbacks.workers", "1", "--trainer.callbacks.latency_decisions", "0"]
TINY += ["--checkpoint.monitor", "val/loss"]


def _emptied(src: Path, dst: Path, kind: str) -> Path:
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        if kind == "no_episodes":
            for name in list(f["episodes"]):
                del f["episodes"][name]
        else:  # every episode of 0 steps
            for g in f["episodes"].values():
                for key in list(g):
                    if key != "q_target":
                        data = g[key][()]
                        del g[key]
                        g.create_dataset(key, data=data[:0])
    return dst


# ---------------------------------------------------------------------- fit on empty data
@pytest.mark.parametrize("kind, message", [("no_episodes", "holds no episodes"), ("zero_steps", "of 0 steps")])
def test_fit_on_empty_data_exits_2_with_one_message(kind, message, tiny_dataset, tmp_path, capsys):
    data = _emptied(tiny_dataset, tmp_path / f"{kind}.h5", kind)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = ["fit", "--config", CONFIG, "--data.path", str(data), "--trainer.logger.init_args.tracking_uri", uri]
    assert main(args) == 2
    out = capsys.readouterr().out
    assert message in " ".join(out.split()) and "Traceback" not in out
    assert len(out.strip().splitlines()) == 1, out
    # refused while the DataModule is built: no MLflow run exists
    client = mlflow.MlflowClient(uri)
    assert client.search_runs([e.experiment_id for e in client.search_experiments()]) == []


@pytest.mark.slow  # a shell start-up for one refusal: test_fit_on_empty_data_exits_2_with_one_message is its twin
def test_fit_on_a_0_episode_file_from_the_shell(tiny_dataset, tmp_path):
    data = _emptied(tiny_dataset, tmp_path / "empty.h5", "no_episodes")
    cmd = [sys.executable, "-m", "mpc_clone.workflows.cli", "fit", "--config", CONFIG, "--data.path", str(data)]
    cmd += ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp_path}/mlflow.db"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 2, res.stderr[-3000:]
    assert f"error: {data}: the dataset holds no episodes" in " ".join(res.stdout.split())
    assert "Traceback" not in res.stdout + res.stderr


# ---------------------------------------------------------------------- evaluate counts
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--episodes", "0"], "episodes must be >= 1, got 0"),
        (["--episodes", "-2"], "episodes must be >= 1, got -2"),
        (["--steps", "0"], "steps must be >= 1"),
        (["--workers", "0"], "workers must be >= 1"),
    ],
)
def test_bad_evaluate_counts_exit_2_and_write_nothing(flags, message, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--policy", "expert", *flags, "--out", str(out)]) == 2
    text = capsys.readouterr().out
    assert message in text and "Traceback" not in text
    assert not out.exists()


# ---------------------------------------------------------------------- held-out stages on other data
@pytest.fixture(scope="module")
def checkpoint(fitted_checkpoint, tmp_path_factory, paper_robot):
    """The session's tiny fit of the tiny dataset (split seed 0), its run, and a second dataset of another seed."""
    from mpc_clone.core.generation import PROFILES, generate

    fitted = fitted_checkpoint("mlp_small", "joint_error")
    other = tmp_path_factory.mktemp("held_out") / "other.h5"
    generate(other, 20, seed=1, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=30))
    return fitted.last, fitted.run_id, mlflow.MlflowClient(fitted.uri), other


def _held_out(stage, data, ckpt, *extra):
    # the fit's checkpoint settings (another monitor or root would not restore the callback's state)
    root = str(Path(ckpt).parent.parent)
    args = [stage, "--config", CONFIG, "--data.path", str(data), "--ckpt_path", ckpt, *TINY[-2:]]
    return args + ["--checkpoint.root", root, *extra]


def test_held_out_stages_are_refused_on_another_dataset(checkpoint, capsys):
    ckpt, run_id, client, other = checkpoint
    before = len(client.get_metric_history(run_id, "test/mse"))
    assert main(_held_out("test", other, ckpt)) == 2
    out = " ".join(capsys.readouterr().out.split())
    assert f"test of {ckpt} refused: dataset" in out and "is not the fit's" in out and "--force_data true" in out
    assert "Traceback" not in out
    assert len(client.get_metric_history(run_id, "test/mse")) == before  # nothing ran, nothing was logged


@pytest.mark.parametrize("stage", ["validate", "test", "predict"])
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--data.split_seed", "1"], "--data.split_seed 1 is not the fit's 0"),
        (["--data.test_fraction", "0.2"], "--data.test_fraction 0.2 is not the fit's 0.1"),
    ],
)
def test_held_out_stages_are_refused_on_another_split(stage, flags, message, checkpoint, tiny_dataset, capsys):
    ckpt, _, _, _ = checkpoint
    assert main(_held_out(stage, tiny_dataset, ckpt, *flags)) == 2
    out = " ".join(capsys.readouterr().out.split())
    assert f"{stage} of {ckpt} refused: {message}" in out  # the same dataset: only the split differs


def test_held_out_stages_run_when_forced(checkpoint, capsys):
    ckpt, run_id, client, other = checkpoint
    before = len(client.get_metric_history(run_id, "test/mse"))
    assert main(_held_out("test", other, ckpt, "--data.split_seed", "3", "--force_data", "true")) == 0
    assert len(client.get_metric_history(run_id, "test/mse")) == before + 1


def test_held_out_stages_run_on_the_fit_data(checkpoint, tiny_dataset):
    ckpt, run_id, client, _ = checkpoint
    before = len(client.get_metric_history(run_id, "test/mse"))
    assert main(_held_out("validate", tiny_dataset, ckpt)) == 0
    assert main(_held_out("test", tiny_dataset, ckpt)) == 0
    assert len(client.get_metric_history(run_id, "test/mse")) == before + 1


# ============================================================ issue 23: every mistake, one line, before the work
def _lines(text: str) -> list[str]:
    return [line for line in text.strip().splitlines() if line.strip()]


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def _refused(argv, capsys, *needles, code=2, max_lines=3) -> str:
    """Run ``mpc-clone argv``: the exit code, at most ``max_lines`` lines naming the problem, no traceback."""
    assert main([str(a) for a in argv]) == code
    captured = capsys.readouterr()
    out = captured.out
    assert "Traceback" not in out + captured.err, out + captured.err
    assert len(_lines(out)) <= max_lines, out
    flat = " ".join(out.split())
    for needle in needles:
        assert needle in flat, (needle, out)
    return flat


def _no_work(monkeypatch, *targets):
    """The work a refused command must not reach: each target raises if it is ever called."""

    def reached(*args, **kwargs):
        raise AssertionError("the command started its work before refusing its input")

    for target in targets:
        monkeypatch.setattr(target, reached)


def _running(uri: str) -> list:
    client = mlflow.MlflowClient(uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    return [r for r in runs if r.info.status == "RUNNING"]


# ---------------------------------------------------------------------- generate
def test_generate_with_a_negative_seed(tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch, "mpc_clone.workflows.generate.generate")
    _refused(["generate", "--out", tmp_path / "x.h5", "--episodes", 3, "--seed", -1], capsys, "--seed must be >= 0")
    assert _files(tmp_path) == set()


@pytest.mark.parametrize("where", ["under_a_file", "proc"])
@pytest.mark.parametrize("command", ["generate", "evaluate"])
def test_an_output_in_a_place_that_cannot_be_written(where, command, tmp_path, capsys, monkeypatch):
    (tmp_path / "a_file").write_text("")
    out = tmp_path / "a_file" / "x.h5" if where == "under_a_file" else Path("/proc/mpc-clone-test/x.h5")
    before = _files(tmp_path)
    _no_work(monkeypatch, "mpc_clone.workflows.generate.generate", "mpc_clone.workflows.evaluate.evaluate")
    if command == "generate":
        argv = ["generate", "--out", out, "--episodes", 3, "--seed", 0]
    else:
        argv = ["evaluate", "--policy", "expert", "--episodes", 2, "--out", out.with_suffix(".json")]
    _refused(argv, capsys, "--out", "a_file is a file, not a directory" if where == "under_a_file" else "cannot write")
    assert _files(tmp_path) == before


def test_ctrl_c_in_this_process_ends_generate_with_one_line_and_resume_completes_it(tmp_path, paper_robot,
                                                                                   monkeypatch, capsys):  # fmt: skip
    """The fast twin of the process-group test below: a real SIGINT to this process while two
    workers solve, after the 3rd episode arrives. Exit 130, one line, only whole episodes, and
    --resume completes the file to the arrays of an uninterrupted run."""
    import os
    import signal

    from mpc_clone.core.dataset import iter_episodes, validate
    from mpc_clone.core.generation import PROFILES, generate
    from mpc_clone.workflows import generate as command

    def interrupted_after_3(**kwargs):
        shown = kwargs.pop("on_progress")

        def on_progress(p):
            shown(p)
            if p.done == 3:
                os.kill(os.getpid(), signal.SIGINT)

        return generate(on_progress=on_progress, **kwargs)

    path = tmp_path / "ctrl_c.h5"
    run = ["generate", "--out", str(path), "--episodes", "12", "--seed", "7", "--steps", "30", "--workers", "2"]
    monkeypatch.setattr(command, "generate", interrupted_after_3)
    assert main(run) == 130
    out = capsys.readouterr().out
    assert "Traceback" not in out and len(_lines(out)) <= 3, out
    info = validate(path)
    assert 3 <= info.episodes < 12 and not info.complete
    assert f"interrupted: {info.episodes} of 12 episodes written; rerun with --resume" in " ".join(out.split())
    assert all(len(r) == 30 for r in iter_episodes(path))  # whole episodes only
    monkeypatch.setattr(command, "generate", generate)
    assert main([*run, "--resume"]) == 0
    done = {r.index: r for r in iter_episodes(path)}
    assert validate(path).complete and sorted(done) == list(range(12))
    ref = tmp_path / "ref.h5"  # episode i depends only on (seed, i): a shard of the same run is the reference
    generate(ref, 12, seed=7, robot=paper_robot, shard=(0, 3), profile=replace(PROFILES["coverage"], steps=30))
    for r in iter_episodes(ref):
        for key in ("states", "actions", "valid", "q_target"):
            np.testing.assert_array_equal(getattr(done[r.index], key), getattr(r, key), err_msg=f"{r.index} {key}")


@pytest.mark.slow
def test_ctrl_c_to_the_process_group_ends_generate_with_one_line_and_resume_completes_it(tmp_path, paper_robot):
    """What a terminal sends: SIGINT to every process of the group, the two workers included, while
    they solve QPs. Exit 130 at once, one line, only whole episodes, and --resume completes the
    file to the arrays of an uninterrupted run."""
    import os
    import signal
    import time

    from mpc_clone.core.dataset import iter_episodes, validate
    from mpc_clone.core.generation import PROFILES, generate

    path = tmp_path / "ctrl_c.h5"
    run = ["generate", "--out", str(path), "--episodes", "200", "--seed", "7", "--steps", "30", "--workers", "2"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpc_clone.workflows.cli", *run],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline and (not path.exists() or path.stat().st_size < 100_000):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, out + err
    assert "Traceback" not in out + err and "Solver interrupted" not in out + err, out + err
    assert len(_lines(out + err)) <= 3, out + err
    info = validate(path)
    assert 0 < info.episodes < 200 and not info.complete
    assert f"interrupted: {info.episodes} of 200 episodes written; rerun with --resume" in out
    assert all(len(r) == 30 for r in iter_episodes(path))  # whole episodes only
    assert main([*run, "--resume"]) == 0
    done = {r.index: r for r in iter_episodes(path)}
    assert validate(path).complete and sorted(done) == list(range(200))
    ref = tmp_path / "ref.h5"  # episode i depends only on (seed, i): a shard of the same run is the reference
    generate(ref, 200, seed=7, robot=paper_robot, shard=(0, 20), profile=replace(PROFILES["coverage"], steps=30))
    for r in iter_episodes(ref):
        for key in ("states", "actions", "valid", "q_target"):
            np.testing.assert_array_equal(getattr(done[r.index], key), getattr(r, key), err_msg=f"{r.index} {key}")


def test_ctrl_c_ends_evaluate_with_one_line_and_writes_nothing(tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "e.json"
    argv = ["evaluate", "--policy", "expert", "--episodes", "400", "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpc_clone.workflows.cli", *argv], cwd=tmp_path,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env=dict(os.environ, MPC_CLONE_CACHE=str(tmp_path / "cache")),
    )  # fmt: skip
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    deadline = time.time() + 120
    while time.time() < deadline and not (children.is_file() and children.read_text().split()):
        time.sleep(0.1)  # the worker pool exists once the episodes are under way
    time.sleep(3)
    os.killpg(proc.pid, signal.SIGINT)
    text, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, text + err
    assert "Traceback" not in text + err and len(_lines(text + err)) <= 3, text + err
    assert "interrupted: evaluate stopped after" in text and "nothing written" in text
    assert not out.exists()


# ---------------------------------------------------------------------- relabel
def test_relabel_out_equal_to_data_is_refused_with_a_relabel_message(tiny_dataset, capsys, monkeypatch):
    before = tiny_dataset.read_bytes()
    _no_work(monkeypatch, "mpc_clone.core.relabel.relabel")
    flat = _refused(["relabel", "--data", tiny_dataset, "--out", tiny_dataset], capsys, "is one of the --data files")
    assert "--resume" not in flat
    assert tiny_dataset.read_bytes() == before


def test_relabel_says_how_to_train_on_both_files_literally(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "copies.h5"
    assert main(["relabel", "--data", str(tiny_dataset), "--out", str(out), "--workers", "1"]) == 0
    flat = " ".join(capsys.readouterr().out.split())
    assert f"--data.path '[{tiny_dataset}, {out}]'" in flat  # not swallowed as terminal markup
    assert out.is_file()


# ---------------------------------------------------------------------- exports
@pytest.fixture(scope="module")
def exported(checkpoint, tmp_path_factory):
    """An export of the module's checkpoint (a small parity check)."""
    from mpc_clone.workflows.export import export

    out = tmp_path_factory.mktemp("exported") / "policy"
    export(checkpoint[0], out, parity_decisions=60, log_to_mlflow=False)
    return out


def _copy_export(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("command", ["evaluate", "latency"])
def test_an_export_with_a_corrupt_onnx_file(command, exported, tmp_path, capsys):
    broken = _copy_export(exported, tmp_path / "broken")
    (broken / "policy.onnx").write_bytes(b"not an onnx graph")
    before = _files(tmp_path)
    if command == "evaluate":
        argv = ["evaluate", "--policy", broken / "policy.onnx", "--episodes", 2, "--latency-decisions", 0]
    else:
        argv = ["benchmark", "latency", broken, "--decisions", 10]
    _refused(argv, capsys, f"{broken / 'policy.onnx'} cannot be loaded as a onnx policy")
    assert _files(tmp_path) == before


def test_an_export_folder_without_its_manifest(exported, tmp_path, capsys):
    folder = _copy_export(exported, tmp_path / "no_manifest")
    (folder / "manifest.json").unlink()
    _refused(["evaluate", "--policy", folder, "--episodes", 2], capsys, f"no manifest.json in {folder} (not an export?")


def test_an_export_without_its_parity_record_is_refused_unless_forced(exported, tmp_path, capsys, monkeypatch):
    import json

    folder = _copy_export(exported, tmp_path / "unchecked")
    manifest = json.loads((folder / "manifest.json").read_text())
    del manifest["parity"]  # what an export killed between its files and its parity check leaves
    (folder / "manifest.json").write_text(json.dumps(manifest))
    argv = ["evaluate", "--policy", folder, "--episodes", 1, "--steps", 5, "--workers", 1, "--latency-decisions", 0]
    _refused(argv, capsys, "has no parity record", "--force-unchecked")
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    assert main([str(a) for a in argv] + ["--force-unchecked"]) == 0


def test_export_parity_decisions_0_is_refused_and_leaves_no_folder(checkpoint, tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch, "mpc_clone.workflows.export.load_module")
    out = tmp_path / "x"
    argv = ["export", checkpoint[0], "--out", out, "--parity-decisions", 0]
    _refused(argv, capsys, "--parity-decisions must be >= 1")
    assert _files(tmp_path) == set()


def test_an_interrupted_export_leaves_no_half_folder(checkpoint, tmp_path, capsys, monkeypatch):
    def interrupted(arrays, out, formats):
        (out / "policy.npz").write_bytes(b"half")  # a file is there when the Ctrl-C comes
        raise KeyboardInterrupt

    monkeypatch.setattr("mpc_clone.workflows.export.write_formats", interrupted)
    out = tmp_path / "deep" / "x"
    _refused(["export", checkpoint[0], "--out", out, "--parity-decisions", 20], capsys,
             f"interrupted: nothing written to {out}", code=130)  # fmt: skip
    assert _files(tmp_path) == set()  # neither the folder, nor its staging sibling, nor the parent made for it


def test_export_from_another_directory_than_the_checkpoints_store(checkpoint, tmp_path, capsys, monkeypatch):
    """The checkpoint records a relative store (sqlite:///mlruns/mlflow.db, the default): run from
    elsewhere, the export is written whole, one line says it was not logged and how to log it, and
    no empty store is created here."""
    import torch

    ckpt = torch.load(checkpoint[0], map_location="cpu", weights_only=False)
    ckpt["mpc_clone"]["mlflow_tracking_uri"] = "sqlite:///mlruns/mlflow.db"
    moved = tmp_path / "moved.ckpt"
    torch.save(ckpt, moved)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    out = tmp_path / "exported"
    assert main(["export", str(moved), "--out", str(out), "--parity-decisions", "20", "--formats", "numpy"]) == 0
    flat = " ".join(capsys.readouterr().out.split())
    assert "not logged to MLflow" in flat and f"--local-dir {out} --run-id {checkpoint[1]}" in flat
    assert (out / "manifest.json").is_file() and (out / "policy.npz").is_file()
    assert not any(elsewhere.iterdir())
    assert main(["export", str(moved), "--out", str(out)]) == 2  # the good export is never written over


def test_mlflow_failing_after_a_good_export_keeps_it(checkpoint, tmp_path, capsys, monkeypatch):
    def down(*args, **kwargs):
        raise mlflow.exceptions.MlflowException("the tracking server is down")

    monkeypatch.setattr(mlflow.MlflowClient, "log_artifacts", down)
    out = tmp_path / "kept"
    assert main(["export", checkpoint[0], "--out", str(out), "--parity-decisions", "20", "--formats", "numpy"]) == 0
    flat = " ".join(capsys.readouterr().out.split())
    assert "not logged to MLflow run" in flat and "the tracking server is down" in flat
    assert "mlflow artifacts log-artifacts" in flat and (out / "manifest.json").is_file()


def test_compose_out_naming_an_existing_file(checkpoint, tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch, "mpc_clone.workflows.compose.ik_pairs")
    target = tmp_path / "file.txt"
    target.write_text("keep me")
    _refused(["compose", checkpoint[0], "--out", target], capsys, f"--out {target} is a file, not a directory")
    assert target.read_text() == "keep me" and _files(tmp_path) == {target}


# ---------------------------------------------------------------------- evaluate
def test_evaluate_never_writes_over_its_out(tmp_path, capsys, monkeypatch):
    out = tmp_path / "e.json"
    out.write_text("{}")
    _no_work(monkeypatch, "mpc_clone.workflows.evaluate.evaluate")
    _refused(["evaluate", "--policy", "expert", "--episodes", 2, "--out", out], capsys, "exists", "--overwrite")
    assert out.read_text() == "{}"


@pytest.mark.parametrize("kind", ["checkpoint", "export"])
def test_a_policy_on_another_robot_says_what_differs(kind, checkpoint, exported, capsys, monkeypatch):
    from mpc_clone.core.robot import asset_path

    _no_work(monkeypatch, "mpc_clone.workflows.evaluate.evaluate")
    policy = checkpoint[0] if kind == "checkpoint" else exported
    seven = asset_path("arm7dof_table.xml")
    _refused(["evaluate", "--policy", policy, "--robot", seven, "--episodes", 2], capsys,
             "is not the robot", "joints: 3 (joint1, joint2, joint3) vs 7", "--force-robot")  # fmt: skip


def test_a_longer_forearm_is_refused_unless_forced(checkpoint, tmp_path, capsys, monkeypatch):
    """The same joints and actuators, a forearm 10 cm longer: the hash differs, the policy's 0.5 cm
    precision would silently be lost; refused with what differs, run with --force-robot."""
    from mpc_clone.core.robot import paper_arm_path

    xml = paper_arm_path().read_text()
    longer = xml.replace('fromto="0 0 0 0 0 0.25"', 'fromto="0 0 0 0 0 0.35"')
    longer = longer.replace('<body name="end_effector" pos="0 0 0.25">', '<body name="end_effector" pos="0 0 0.35">')
    arm = tmp_path / "longer.xml"
    arm.write_text(longer)
    argv = ["evaluate", "--policy", checkpoint[0], "--robot", arm, "--episodes", 1, "--steps", 5, "--workers", 1]
    argv += ["--latency-decisions", 0]
    _refused(argv, capsys, "body end_effector position (0, 0, 0.25) vs (0, 0, 0.35) m")
    _refused(["benchmark", "latency", checkpoint[0], "--robot", arm, "--decisions", 10], capsys, "is not the robot")
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    assert main([str(a) for a in argv] + ["--force-robot"]) == 0


# ---------------------------------------------------------------------- dagger, benchmark train
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--betas", "1.5"], "--betas must be in [0, 1], got 1.5"),
        (["--config", "missing.yaml"], "--config missing.yaml: not found"),
    ],
)
def test_dagger_refuses_before_round_0(flags, message, checkpoint, tiny_dataset, tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch, "mpc_clone.workflows.dagger.validation_score", "mpc_clone.workflows.dagger.collect_round")
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    argv = ["dagger", "--checkpoint", checkpoint[0], "--data", tiny_dataset, "--config", CONFIG]
    argv += ["--out", tmp_path / "rounds", "--tracking-uri", uri, *flags]
    _refused(argv, capsys, message)
    assert _files(tmp_path) == set()  # no round file, no MLflow store (no run at all, so none RUNNING)


def test_a_dagger_session_interrupted_after_its_run_started_ends_it_killed(checkpoint, tiny_dataset, tmp_path, capsys,
                                                                          monkeypatch):  # fmt: skip
    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("mpc_clone.workflows.dagger.validation_score", ctrl_c)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    argv = ["dagger", "--checkpoint", checkpoint[0], "--data", tiny_dataset, "--config", CONFIG]
    argv += ["--out", tmp_path / "rounds", "--tracking-uri", uri]
    _refused(argv, capsys, "interrupted:", "ended KILLED", code=130)
    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("dagger").experiment_id])
    assert run.info.status == "KILLED" and not _running(uri)


def test_benchmark_train_with_0_epochs(tiny_dataset, capsys):
    _refused(["benchmark", "train", "--data", tiny_dataset, "--epochs", 0], capsys, "--epochs must be >= 1, got 0")


# ---------------------------------------------------------------------- the study's parent run, a genuine bug
def test_an_interrupted_study_ends_its_parent_run_killed(tmp_path, capsys, monkeypatch):
    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("mpc_clone.ray_backend.init_ray", lambda address=None: {"CPU": 1.0})
    monkeypatch.setattr("mpc_clone.ray_backend.cluster_cpus", lambda: 1)
    monkeypatch.setattr("mpc_clone.workflows.study.data.make_datasets", ctrl_c)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    argv = ["study", "--parts", "architectures", "--work", tmp_path / "work", "--out", tmp_path / "docs"]
    argv += ["--tracking-uri", uri, "--experiment", "s"]
    _refused(argv, capsys, "interrupted:", "continue it with --resume", code=130, max_lines=4)  # + the banner
    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("s").experiment_id])
    assert run.info.status == "KILLED"


def test_a_genuine_bug_shows_its_traceback_and_says_so(tiny_dataset, capsys, monkeypatch):
    def bug(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr("mpc_clone.workflows.check.validate", bug)
    assert main(["check", str(tiny_dataset)]) == 1
    captured = capsys.readouterr()
    assert "Traceback" in captured.err and "ZeroDivisionError: a bug" in captured.err
    assert "this is a bug in mpc-clone" in captured.out
