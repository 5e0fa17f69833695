"""Exported policies: one set of folded float32 weights, three runtimes behind the policy protocol.

``mpc-clone export`` writes the same arrays three ways (:mod:`mpc_clone.export_writers`, outside
the core): ``policy.npz`` + ``numpy_policy.py`` (the dependency-free NumPy runtime),
``policy.onnx`` and ``policy.pt`` (TorchScript), plus ``manifest.json`` (observation mode and
layout, dims, units, bounds, robot, plant, run id, version, the parity measured at export). The
loaders here read any of them without Lightning: ``load_exported(path)`` returns a policy for the
evaluator (``observation``, ``window``, ``input_dim``, ``reset``, ``__call__``).
"""

from __future__ import annotations

import json
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError
from mpc_clone.core.numpy_policy import NumpyPolicy

MANIFEST = "manifest.json"
FILES = {"numpy": "policy.npz", "onnx": "policy.onnx", "torchscript": "policy.pt"}
FORMAT_OF_SUFFIX = {".npz": "numpy", ".onnx": "onnx", ".pt": "torchscript"}


class ExportError(InputError):
    """An exported policy is missing, incomplete or inconsistent; the message names the file."""


@contextmanager
def quiet_torchscript():
    """TorchScript is what the export contract asks for; torch 2.13 marks trace/freeze/load as
    deprecated and warns that GRU's shape checks are traced as constants (they are: batch and
    width checks). Those warnings are about our calls, known, and silenced here only."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        warnings.filterwarnings("ignore", message="Converting a tensor to a Python boolean")
        yield


# ---------------------------------------------------------------------- loading
def export_robot(folder: str | Path, site: str = "ee_site"):
    """The arm an export drives (its ``robot.json``: MJCF and assets), or None when it has none."""
    from mpc_clone.core.robot import Robot

    path = Path(folder) / "robot.json"
    return Robot.from_header(json.loads(path.read_text()), site=site) if path.is_file() else None


def manifest_expert(manifest: dict[str, Any], actuation: str | None = None):
    """The expert (a spec of any kind, :mod:`mpc_clone.core.experts`) the exported policy was
    trained against, on the ``actuation`` mode when given; manifests written before the expert was
    recorded state only the plant (the linear expert's)."""
    from mpc_clone.core.experts.registry import expert_spec_from_dict

    plant = {k: manifest[k] for k in ("actuation", "control_period") if k in manifest}
    spec = expert_spec_from_dict(manifest.get("expert", plant))
    return spec.with_actuation(actuation) if actuation else spec


def read_manifest(path: str | Path) -> tuple[dict[str, Any], Path]:
    """``(manifest, export directory)`` for an export directory or one of its files."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    if not path.exists():
        raise ExportError(f"exported policy not found: {path}")
    m = folder / MANIFEST
    if not m.is_file():
        raise ExportError(f"no {MANIFEST} in {folder} (not an export? `mpc-clone export` writes one)")
    try:
        manifest = json.loads(m.read_text())
    except json.JSONDecodeError as exc:
        raise ExportError(f"{m} is not valid JSON ({exc})") from exc
    for key in ("observation", "window", "input_dim", "output_dim", "kind"):
        if key not in manifest:
            raise ExportError(f"{m} lacks {key!r}")
    return manifest, folder


class ExportedPolicy:
    """Base of the three runtimes: the manifest's facts as the policy protocol's attributes."""

    format = ""

    def __init__(self, manifest: dict[str, Any], name: str | None = None):
        self.manifest = manifest
        self.observation = str(manifest["observation"])
        self.window = int(manifest["window"])
        self.input_dim = int(manifest["input_dim"])
        self.output_dim = int(manifest["output_dim"])
        self.observer = manifest.get("observer")  # the observer mode's {gain, delay, dt}
        self.recurrent = manifest["kind"] == "gru"
        # a composed policy's ONNX and TorchScript graphs take and return the goal's angles
        # (export_writers.GOAL_STATE, stated in the manifest); older ones take obs only
        self.goal_inputs = "goal_state" in manifest
        bounds = manifest.get("action_bounds") or {}
        self.action_bounds = (np.asarray(bounds["low"]), np.asarray(bounds["high"])) if bounds else None
        self.name = name or f"{manifest.get('name', 'policy')} [{self.format}]"

    def reset(self, batch_size: int = 1) -> None:
        self._batch = batch_size
        self._goal: tuple[np.ndarray, np.ndarray] | None = None  # a composed policy's (p_des, goal_out)
        if self.recurrent:
            self._h = np.zeros((self.manifest["layers"], batch_size, self.manifest["hidden"]), np.float32)

    def _goal_state(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """A composed graph's ``(goal_in, reuse)``: the last call's ``goal_out`` while ``p_des`` is
        the same (bit for bit, as the NumPy runtime keeps its learned IK's answer)."""
        n = self.output_dim
        p = x[:, 2 * n : 2 * n + 3]
        if self._goal is not None and self._goal[0].shape == p.shape and np.array_equal(self._goal[0], p):
            return self._goal[1], True
        return np.zeros((len(x), n), np.float32), False

    def _keep_goal(self, x: np.ndarray, goal: np.ndarray) -> None:
        n = self.output_dim
        self._goal = (x[:, 2 * n : 2 * n + 3].copy(), goal)


class NumpyRuntime(ExportedPolicy):
    format = "numpy"

    def __init__(self, folder: Path, manifest: dict[str, Any], name: str | None = None):
        super().__init__(manifest, name)
        self.impl = NumpyPolicy(str(folder / FILES["numpy"]))

    def reset(self, batch_size: int = 1) -> None:
        self.impl.reset(batch_size)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.impl(obs)


class OnnxRuntime(ExportedPolicy):
    """ONNX Runtime, session options tuned for batch-1 latency on one thread."""

    format = "onnx"

    def __init__(self, folder: Path, manifest: dict[str, Any], name: str | None = None):
        super().__init__(manifest, name)
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(str(folder / FILES["onnx"]), opts, providers=["CPUExecutionProvider"])
        self.reset(1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(obs, dtype=np.float32)
        if self.goal_inputs:
            goal_in, reuse = self._goal_state(x)
            action, goal = self.session.run(None, {"obs": x, "goal_in": goal_in, "reuse": np.array(reuse)})
            self._keep_goal(x, goal)
            return action
        if not self.recurrent:
            return self.session.run(None, {"obs": x})[0]
        if self._h.shape[1] != len(x):
            self.reset(len(x))
        action, self._h = self.session.run(None, {"obs": x, "h_in": self._h})
        return action


class TorchScriptRuntime(ExportedPolicy):
    format = "torchscript"

    def __init__(self, folder: Path, manifest: dict[str, Any], name: str | None = None):
        super().__init__(manifest, name)
        import torch

        self._torch = torch
        with quiet_torchscript():
            self.module = torch.jit.load(str(folder / FILES["torchscript"]), map_location="cpu").eval()
        self.reset(1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
            if self.goal_inputs:
                goal_in, reuse = self._goal_state(x.numpy())
                action, goal = self.module(x, torch.from_numpy(goal_in), reuse)
                self._keep_goal(x.numpy(), goal.numpy())  # x.numpy(): a view, no copy
                return action.numpy()
            if not self.recurrent:
                return self.module(x).numpy()
            if self._h.shape[1] != len(x):
                self.reset(len(x))
            action, h = self.module(x, torch.from_numpy(self._h))
            self._h = h.numpy()
            return action.numpy()


RUNTIMES = {"numpy": NumpyRuntime, "onnx": OnnxRuntime, "torchscript": TorchScriptRuntime}


def load_exported(path: str | Path, fmt: str | None = None, robot: Any = None, name: str | None = None):
    """A policy from an export directory (``fmt`` chooses the runtime; NumPy by default, the
    fastest at batch 1) or from one of its files (the suffix chooses). ``robot`` is accepted so
    that ``functools.partial(load_exported, path)`` is an evaluator factory."""
    manifest, folder = read_manifest(path)
    path = Path(path)
    if fmt is None:
        fmt = FORMAT_OF_SUFFIX.get(path.suffix, "numpy") if path.is_file() else "numpy"
    if fmt not in RUNTIMES:
        raise ExportError(f"unknown export format {fmt!r} (known: {tuple(RUNTIMES)})")
    if not (folder / FILES[fmt]).is_file():
        raise ExportError(f"{folder} has no {FILES[fmt]} (the {fmt} form of the policy)")
    try:
        return RUNTIMES[fmt](folder, manifest, name)
    except Exception as exc:  # onnxruntime, torch.jit and numpy each raise their own types on a bad file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise ExportError(f"{folder / FILES[fmt]} cannot be loaded as a {fmt} policy (corrupt?): {first}") from exc


def is_exported(path: str | Path) -> bool:
    """True for an export directory or a file inside one."""
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    return (folder / MANIFEST).is_file() and (p.is_dir() or p.suffix in FORMAT_OF_SUFFIX)
