"""Learning-rate schedules that follow the trainer (no length to keep in sync by hand)."""

from __future__ import annotations

import math

import torch

from mpc_clone.core.errors import InputError


class CosineToEnd(torch.optim.lr_scheduler.LambdaLR):
    """Cosine decay from the optimiser's learning rate to ``floor`` times it, over the whole fit.

    The length is the trainer's ``max_epochs`` (``interval: epoch``) or its estimated total
    steps (``interval: step``): ``BCPolicy.configure_optimizers`` sets it, so ``--trainer.max_epochs``
    alone changes both. Measured on the paper's arm (joint-error MLP, 15 epochs, seed-1000
    validation): cosine decay lifted success at 0.5 cm from 60-80 % to 99-100 % over a constant
    rate, with an unchanged offline loss.

    Args:
        optimizer: the optimiser.
        floor: final learning rate as a fraction of the initial one.
    """

    follows_trainer = True

    def __init__(self, optimizer: torch.optim.Optimizer, floor: float = 0.0) -> None:
        if not 0.0 <= floor <= 1.0:
            raise InputError(f"CosineToEnd: floor must be in [0, 1], got {floor}")
        self.floor, self.length = floor, 1
        super().__init__(optimizer, self._factor)

    def _factor(self, t: int) -> float:
        frac = min(t / max(self.length, 1), 1.0)
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * frac))

    def set_length(self, length: int) -> None:
        self.length = max(int(length), 1)
