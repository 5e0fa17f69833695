"""A LightningModule (or a checkpoint of one) as a closed-loop policy for the core evaluator.

The evaluator speaks NumPy: ``observation``, ``window``, ``reset(batch)`` and
``__call__(obs [B, d]) -> actions [B, n]``. This adapter turns a policy module into that, in eval
mode, without gradients; a recurrent net's hidden state is carried by ``step`` between calls.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import torch
from jsonargparse import ArgumentParser

from mpc_clone.core.robot import Robot

from .injected import is_record
from .policies import BCPolicy

CKPT_KEY = "mpc_clone"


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
        self.name = name or module.arch
        bounds = module.action_bounds
        self.action_bounds = None if bounds is None else tuple(b.detach().cpu().numpy() for b in bounds)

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


def _policy_class(path: Path, class_path: str | None) -> type[BCPolicy]:
    if not class_path:
        return BCPolicy
    module_name, _, cls_name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), cls_name)
    except (ImportError, AttributeError) as exc:
        raise CheckpointError(f"{path}: policy class {class_path} not found ({exc})") from exc
    if not (isinstance(cls, type) and issubclass(cls, BCPolicy)):
        raise CheckpointError(f"{path}: {class_path} is not a BCPolicy")
    return cls


def load_module(path: str | Path) -> BCPolicy:
    """The policy of a checkpoint, rebuilt from its hyperparameters, with its weights and buffers.

    Works the same for a module built by LightningCLI and one built in Python: both record the net
    (and the optimiser and scheduler) as ``class_path``/``init_args`` in the hyperparameters, which
    jsonargparse turns back into objects, as Lightning's ``instantiate_module`` (the one behind
    ``load_from_checkpoint``) does. ``BCPolicy.load_from_checkpoint`` alone works for CLI checkpoints only (Lightning
    reads its ``_instantiator`` record, which only LightningCLI writes); a module built in Python
    has none, so Lightning would pass the net's record, not a net. An optimiser or scheduler
    recorded only by name (a lambda) is left at its default: it plays no part in inference.
    """
    path = Path(path)
    ckpt = read_checkpoint(path)
    hparams = dict(ckpt.get("hyper_parameters") or {})
    hparams.pop("_instantiator", None)
    class_path = hparams.pop("_class_path", None) or ckpt.get(CKPT_KEY, {}).get("model_class")
    cls = _policy_class(path, class_path)
    if not is_record(hparams.get("net")):
        raise CheckpointError(f"{path} records no rebuildable net (not an mpc-clone policy checkpoint)")
    for key in ("optimizer", "lr_scheduler"):
        if key in hparams and hparams[key] is not None and not is_record(hparams[key]):
            del hparams[key]
    try:
        parser = ArgumentParser(exit_on_error=False)
        parser.add_class_arguments(cls, "module", fail_untyped=False)
        module = parser.instantiate(parser.parse_object({"module": hparams})).module
    except Exception as exc:  # jsonargparse reports bad hyperparameters with several types
        raise CheckpointError(f"{path}: the policy cannot be rebuilt from its hyperparameters ({exc})") from exc
    module.load_state_dict(ckpt["state_dict"])
    return module


def load_checkpoint_policy(path: str | Path, robot: Robot | None = None, name: str | None = None) -> ModulePolicy:
    """Factory for the evaluator (module-level, so ``functools.partial`` of it pickles). Thread
    counts are the caller's business (workers run on one thread, latency is timed on one)."""
    return ModulePolicy(load_module(path), name=name or Path(path).stem)
