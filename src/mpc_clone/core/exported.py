"""Exported policies: one set of folded float32 weights, three runtimes behind the policy protocol.

``mpc-clone export`` turns a checkpoint into *arrays* (see :mod:`mpc_clone.core.numpy_policy`
for the keys: the training normalisation folded into the first and last layers, the output
clamp stated), then writes them three ways from those same arrays:

* ``policy.npz`` + ``numpy_policy.py``: the dependency-free NumPy runtime;
* ``policy.onnx``: the graph written with ``onnx.helper`` (MatMul/Add/activation/Clip, or ONNX
  ``GRU`` ops with ``linear_before_reset=1``, PyTorch's semantics), hidden state as an explicit
  input and output for recurrent policies;
* ``policy.pt``: a traced and frozen TorchScript module of the same arrays;

plus ``manifest.json`` (observation mode and layout, dims, units, bounds, robot, plant, run id,
version, the parity measured at export). The loaders here read any of them without Lightning:
``load_exported(path)`` returns a policy for the evaluator (``observation``, ``window``,
``input_dim``, ``reset``, ``__call__``).
"""

from __future__ import annotations

import json
import shutil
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
ONNX_ACTIVATIONS = {"relu": "Relu", "tanh": "Tanh", "elu": "Elu", "leaky_relu": "LeakyRelu"}
# the output clamp, the same in every runtime: y = max(min(y, high), low)


class ExportError(InputError):
    """An exported policy is missing, incomplete or inconsistent; the message names the file."""


# ---------------------------------------------------------------------- writing
def write_npz(arrays: dict[str, Any], path: Path) -> None:
    np.savez(path, **{k: np.asarray(v) for k, v in arrays.items()})


def _n_layers(arrays: dict[str, Any], kind: str) -> int:
    if kind in ("mlp", "composed"):
        return sum(1 for k in arrays if k.startswith("w") and k[1:].isdigit())
    return sum(1 for k in arrays if k.endswith("_w_ih"))


