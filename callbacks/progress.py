"""The CLI's progress bar: Lightning's ``RichProgressBar``, redrawn a few times a second.

Lightning's ``RichProgressBar`` updates its tasks and the metrics column on every batch and runs
its live display at 100 refreshes a second. For a small MLP that a CPU trains at batch 64 in a few
milliseconds a step, that was as costly as Lightning's own loop: a 4-epoch ``fit`` of MLP_Deep
took ~1.6x the CPU time per epoch with the bar as without it (this 2-core machine, 188 steps an
epoch). This bar passes a batch on to Lightning's only when ``1 / updates_per_second`` has passed
since the last update, or on the last batch of a loop, and runs the live display at that rate too.
"""

from __future__ import annotations

import time
from typing import Any

import lightning.pytorch as L
from lightning.pytorch.callbacks import RichProgressBar


class MpcProgressBar(RichProgressBar):
    """``RichProgressBar`` updated at most ``updates_per_second`` times a second.

    Args:
        updates_per_second: batch updates of the bar (and live redraws) per second.
        leave: leave the finished bar of each epoch on the terminal.
    """

    def __init__(self, updates_per_second: float = 4.0, leave: bool = False) -> None:
        if updates_per_second <= 0:
            raise ValueError(f"updates_per_second must be > 0, got {updates_per_second}")
        super().__init__(refresh_rate=max(1, round(updates_per_second)), leave=leave)
        self.period = 1.0 / updates_per_second
        self._last_update = -float("inf")

    def _due(self, batch_idx: int, total: float | int) -> bool:
        """Whether this batch updates the bar: the period has passed, or it is the loop's last.
        (Called only when the bar is enabled: on the other DDP ranks it is not, and its totals are
        unknown there.)"""
        now = time.monotonic()
        if now - self._last_update >= self.period or batch_idx + 1 >= total:
            self._last_update = now
            return True
        return False

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:  # fmt: skip
        if not self.is_disabled and self._due(batch_idx, self.total_train_batches):
            super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)

    def on_validation_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                                batch_idx: int, dataloader_idx: int = 0) -> None:  # fmt: skip
        if not self.is_disabled and self._due(batch_idx, self.total_val_batches_current_dataloader):
            super().on_validation_batch_end(trainer, pl_module, outputs, batch, batch_idx, dataloader_idx)

    def on_test_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                          batch_idx: int, dataloader_idx: int = 0) -> None:  # fmt: skip
        if not self.is_disabled and self._due(batch_idx, self.total_test_batches_current_dataloader):
            super().on_test_batch_end(trainer, pl_module, outputs, batch, batch_idx, dataloader_idx)

    def on_predict_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                             batch_idx: int, dataloader_idx: int = 0) -> None:  # fmt: skip
        if not self.is_disabled and self._due(batch_idx, self.total_predict_batches_current_dataloader):
            super().on_predict_batch_end(trainer, pl_module, outputs, batch, batch_idx, dataloader_idx)
