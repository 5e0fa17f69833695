"""Per-epoch results of a Lightning fit reported to Ray Tune (Lightning's old ``TuneReportCallback``
is gone): ``ray.tune.report`` from ``on_validation_epoch_end``; a no-op outside a Tune trial, so
the same fit command runs anywhere."""

from __future__ import annotations

import lightning.pytorch as L
from lightning.pytorch.callbacks import Callback


def in_tune_trial() -> bool:
    import sys
    import warnings

    if "ray" not in sys.modules:  # a Tune trial's process has imported Ray long before the fit
        return False
    try:
        import ray
        from ray.tune import get_context

        if not ray.is_initialized():
            return False
        with warnings.catch_warnings():  # Ray warns when asked outside a trial: that is the question
            warnings.simplefilter("ignore")
            return get_context().get_trial_id() is not None
    except Exception:  # no Tune session in this process
        return False


class TuneReport(Callback):
    """Report ``epoch`` and the epoch's ``val/*`` and ``train/loss`` metrics to Tune.

    Args:
        prefixes: metric name prefixes to report.
    """

    def __init__(self, prefixes: list[str] = ["val/", "train/loss"]) -> None:  # noqa: B006 (read only)
        super().__init__()
        self.prefixes = list(prefixes)

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero or not in_tune_trial():
            return
        from ray import tune

        metrics = {"epoch": trainer.current_epoch}
        for k, v in trainer.callback_metrics.items():
            if any(k.startswith(p) for p in self.prefixes):
                metrics[k] = float(v)
        tune.report(metrics)