def onnx_model(arrays: dict[str, Any], opset: int = 17):
    """The ONNX graph of the folded arrays (input ``obs [B, d]``, output ``action [B, n]``; GRU:
    also ``h_in``/``h_out`` ``[layers, B, H]``)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    kind = str(arrays["kind"])
    inits, nodes = [], []

    def const(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value, dtype=np.float32), name))
        return name

    low, high = const("action_low", arrays["action_low"]), const("action_high", arrays["action_high"])
    n_out = int(np.asarray(arrays["action_low"]).shape[0])
    if kind in ("mlp", "composed"):
        act = str(arrays["activation"])
        for name in {act, str(arrays.get("ik_activation", act))}:
            if name not in ONNX_ACTIVATIONS:
                raise ExportError(
                    f"activation {name!r} has no exact ONNX form here (use one of {sorted(ONNX_ACTIVATIONS)})"
                )
        if kind == "composed":
            n = len(np.asarray(arrays["ik_cols"]))
            d = 2 * n + 3
            x = _composed_input_nodes(helper, nodes, inits, const, arrays, n)
        else:
            d = int(np.asarray(arrays["w0"]).shape[0])
            x = "obs"
        x = _mlp_nodes(helper, nodes, const, arrays, "", x, act)
        nodes += clamp_nodes(helper, x, low, high)
        inputs = [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", d])]
        outputs = [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["B", n_out])]
    else:
        layers = _n_layers(arrays, kind)
        hid = int(np.asarray(arrays["gru0_w_hh"]).shape[0])
        d = int(np.asarray(arrays["gru0_w_ih"]).shape[0])
        nodes.append(helper.make_node("Unsqueeze", ["obs", const_i64(inits, "axis0", [0])], ["x_seq"]))
        x = "x_seq"
        h_outs = []
        for i in range(layers):
            w_ih, w_hh = np.asarray(arrays[f"gru{i}_w_ih"]).T, np.asarray(arrays[f"gru{i}_w_hh"]).T  # (3H, in)
            b_ih, b_hh = np.asarray(arrays[f"gru{i}_b_ih"]), np.asarray(arrays[f"gru{i}_b_hh"])
            order = np.r_[hid : 2 * hid, 0:hid, 2 * hid : 3 * hid]  # PyTorch r, z, n -> ONNX z, r, h
            w = const(f"W{i}", w_ih[order][None])
            r = const(f"R{i}", w_hh[order][None])
            b = const(f"B{i}", np.concatenate([b_ih[order], b_hh[order]])[None])
            nodes.append(helper.make_node("Gather", ["h_in", const_i64(inits, f"layer{i}", [i])], [f"h0_{i}"], axis=0))
            nodes.append(
                helper.make_node(
                    "GRU",
                    [x, w, r, b, "", f"h0_{i}"],
                    [f"y{i}", f"hn{i}"],
                    hidden_size=hid,
                    linear_before_reset=1,
                )
            )
            nodes.append(helper.make_node("Squeeze", [f"y{i}", const_i64(inits, f"axis1_{i}", [1])], [f"x{i}"]))
            x = f"x{i}"
            h_outs.append(f"hn{i}")
        nodes.append(helper.make_node("Concat", h_outs, ["h_out"], axis=0))
        nodes.append(helper.make_node("Squeeze", [x, const_i64(inits, "axis0b", [0])], ["last"]))
        head_w, head_b = const("head_w", arrays["head_w"]), const("head_b", arrays["head_b"])
        nodes += [helper.make_node("MatMul", ["last", head_w], ["hm"]), helper.make_node("Add", ["hm", head_b], ["y"])]
        nodes += clamp_nodes(helper, "y", low, high)
        inputs = [
            helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", d]),
            helper.make_tensor_value_info("h_in", TensorProto.FLOAT, [layers, "B", hid]),
        ]
        outputs = [
            helper.make_tensor_value_info("action", TensorProto.FLOAT, ["B", n_out]),
            helper.make_tensor_value_info("h_out", TensorProto.FLOAT, [layers, "B", hid]),
        ]
    graph = helper.make_graph(nodes, "mpc_clone_policy", inputs, outputs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="mpc-clone")
    model.ir_version = min(model.ir_version, 9)
    onnx.checker.check_model(model)
    return model


def _mlp_nodes(helper, nodes: list, const, arrays: dict, prefix: str, x: str, act: str) -> str:
    """Nodes of ``x @ w_i + b_i`` with the activation between layers; returns the output name."""
    layers = sum(1 for k in arrays if k.startswith(f"{prefix}w") and k[len(prefix) + 1 :].isdigit())
    for i in range(layers):
        w, b = const(f"{prefix}w{i}", arrays[f"{prefix}w{i}"]), const(f"{prefix}b{i}", arrays[f"{prefix}b{i}"])
        mm, z = f"{prefix}mm{i}", f"{prefix}z{i}"
        nodes += [helper.make_node("MatMul", [x, w], [mm]), helper.make_node("Add", [mm, b], [z])]
        x = z
        if i < layers - 1:
            kwargs = {"alpha": 0.01} if act == "leaky_relu" else {}
            nodes.append(helper.make_node(ONNX_ACTIVATIONS[act], [x], [f"{prefix}a{i}"], **kwargs))
            x = f"{prefix}a{i}"
    return x


def _atan2_nodes(helper, nodes: list, const, y: str, x: str, out: str) -> None:
    """``atan2(y, x)`` from ONNX's ``Atan`` (ONNX has no Atan2): quadrant by ``Where``."""
    pi, half, zero = (
        const(f"{out}_pi", np.float32(np.pi)),
        const(f"{out}_half", np.float32(np.pi / 2)),
        const(f"{out}_zero", np.float32(0.0)),
    )
    nodes += [
        helper.make_node("Div", [y, x], [f"{out}_r"]),
        helper.make_node("Atan", [f"{out}_r"], [f"{out}_a"]),
        helper.make_node("Less", [x, zero], [f"{out}_xneg"]),
        helper.make_node("Less", [y, zero], [f"{out}_yneg"]),
        helper.make_node("Neg", [pi], [f"{out}_mpi"]),
        helper.make_node("Where", [f"{out}_yneg", f"{out}_mpi", pi], [f"{out}_shift"]),
        helper.make_node("Add", [f"{out}_a", f"{out}_shift"], [f"{out}_left"]),
        helper.make_node("Where", [f"{out}_xneg", f"{out}_left", f"{out}_a"], [f"{out}_nz"]),
        helper.make_node("Equal", [x, zero], [f"{out}_x0"]),
        helper.make_node("Neg", [half], [f"{out}_mhalf"]),
        helper.make_node("Where", [f"{out}_yneg", f"{out}_mhalf", half], [f"{out}_vert"]),
        helper.make_node("Where", [f"{out}_x0", f"{out}_vert", f"{out}_nz"], [out]),
    ]


