"""The training rows of issue 23's bad-input table, through ``mpc-clone``'s entry point: each mistake
ends with exit 2, at most 3 lines that name the problem, before any work, and nothing left behind.
And a fit that fails or is interrupted ends its MLflow run FAILED or KILLED, never RUNNING.

Rows and their tests:

* ``fit --data.observation nonsense`` (a 52-line traceback, the good message last):
  ``test_a_bad_data_value_is_one_line_naming_its_flag``; flags jsonargparse itself refuses (a bad
  type, an unknown flag, a bad value deep inside an injected class, a missing config file):
  ``test_a_flag_the_parser_refuses_is_one_line_naming_it``;
* ``fit`` on a 4-episode file (an empty validation split, no best checkpoint, no word): every split
  with a positive fraction now gets at least one episode (``split_sizes``), so 4 episodes train on
  2, validate on 1 and test on 1, and a file too small for any split (2 episodes) is refused before
  training: ``test_a_4_episode_file_trains_with_a_validation_episode``,
  ``test_too_few_episodes_for_the_split_are_refused_before_training``;
* ``test --ckpt_path`` on a truncated checkpoint (``OSError`` without the file name):
  ``test_a_truncated_checkpoint_is_one_line_naming_the_file``;
* ``validate`` with a window checkpoint and a flat-view config (a state-dict size mismatch):
  ``test_a_checkpoint_of_another_view_is_one_line_saying_both``;
* ``benchmark train --epochs 0`` (a traceback): ``test_benchmark_train_counts_below_1_are_one_line``;
* a ``--trainer.*`` setting Lightning refuses: ``test_a_trainer_setting_lightning_refuses_is_one_line``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import mlflow
import pytest
import torch

from mpc_clone.workflows.cli import main
from mpc_clone.workflows.train import cli_main

CONFIG = str(Path(__file__).parent.parent / "configs" / "mlp_small.yaml")
TINY = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
TINY += ["--trainer.log_every_n_steps", "1", "--trainer.enable_progress_bar", "false"]
TINY += ["--trainer.callbacks.every_n_epochs", "null", "--trainer.callbacks.episodes", "2"]
TINY += ["--trainer.callbacks.workers", "1", "--trainer.callbacks.latency_decisions", "0"]
TINY += ["--checkpoint.monitor", "val/loss"]


@pytest.fixture
def cwd(tmp_path, monkeypatch):
    """An empty working directory and the default store (``sqlite:///mlruns/mlflow.db`` in it)."""
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return work


def _refused(capsys, argv: list[str], *expected: str) -> str:
    """Run ``mpc-clone argv``: exit 2, at most 3 lines, no traceback, each ``expected`` in the text."""
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = [line for line in (captured.out + captured.err).splitlines() if line.strip()]
    text = " ".join(" ".join(lines).split())
    assert len(lines) <= 3, lines
    assert "Traceback" not in text and "usage:" not in text, text
    for part in expected:
        assert part in text, text
    return text


def _subset(src: Path, dst: Path, keep: int) -> Path:
    """A copy of ``src`` with its first ``keep`` episodes only."""
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        for name in sorted(f["episodes"])[keep:]:
            del f["episodes"][name]
    return dst


# ---------------------------------------------------------------------- flags and values
def test_a_bad_data_value_is_one_line_naming_its_flag(tiny_dataset, cwd, capsys):
    argv = ["fit", "--config", CONFIG, "--data.path", str(tiny_dataset), "--data.observation", "nonsense"]
    _refused(capsys, argv, "error: --data.observation must be one of", "joint_error", "got 'nonsense'")
    assert not any(cwd.iterdir())  # refused while the DataModule is built: no store, no run, no checkpoint


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--data.batch_size", "abc"], "error: --data.batch_size: Expected a <class 'int'>. Got value: abc"),
        (["--data.nonsense", "3"], "error: unrecognized arguments: --data.nonsense 3"),
        (["--model.net.init_args.hidden_dims", "[a]"], "error: --model.net.hidden_dims: Expected a <class 'int'>"),
        (["--trainer.callbacks+=no.such.Callback"], "error: --trainer.callbacks: no.such.Callback: No module named"),
        (["--config", "/no/such.yaml"], "error: --config: File does not exist: '/no/such.yaml'"),
    ],
)
def test_a_flag_the_parser_refuses_is_one_line_naming_it(flags, expected, tiny_dataset, cwd, capsys):
    argv = ["fit", "--config", CONFIG, "--data.path", str(tiny_dataset), *flags]
    text = _refused(capsys, argv, expected)
    assert len(text) < 400  # not jsonargparse's tree of every subtype it tried
    assert not any(cwd.iterdir())


def test_a_trainer_setting_lightning_refuses_is_one_line(tiny_dataset, cwd, capsys):
    argv = ["fit", "--config", CONFIG, "--data.path", str(tiny_dataset), "--trainer.accelerator", "gpu"]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert "error: --trainer: No supported gpu backend found!" in captured.out
    assert "Traceback" not in captured.out + captured.err
    # the logger (built before the Trainer) had created the default store: it is taken back
    assert not any(cwd.iterdir())


def test_benchmark_train_counts_below_1_are_one_line(tiny_dataset, cwd, capsys):
    _refused(capsys, ["benchmark", "train", "--data", str(tiny_dataset), "--epochs", "0"], "--epochs must be >= 1")
    _refused(capsys, ["benchmark", "train", "--data", str(tiny_dataset), "--batch-size", "0"], "--batch-size must be")
    assert not any(cwd.iterdir())


