"""A LightningModule (or a checkpoint of one) as a closed-loop policy for the core evaluator.

The evaluator speaks NumPy: ``observation``, ``window``, ``reset(batch)`` and
``__call__(obs [B, d]) -> actions [B, n]``. This adapter turns a policy module into that, in eval
mode, without gradients; the GRU's hidden state is carried by its ``step`` between calls.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import torch

from mpc_clone.core.robot import Robot

from .policies import BCPolicy

CKPT_KEY = "mpc_clone"


class ModulePolicy:
    """Wrap a trained :class:`BCPolicy` for the evaluator.

    Args:
        module: the trained policy (moved to CPU, put in eval mode).
        name: name in the evaluation summary.
    """

    def __init__(self, module: BCPolicy, name: str | None = None):
        self.module = module.to("cpu").eval()
        self.observation = str(module.hparams.observation)
        self.window = int(module.hparams.get("window", 1) or 1) if module.expected_view == "window" else 1
        self.input_dim = int(module.hparams.input_dim)
        self.name = name or type(module).__name__

    def reset(self, batch_size: int) -> None:
        self.module.reset_state(batch_size)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
            return self.module.step(x).numpy().astype(np.float64)


class CheckpointError(FileNotFoundError):
    """A checkpoint is missing or not an mpc-clone checkpoint; the message names the problem."""


def read_checkpoint(path: str | Path) -> dict:
    """The whole checkpoint dict, or one clear error."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise CheckpointError(f"{path} is not a readable checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path} is not a Lightning checkpoint")
    return ckpt


def checkpoint_meta(path: str | Path) -> dict:
    """The ``mpc_clone`` section of a checkpoint (MLflow run, observation, view, robot...)."""
    return dict(read_checkpoint(path).get(CKPT_KEY, {}))


def load_module(path: str | Path) -> BCPolicy:
    """The policy class recorded in the checkpoint, restored with its hparams and buffers."""
    ckpt = read_checkpoint(path)
    meta = ckpt.get(CKPT_KEY, {})
    class_path = meta.get("model_class")
    if not class_path:
        raise CheckpointError(f"{path} has no mpc_clone metadata (not written by `mpc-clone fit`)")
    module_name, _, cls_name = class_path.rpartition(".")
    cls = getattr(importlib.import_module(module_name), cls_name)
    return cls.load_from_checkpoint(path, map_location="cpu")


def load_checkpoint_policy(path: str | Path, robot: Robot | None = None, name: str | None = None) -> ModulePolicy:
    """Factory for the evaluator (module-level, so ``functools.partial`` of it pickles). Thread
    counts are the caller's business (workers run on one thread, latency is timed on one)."""
    return ModulePolicy(load_module(path), name=name or Path(path).stem)
