"""A LightningModule (or a checkpoint of one) as a closed-loop policy for the core evaluator.

The evaluator speaks NumPy: ``observation``, ``window``, ``reset(batch)`` and
``__call__(obs [B, d]) -> actions [B, n]``. This adapter turns a policy module into that, in eval
mode, without gradients; a recurrent net's hidden state is carried by ``step`` between calls.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mpc_clone.core.robot import Robot

from .checkpoint_io import load_module
from .policies import BCPolicy


class ModulePolicy:
    """Wrap a trained :class:`BCPolicy` for the evaluator.

    Args:
        module: the trained policy (moved to CPU, put in eval mode).
        name: name in the evaluation summary (default: the net's class name).
    """

    def __init__(self, module: BCPolicy, name: str | None = None):
        self.module = module.to("cpu").eval()
        self.observation = str(module.hparams.observation)
        self.window = int(module.window)
        self.input_dim = int(module.input_dim)
        self.observer = module.hparams.get("observer")  # the observer mode's {gain, delay, dt}
        self.name = name or module.arch
        bounds = module.action_bounds
        self.action_bounds = None if bounds is None else tuple(b.detach().cpu().numpy() for b in bounds)

    def reset(self, batch_size: int) -> None:
        self.module.reset_state(batch_size)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
            return self.module.step(x).numpy().astype(np.float64)


def load_checkpoint_policy(path: str | Path, robot: Robot | None = None, name: str | None = None) -> ModulePolicy:
    """Factory for the evaluator (module-level, so ``functools.partial`` of it pickles). Thread
    counts are the caller's business (workers run on one thread, latency is timed on one)."""
    return ModulePolicy(load_module(path), name=name or Path(path).stem)