# ---------------------------------------------------------------------- small files and the split
def test_too_few_episodes_for_the_split_are_refused_before_training(tiny_dataset, tmp_path, cwd, capsys):
    two = _subset(tiny_dataset, tmp_path / "two.h5", 2)
    argv = ["fit", "--config", CONFIG, "--data.path", str(two)]
    _refused(capsys, argv, "2 episode(s) are too few for a split", "it needs at least 3 (one per split)")
    assert not any(cwd.iterdir())
    # with no test split two episodes are enough (one to train, one to validate on): refused no more early
    from mpc_clone.datamodules import MPCDataModule

    dm = MPCDataModule(str(two), test_fraction=0.0)
    dm.setup("fit")
    assert (len(dm.splits["train"]), len(dm.splits["val"]), len(dm.splits["test"])) == (1, 1, 0)


def test_a_4_episode_file_trains_with_a_validation_episode(tiny_dataset, tmp_path):
    four = _subset(tiny_dataset, tmp_path / "four.h5", 4)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = ["fit", "--config", CONFIG, "--data.path", str(four), *TINY]
    cli = cli_main(args + ["--trainer.logger.init_args.tracking_uri", uri, "--checkpoint.root", str(tmp_path / "ck")])
    dm = cli.datamodule
    assert (len(dm.splits["train"]), len(dm.splits["val"]), len(dm.splits["test"])) == (2, 1, 1)
    best = cli.trainer.checkpoint_callback.best_model_path
    assert best and Path(best).is_file()  # selected on a validation split that exists
    run = mlflow.MlflowClient(uri).get_run(cli.trainer.logger.run_id)
    assert "val/loss" in run.data.metrics and run.info.status == "FINISHED"


# ---------------------------------------------------------------------- checkpoints
def _checkpoint(path: Path, **meta) -> Path:
    """A checkpoint file as RunCheckpoint writes one (weights are not read before the checks)."""
    torch.save({"state_dict": {}, "hyper_parameters": {}, "mpc_clone": meta}, path)
    return path


def test_a_truncated_checkpoint_is_one_line_naming_the_file(tiny_dataset, tmp_path, cwd, capsys):
    whole = _checkpoint(tmp_path / "whole.ckpt", view="flat", window=1, observation="joint_error")
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(whole.read_bytes()[: len(whole.read_bytes()) // 2])
    argv = ["test", "--config", CONFIG, "--data.path", str(tiny_dataset), "--ckpt_path", str(truncated)]
    _refused(capsys, argv, f"error: {truncated} is not a readable checkpoint", "truncated or not a torch file")
    assert not any(cwd.iterdir())


def test_a_checkpoint_of_another_view_is_one_line_saying_both(tiny_dataset, tmp_path, cwd, capsys):
    window = _checkpoint(tmp_path / "win5.ckpt", view="window", window=5, observation="joint_error")
    argv = ["validate", "--config", CONFIG, "--data.path", str(tiny_dataset), "--ckpt_path", str(window)]
    _refused(
        capsys,
        argv,
        f"error: {window} was trained on the window view, window 5, observation joint_error",
        "but the config gives the flat view, window 1, observation joint_error",
        "--data.view window --data.observation joint_error --data.window 5",
    )
    assert not any(cwd.iterdir())
    # the same checkpoint with a config of its own view passes the check (and fails later, on its
    # empty weights, which a real checkpoint has)
    other = _checkpoint(tmp_path / "cart.ckpt", view="flat", window=1, observation="cartesian")
    _refused(capsys, argv[:-1] + [str(other)], "observation cartesian, but the config gives the flat view")


# ---------------------------------------------------------------------- run status
RAISING = '''
import lightning.pytorch as L


class Raise(L.Callback):
    """Raises ``kind`` at the end of the second training batch (the first one's loss is logged)."""

    def __init__(self, kind: str = "error") -> None:
        self.kind = kind

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if batch_idx < 1:
            return
        raise KeyboardInterrupt if self.kind == "interrupt" else RuntimeError("a callback failed")
'''


@pytest.fixture(scope="module")
def raising(tmp_path_factory):
    path = tmp_path_factory.mktemp("cb")
    (path / "h_wing_raising.py").write_text(RAISING)
    sys.path.insert(0, str(path))
    yield f"sqlite:///{path}/mlflow.db", path
    sys.path.remove(str(path))


def _fit_raising(data, uri, root, kind: str):
    args = ["fit", "--config", CONFIG, "--data.path", str(data), *TINY, "--trainer.logger.init_args.tracking_uri", uri]
    args += ["--trainer.logger.init_args.experiment_name", kind, "--checkpoint.root", str(root)]
    return cli_main(args + ["--trainer.callbacks+=h_wing_raising.Raise", f"--trainer.callbacks.kind={kind}"])


@pytest.mark.parametrize(
    "kind, exc, status", [("error", RuntimeError, "FAILED"), ("interrupt", KeyboardInterrupt, "KILLED")]
)
def test_a_fit_that_raises_or_is_interrupted_ends_its_run_failed_or_killed(kind, exc, status, raising, tiny_dataset):
    import signal

    uri, path = raising
    handler = signal.getsignal(signal.SIGINT)
    with pytest.raises(exc):  # Ctrl-C stays an interrupt (Lightning turns it into sys.exit(1))
        _fit_raising(tiny_dataset, uri, path / "ck", kind)
    assert signal.getsignal(signal.SIGINT) is handler  # Lightning had set SIGINT to be ignored for good
    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name(kind).experiment_id])
    assert run.info.status == status and run.info.end_time is not None
    assert "train/loss_step" in run.data.metrics  # what it logged before it stopped was written
