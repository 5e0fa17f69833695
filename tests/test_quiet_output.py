"""A fit prints no notice that the project causes, and the few Lightning prints on every run are
filtered only while the CLI runs (exact message, category and module), never process-wide."""

from __future__ import annotations

import logging
import sys
import warnings
from pathlib import Path

from lightning.pytorch.callbacks import RichModelSummary

from mpc_clone.workflows.train import LIGHTNING_OWN_WARNINGS, cli_main

CONFIG = str(Path(__file__).parent.parent / "configs" / "mlp_small.yaml")
TINY = ["--trainer.callbacks.every_n_epochs", "null", "--trainer.callbacks.episodes", "2"]
TINY += ["--trainer.callbacks.workers", "1", "--trainer.callbacks.latency_decisions", "0"]
TINY += ["--checkpoint.monitor", "val/loss"]
NOTICES = (
    "args parameter is intended to run from within Python",  # LightningCLI: args next to a command line
    "LeafSpec",  # torch's deprecation, raised by Lightning's _pytree.py
    "was deprecated in v4",  # jsonargparse deprecations of LightningCLI's calls
    "litlogger",  # Lightning's advertisement
    "Trainer already configured with model summary callbacks",  # a duplicate summary callback
    "not found. Creating it",  # MLFlowLogger creating the experiment itself (untagged)
)


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def test_a_fit_called_from_python_prints_no_lightning_notice(tiny_dataset, tmp_path, monkeypatch):
    # what `mpc-clone demo` does: its own command line in sys.argv, the fit's arguments as args
    monkeypatch.setattr(sys, "argv", ["mpc-clone", "demo", "--episodes", "3"])
    handler = _Records()
    loggers = [logging.getLogger(name) for name in ("lightning.pytorch", "lightning.fabric", "")]
    for logger in loggers:
        logger.addHandler(handler)
    args = ["fit", "--config", CONFIG, "--data.path", str(tiny_dataset), "--trainer.max_epochs", "1", *TINY]
    args += ["--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
    args += ["--trainer.log_every_n_steps", "1"]
    args += ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp_path}/mlflow.db"]
    args += ["--checkpoint.root", str(tmp_path / "checkpoints")]
    try:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            cli = cli_main(args)
    finally:
        for logger in loggers:
            logger.removeHandler(handler)
    assert cli.trainer.state.finished
    printed = [str(w.message) for w in seen] + handler.messages
    for notice in NOTICES:
        assert not [m for m in printed if notice in m], notice
    # the model summary is still there: Lightning's default one
    assert sum(isinstance(c, RichModelSummary) for c in cli.trainer.callbacks) == 1


def _leafspec_warnings() -> list[warnings.WarningMessage]:
    """What Lightning's own ``_pytree`` emits when it flattens a batch (as every fit does)."""
    from lightning.pytorch.utilities._pytree import _tree_flatten

    with warnings.catch_warnings(record=True) as seen:
        # the filters in force now come first; "always" after them only stops the once-per-place registry
        warnings.filterwarnings("always", append=True)
        _tree_flatten({"obs": [1.0, 2.0]})
    return [w for w in seen if "LeafSpec" in str(w.message)]


def test_the_filters_end_with_the_cli(tiny_dataset, tmp_path):
    from mpc_clone.workflows.train import lightning_notices_filtered

    with warnings.catch_warnings():
        warnings.resetwarnings()  # a user's Python, not pytest's ignore list (pyproject.toml filters this one)
        assert _leafspec_warnings(), "Lightning's _pytree no longer warns: this test has nothing to hold"
        with lightning_notices_filtered():
            assert _leafspec_warnings() == []  # the CLI's filter catches Lightning's real warning
        before = list(warnings.filters)
        args = ["--config", CONFIG, "--data.path", str(tiny_dataset)]
        cli_main(args + ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp_path}/mlflow.db"], run=False)
        assert warnings.filters == before
        # and outside the CLI the same warning shows again, from Lightning's own module
        (shown,) = _leafspec_warnings()
    assert shown.category is LIGHTNING_OWN_WARNINGS[0][1] and shown.filename.endswith("_pytree.py")
    for pkg in ("pytorch", "fabric"):
        assert logging.getLogger(f"lightning.{pkg}.utilities.rank_zero").filters == []
