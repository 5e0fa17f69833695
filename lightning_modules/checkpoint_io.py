"""Reading the project's checkpoints: the whole dict, its ``mpc_clone`` section, the policy rebuilt.

A checkpoint written by ``fit`` (:class:`~mpc_clone.callbacks.RunCheckpoint`) is Lightning's dict
plus a small ``mpc_clone`` section (:data:`CKPT_KEY`: MLflow run, policy and net classes,
observation mode, view, window, dataset fingerprint, robot). Every failure to read one is a
:class:`CheckpointError` naming the file, which the CLI reports in one line.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jsonargparse import ArgumentParser

from mpc_clone.core.errors import MpcCloneError

from .injected import is_record
from .policies import BCPolicy

CKPT_KEY = "mpc_clone"


class CheckpointError(MpcCloneError):
    """A checkpoint is missing, unreadable or not an mpc-clone checkpoint; the message names the file."""


def _short(exc: BaseException) -> str:
    """The first sentence of a library's message (torch's run to several lines of advice)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    first = text.split(". ")[0]
    return first if len(first) <= 200 else first[:197] + "..."


def read_checkpoint(path: str | Path) -> dict:
    """The whole checkpoint dict, or one :class:`CheckpointError` naming ``path``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a truncated or foreign file (OSError, RuntimeError...)
        raise CheckpointError(
            f"{path} is not a readable checkpoint (truncated or not a torch file: {_short(exc)})"
        ) from exc
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path} is not a Lightning checkpoint")
    return ckpt


def _tensor_digest(t: torch.Tensor) -> str:
    t = t.detach().cpu().contiguous()
    raw = t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b""  # every dtype, exactly
    return f"{t.dtype}:{tuple(t.shape)}:{hashlib.sha256(raw).hexdigest()}"


def _canonical(obj: Any) -> Any:
    """A JSON-able form of a checkpoint's record in which equal contents are equal: tensors and
    arrays by dtype, shape and bytes; mappings by their keys as text, sorted; an object by its repr
    without memory addresses."""
    if isinstance(obj, torch.Tensor):
        return _tensor_digest(obj)
    if isinstance(obj, np.ndarray):
        return _tensor_digest(torch.from_numpy(np.ascontiguousarray(obj)))
    if isinstance(obj, dict):
        return [[str(k), _canonical(v)] for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))]
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return re.sub(r" at 0x[0-9a-fA-F]+", "", repr(obj))


def policy_fingerprint(path: str | Path) -> str:
    """What decides a checkpoint's actions, hashed: its weights and buffers, hyperparameters and
    ``mpc_clone`` section without the MLflow run it was logged to. Two fits of one recipe on one
    dataset on one machine have the same fingerprint (the file's bytes differ: run ids, callback
    state)."""
    ckpt = read_checkpoint(path)
    meta = {k: v for k, v in ckpt.get(CKPT_KEY, {}).items() if not str(k).startswith("mlflow_")}
    record = {"state_dict": ckpt["state_dict"], "hyper_parameters": ckpt.get("hyper_parameters"), CKPT_KEY: meta}
    return hashlib.sha256(json.dumps(_canonical(record), allow_nan=True).encode()).hexdigest()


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
