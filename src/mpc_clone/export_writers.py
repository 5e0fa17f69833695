"""Writers of an exported policy: the folded float32 arrays written as NumPy, ONNX and TorchScript.

``mpc-clone export`` (and ``compose``) turn a checkpoint into *arrays* (see
:mod:`mpc_clone.core.numpy_policy` for the keys: the training normalisation folded into the first
and last layers, the output clamp stated) and write them three ways from those same arrays:

* ``policy.npz`` + ``numpy_policy.py``: the dependency-free NumPy runtime;
* ``policy.onnx``: the graph written with ``onnx.helper`` (MatMul/Add/activation/Clip, or ONNX
  ``GRU`` ops with ``linear_before_reset=1``, PyTorch's semantics), hidden state as an explicit
  input and output for recurrent policies;
* ``policy.pt``: a traced and frozen TorchScript module of the same arrays.

Not part of the robotics core: only the export workflows write policies; the core keeps the
runtimes that read them (:mod:`mpc_clone.core.exported`).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core import numpy_policy
from mpc_clone.core.exported import FILES, ExportError, quiet_torchscript
from mpc_clone.export_ik_refine import onnx_refine_nodes, torch_refine

ONNX_ACTIVATIONS = {"relu": "Relu", "tanh": "Tanh", "elu": "Elu", "leaky_relu": "LeakyRelu"}
# the output clamp, the same in every runtime: y = max(min(y, high), low)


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
        if name not in {i.name for i in inits}:  # a second pass over the same weights reuses them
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
            goal_io = (
                [helper.make_tensor_value_info("goal_in", TensorProto.FLOAT, ["B", n]),
                 helper.make_tensor_value_info("reuse", TensorProto.BOOL, [])],
                [helper.make_tensor_value_info("goal_out", TensorProto.FLOAT, ["B", n])],
            )  # fmt: skip
        else:
            d = int(np.asarray(arrays["w0"]).shape[0])
            x = "obs"
        y = _mlp_nodes(helper, nodes, const, arrays, "", x, act)
        if "anchor_keep" in arrays:  # anchored at the goal: y = mlp(x) - mlp(x * keep)
            nodes.append(helper.make_node("Mul", [x, const("anchor_keep", arrays["anchor_keep"])], ["x_anchor"]))
            y_anchor = _mlp_nodes(helper, nodes, const, arrays, "", "x_anchor", act, tag="anchor_")
            nodes.append(helper.make_node("Sub", [y, y_anchor], ["y_anchored"]))
            y = "y_anchored"
        nodes += clamp_nodes(helper, y, low, high)
        inputs = [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", d])]
        outputs = [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["B", n_out])]
        if kind == "composed":  # the goal's joint angles, computed once per goal: GOAL_STATE
            inputs += goal_io[0]
            outputs += goal_io[1]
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


def _mlp_nodes(helper, nodes: list, const, arrays: dict, prefix: str, x: str, act: str, tag: str = "") -> str:
    """Nodes of ``x @ w_i + b_i`` with the activation between layers; returns the output name
    (``tag``: a second pass over the same weights names its values apart)."""
    layers = sum(1 for k in arrays if k.startswith(f"{prefix}w") and k[len(prefix) + 1 :].isdigit())
    for i in range(layers):
        w, b = const(f"{prefix}w{i}", arrays[f"{prefix}w{i}"]), const(f"{prefix}b{i}", arrays[f"{prefix}b{i}"])
        mm, z = f"{tag}{prefix}mm{i}", f"{tag}{prefix}z{i}"
        nodes += [helper.make_node("MatMul", [x, w], [mm]), helper.make_node("Add", [mm, b], [z])]
        x = z
        if i < layers - 1:
            kwargs = {"alpha": 0.01} if act == "leaky_relu" else {}
            nodes.append(helper.make_node(ONNX_ACTIVATIONS[act], [x], [f"{tag}{prefix}a{i}"], **kwargs))
            x = f"{tag}{prefix}a{i}"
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
    """``[q, qd, p_des]`` -> the joint policy's input ``[q, qd, q_hat - q]`` (or ``q_hat``). The
    learned IK and its refinement run in the ``else`` branch of an ``If`` on the input ``reuse``;
    its ``then`` branch passes ``goal_in`` through (the answer for this goal from the last call),
    and ``goal_out`` returns the goal's angles for the next call (:data:`GOAL_STATE`)."""
    from onnx import TensorProto

    main_nodes, nodes = nodes, []  # the IK's nodes go into the branch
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
    main_nodes += nodes  # the slices are the graph's; from here on, the IK branch's
    nodes.clear()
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
    q_goal = "q_hat"
    if int(arrays.get("ik_refine_steps", 0)) > 0:  # Gauss-Newton steps on the arm's forward kinematics
        from onnx import numpy_helper

        q_goal = onnx_refine_nodes(helper, numpy_helper, nodes, inits, arrays, "q_hat", p)
    nodes.append(helper.make_node("Identity", [q_goal], ["goal_learned"]))
    out = [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", n]) for name in ("goal_given", "goal_learned")]
    reuse = helper.make_graph([helper.make_node("Identity", ["goal_in"], ["goal_given"])], "reuse_goal", [], [out[0]])
    learn = helper.make_graph(nodes, "learned_ik", [], [out[1]])
    main_nodes += [
        helper.make_node("If", ["reuse"], ["q_goal"], then_branch=reuse, else_branch=learn),
        helper.make_node("Identity", ["q_goal"], ["goal_out"]),
    ]
    goal = "q_goal"
    if str(arrays["goal"]) == "joint_error":
        main_nodes.append(helper.make_node("Sub", [goal, q], ["q_err"]))
        goal = "q_err"
    main_nodes.append(helper.make_node("Concat", [q, qd, goal], ["policy_in"], axis=1))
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


# A composed policy's goal state, the same in ONNX and TorchScript: the goal's joint angles (the
# learned IK and its refinement) are computed when ``reuse`` is false and passed through otherwise
GOAL_STATE = (
    "inputs obs, goal_in [B, n], reuse (bool); outputs action, goal_out [B, n]: with reuse false the"
    " goal's joint angles are computed from p_des (the learned IK and its refinement) and returned as"
    " goal_out; pass them back as goal_in with reuse true while p_des stays the same"
)


def _goal_state_class():
    import torch
    from torch import nn

    class GoalState(nn.Module):
        """``forward(obs, goal_in, reuse) -> (action, goal_out)`` (:data:`GOAL_STATE`)."""

        def __init__(self, goal: nn.Module, act: nn.Module) -> None:
            super().__init__()
            self.goal, self.act = goal, act

        def forward(self, obs: torch.Tensor, goal_in: torch.Tensor, reuse: bool) -> tuple[torch.Tensor, torch.Tensor]:
            q_goal = goal_in if reuse else self.goal(obs)
            return self.act(obs, q_goal), q_goal

    return GoalState


def torch_module(arrays: dict[str, Any]):
    """``nn.Module``s computing exactly the folded arrays (for TorchScript): ``forward(obs)`` for
    an MLP, ``forward(obs, h) -> (action, h)`` for a GRU; a composed policy's two parts ``(goal,
    act)``: ``goal(obs) -> q_goal`` and ``act(obs, q_goal) -> action`` (:data:`GOAL_STATE`)."""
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

    class Anchored(nn.Module):
        """``net(x) - net(x * keep)``: the policy anchored at the goal (``anchor_keep``)."""

        def __init__(self, net: nn.Module) -> None:
            super().__init__()
            self.net = net
            self.register_buffer("keep", t["anchor_keep"])

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.net(x) - self.net(x * self.keep)

    def policy_net() -> nn.Module:
        net = sequential("", str(arrays["activation"]))
        return Anchored(net) if "anchor_keep" in t else net

    if kind == "mlp":
        return nn.Sequential(policy_net(), Clamp()).eval()
    if kind == "composed":
        ik_act = str(arrays["ik_activation"])
        heads = sum(1 for k in arrays if k.startswith("ik_head") and k.endswith("_w0"))
        cols = [int(c) for c in np.asarray(arrays["ik_cols"])]
        wrap = [bool(w) for w in np.asarray(arrays["ik_wrap"])]
        joint_error = str(arrays["goal"]) == "joint_error"
        refine = int(arrays.get("ik_refine_steps", 0)) > 0

        class Goal(nn.Module):
            """``obs -> q_goal``: the learned IK on ``p_des`` (and its refinement)."""

            def __init__(self) -> None:
                super().__init__()
                self.gate = sequential("ik_gate_", ik_act)
                self.heads = nn.ModuleList(sequential(f"ik_head{k}_", ik_act) for k in range(heads))
                self.register_buffer("ik_lower", t["ik_lower"])
                self.register_buffer("ik_upper", t["ik_upper"])
                self.refine = torch_refine(arrays) if refine else None

            def forward(self, obs: torch.Tensor) -> torch.Tensor:
                n = len(cols)
                p = obs[:, 2 * n : 2 * n + 3]
                branch = self.gate(p).argmax(1, keepdim=True)
                ys = torch.stack([h(p) for h in self.heads], 1)
                y = torch.gather(ys, 1, branch.unsqueeze(2).expand(-1, 1, ys.shape[2])).squeeze(1)
                angles = [torch.atan2(y[:, c], y[:, c + 1]) if w else y[:, c] for c, w in zip(cols, wrap, strict=True)]
                q_hat = torch.maximum(torch.minimum(torch.stack(angles, 1), self.ik_upper), self.ik_lower)
                return self.refine(q_hat, p) if self.refine is not None else q_hat

        class Act(nn.Module):
            """``(obs, q_goal) -> action``: the joint policy on ``[q, qd, q_goal - q]`` (or ``q_goal``)."""

            def __init__(self) -> None:
                super().__init__()
                self.policy = policy_net()
                self.clamp = Clamp()

            def forward(self, obs: torch.Tensor, q_goal: torch.Tensor) -> torch.Tensor:
                n = len(cols)
                q, qd = obs[:, :n], obs[:, n : 2 * n]
                goal = q_goal - q if joint_error else q_goal
                return self.clamp(self.policy(torch.cat([q, qd, goal], 1)))

        return Goal().eval(), Act().eval()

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


def _is_float(v: Any) -> bool:
    return isinstance(v, np.ndarray) and v.dtype.kind == "f"


def write_formats(arrays: dict[str, Any], out: Path, formats: tuple[str, ...] = tuple(FILES)) -> dict[str, Path]:
    """Write the arrays in each of ``formats``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    if "numpy" in formats:
        write_npz(arrays, out / FILES["numpy"])
        shutil.copyfile(Path(numpy_policy.__file__), out / "numpy_policy.py")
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
            n = len(np.asarray(arrays["ik_cols"]))
            obs = torch.zeros(1, 2 * n + 3)
            with torch.inference_mode(), quiet_torchscript():
                goal, act = module
                goal_traced = torch.jit.trace(goal, (obs,))
                act_traced = torch.jit.trace(act, (obs, torch.zeros(1, n)))
            with quiet_torchscript():  # scripted (the branch on reuse), its two parts traced
                traced = torch.jit.freeze(torch.jit.script(_goal_state_class()(goal_traced, act_traced)).eval())
        else:
            d = int(np.asarray(arrays["w0" if kind == "mlp" else "gru0_w_ih"]).shape[0])
            example: tuple = (torch.zeros(1, d),)
            if kind == "gru":
                example += (torch.zeros(_n_layers(arrays, "gru"), 1, int(np.asarray(arrays["gru0_w_hh"]).shape[0])),)
            with torch.inference_mode(), quiet_torchscript():
                traced = torch.jit.freeze(torch.jit.trace(module, example))
        traced.save(str(out / FILES["torchscript"]))
        paths["torchscript"] = out / FILES["torchscript"]
    return paths