def _composed_input_nodes(helper, nodes: list, inits: list, const, arrays: dict, n: int) -> str:
    """``[q, qd, p_des]`` -> the joint policy's input ``[q, qd, q_hat - q]`` (or ``q_hat``)."""
    act = str(arrays["ik_activation"])

    def cols(name: str, start: int, stop: int, src: str = "obs") -> str:
        nodes.append(
            helper.make_node(
                "Slice",
                [
                    src,
                    const_i64(inits, f"{name}_s", [start]),
                    const_i64(inits, f"{name}_e", [stop]),
                    const_i64(inits, f"{name}_ax", [1]),
                ],  # fmt: skip
                [name],
            )
        )
        return name

    q, qd, p = cols("in_q", 0, n), cols("in_qd", n, 2 * n), cols("in_p", 2 * n, 2 * n + 3)
    gate = _mlp_nodes(helper, nodes, const, arrays, "ik_gate_", p, act)
    nodes.append(helper.make_node("ArgMax", [gate], ["branch"], axis=1, keepdims=1))
    heads = sum(1 for k in arrays if k.startswith("ik_head") and k.endswith("_w0"))
    picked = []
    for k in range(heads):  # exact selection: the chosen head times 1, the others times 0
        y = _mlp_nodes(helper, nodes, const, arrays, f"ik_head{k}_", p, act)
        nodes += [
            helper.make_node("Equal", ["branch", const_i64(inits, f"branch{k}", [k])], [f"is{k}"]),
            helper.make_node("Cast", [f"is{k}"], [f"isf{k}"], to=1),
            helper.make_node("Mul", [y, f"isf{k}"], [f"pick{k}"]),
        ]
        picked.append(f"pick{k}")
    nodes.append(helper.make_node("Sum", picked, ["y_ik"]))
    angles = []
    for j, (c, w) in enumerate(zip(np.asarray(arrays["ik_cols"]), np.asarray(arrays["ik_wrap"]), strict=True)):
        if w:
            s_, c_ = cols(f"ik_s{j}", int(c), int(c) + 1, "y_ik"), cols(f"ik_c{j}", int(c) + 1, int(c) + 2, "y_ik")
            _atan2_nodes(helper, nodes, const, s_, c_, f"ik_q{j}")
            angles.append(f"ik_q{j}")
        else:
            angles.append(cols(f"ik_q{j}", int(c), int(c) + 1, "y_ik"))
    nodes.append(helper.make_node("Concat", angles, ["q_raw"], axis=1))
    lo, hi = const("ik_lower", arrays["ik_lower"]), const("ik_upper", arrays["ik_upper"])
    nodes += [helper.make_node("Min", ["q_raw", hi], ["q_min"]), helper.make_node("Max", ["q_min", lo], ["q_hat"])]
    goal = "q_hat"
    if str(arrays["goal"]) == "joint_error":
        nodes.append(helper.make_node("Sub", ["q_hat", q], ["q_err"]))
        goal = "q_err"
    nodes.append(helper.make_node("Concat", [q, qd, goal], ["policy_in"], axis=1))
    return "policy_in"


def clamp_nodes(helper, x: str, low: str, high: str) -> list:
    """Per-joint clamp (ONNX ``Clip`` takes scalar bounds only): ``max(min(x, high), low)``."""
    return [
        helper.make_node("Min", [x, high], ["clamped_high"]),
        helper.make_node("Max", ["clamped_high", low], ["action"]),
    ]


