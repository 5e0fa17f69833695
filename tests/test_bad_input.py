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
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import mlflow
import pytest

from mpc_clone.workflows.cli import main
from mpc_clone.workflows.train_cli import cli_main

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
def checkpoint(tiny_dataset, tmp_path_factory):
    """A fit of the tiny dataset (split seed 0), its run, and a second dataset of another seed."""
    from mpc_clone.core.generation import PROFILES, generate
    from mpc_clone.core.robot import Robot

    tmp = tmp_path_factory.mktemp("held_out")
    uri = f"sqlite:///{tmp}/mlflow.db"
    args = ["fit", "--config", CONFIG, "--data.path", str(tiny_dataset), *TINY]
    args += ["--trainer.logger.init_args.tracking_uri", uri, "--checkpoint.root", str(tmp / "checkpoints")]
    cli = cli_main(args)
    other = tmp / "other.h5"
    generate(other, 20, seed=1, robot=Robot(), profile=replace(PROFILES["coverage"], steps=30))
    return cli.trainer.checkpoint_callback.last_model_path, cli.trainer.logger.run_id, mlflow.MlflowClient(uri), other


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