def const_i64(inits: list, name: str, value: list[int]) -> str:
    from onnx import numpy_helper

    inits.append(numpy_helper.from_array(np.array(value, dtype=np.int64), name))
    return name


def torch_module(arrays: dict[str, Any]):
    """An ``nn.Module`` computing exactly the folded arrays (for TorchScript): ``forward(obs)`` for
    an MLP, ``forward(obs, h) -> (action, h)`` for a GRU."""
    import torch
    from torch import nn

    kind = str(arrays["kind"])
    t = {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in arrays.items() if _is_float(v)}
    acts = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU, "leaky_relu": nn.LeakyReLU}

    class Clamp(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("low", t["action_low"])
            self.register_buffer("high", t["action_high"])

        def forward(self, y: torch.Tensor) -> torch.Tensor:
            return torch.maximum(torch.minimum(y, self.high), self.low)

    def sequential(prefix: str, activation: str) -> nn.Sequential:
        mods: list[nn.Module] = []
        layers = sum(1 for k in t if k.startswith(f"{prefix}w") and k[len(prefix) + 1 :].isdigit())
        for i in range(layers):
            w = t[f"{prefix}w{i}"]
            lin = nn.Linear(w.shape[0], w.shape[1])
            with torch.no_grad():
                lin.weight.copy_(w.T)
                lin.bias.copy_(t[f"{prefix}b{i}"])
            mods.append(lin)
            if i < layers - 1:
                mods.append(acts[activation]())
        return nn.Sequential(*mods)

    if kind == "mlp":
        return nn.Sequential(sequential("", str(arrays["activation"])), Clamp()).eval()
    if kind == "composed":
        ik_act = str(arrays["ik_activation"])
        heads = sum(1 for k in arrays if k.startswith("ik_head") and k.endswith("_w0"))
        cols = [int(c) for c in np.asarray(arrays["ik_cols"])]
        wrap = [bool(w) for w in np.asarray(arrays["ik_wrap"])]
        joint_error = str(arrays["goal"]) == "joint_error"

        class Composed(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.gate = sequential("ik_gate_", ik_act)
                self.heads = nn.ModuleList(sequential(f"ik_head{k}_", ik_act) for k in range(heads))
                self.policy = sequential("", str(arrays["activation"]))
                self.clamp = Clamp()
                self.register_buffer("ik_lower", t["ik_lower"])
                self.register_buffer("ik_upper", t["ik_upper"])

            def forward(self, obs: torch.Tensor) -> torch.Tensor:
                n = len(cols)
                q, qd, p = obs[:, :n], obs[:, n : 2 * n], obs[:, 2 * n : 2 * n + 3]
                branch = self.gate(p).argmax(1, keepdim=True)
                ys = torch.stack([h(p) for h in self.heads], 1)
                y = torch.gather(ys, 1, branch.unsqueeze(2).expand(-1, 1, ys.shape[2])).squeeze(1)
                angles = [torch.atan2(y[:, c], y[:, c + 1]) if w else y[:, c] for c, w in zip(cols, wrap, strict=True)]
                q_hat = torch.maximum(torch.minimum(torch.stack(angles, 1), self.ik_upper), self.ik_lower)
                goal = q_hat - q if joint_error else q_hat
                return self.clamp(self.policy(torch.cat([q, qd, goal], 1)))

        return Composed().eval()

    layers = _n_layers(arrays, kind)
    hid, d = t["gru0_w_hh"].shape[0], t["gru0_w_ih"].shape[0]
    gru = nn.GRU(d, hid, num_layers=layers, batch_first=True)
    with torch.no_grad():
        for i in range(layers):
            getattr(gru, f"weight_ih_l{i}").copy_(t[f"gru{i}_w_ih"].T)
            getattr(gru, f"weight_hh_l{i}").copy_(t[f"gru{i}_w_hh"].T)
            getattr(gru, f"bias_ih_l{i}").copy_(t[f"gru{i}_b_ih"])
            getattr(gru, f"bias_hh_l{i}").copy_(t[f"gru{i}_b_hh"])
    head = nn.Linear(hid, t["head_w"].shape[1])
    with torch.no_grad():
        head.weight.copy_(t["head_w"].T)
        head.bias.copy_(t["head_b"])

    class StepGRU(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.gru, self.head, self.clamp = gru, head, Clamp()

        def forward(self, obs: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            out, h_n = self.gru(obs.unsqueeze(1), h)
            return self.clamp(self.head(out.squeeze(1))), h_n

    return StepGRU().eval()


@contextmanager
def _quiet_torchscript():
    """TorchScript is what the export contract asks for; torch 2.13 marks trace/freeze/load as
    deprecated and warns that GRU's shape checks are traced as constants (they are: batch and
    width checks). Those warnings are about our calls, known, and silenced here only."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        warnings.filterwarnings("ignore", message="Converting a tensor to a Python boolean")
        yield


def _is_float(v: Any) -> bool:
    return isinstance(v, np.ndarray) and v.dtype.kind == "f"


def write_formats(arrays: dict[str, Any], out: Path, formats: tuple[str, ...] = tuple(FILES)) -> dict[str, Path]:
    """Write the arrays in each of ``formats``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    if "numpy" in formats:
        write_npz(arrays, out / FILES["numpy"])
        shutil.copyfile(Path(__file__).with_name("numpy_policy.py"), out / "numpy_policy.py")
        paths["numpy"] = out / FILES["numpy"]
    if "onnx" in formats:
        import onnx

        onnx.save(onnx_model(arrays), str(out / FILES["onnx"]))
        paths["onnx"] = out / FILES["onnx"]
    if "torchscript" in formats:
        import torch

        module = torch_module(arrays)
        kind = str(arrays["kind"])
        if kind == "composed":
            d = 2 * len(np.asarray(arrays["ik_cols"])) + 3
        else:
            d = int(np.asarray(arrays["w0" if kind == "mlp" else "gru0_w_ih"]).shape[0])
        example: tuple = (torch.zeros(1, d),)
        if str(arrays["kind"]) == "gru":
            example += (torch.zeros(_n_layers(arrays, "gru"), 1, int(np.asarray(arrays["gru0_w_hh"]).shape[0])),)
        with torch.inference_mode(), _quiet_torchscript():
            traced = torch.jit.freeze(torch.jit.trace(module, example))
        traced.save(str(out / FILES["torchscript"]))
        paths["torchscript"] = out / FILES["torchscript"]
    return paths


# ---------------------------------------------------------------------- loading
def export_robot(folder: str | Path, site: str = "ee_site"):
    """The arm an export drives (its ``robot.json``: MJCF and assets), or None when it has none."""
    from mpc_clone.core.robot import Robot

    path = Path(folder) / "robot.json"
    return Robot.from_header(json.loads(path.read_text()), site=site) if path.is_file() else None


def manifest_expert(manifest: dict[str, Any], **override: Any):
    """The expert (:class:`~mpc_clone.core.expert.ExpertSpec`) the exported policy was trained
    against; manifests written before it was recorded state only the plant."""
    from mpc_clone.core.expert import ExpertSpec

    plant = {k: manifest[k] for k in ("actuation", "control_period") if k in manifest}
    return ExpertSpec.from_dict(manifest.get("expert", plant) | override)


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
        self.recurrent = manifest["kind"] == "gru"
        bounds = manifest.get("action_bounds") or {}
        self.action_bounds = (np.asarray(bounds["low"]), np.asarray(bounds["high"])) if bounds else None
        self.name = name or f"{manifest.get('name', 'policy')} [{self.format}]"

    def reset(self, batch_size: int = 1) -> None:
        self._batch = batch_size
        if self.recurrent:
            self._h = np.zeros((self.manifest["layers"], batch_size, self.manifest["hidden"]), np.float32)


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
        with _quiet_torchscript():
            self.module = torch.jit.load(str(folder / FILES["torchscript"]), map_location="cpu").eval()
        self.reset(1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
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
