"""The ONNX form of an exported policy: the folded arrays as a graph written with ``onnx.helper``.

MatMul/Add/activation for an MLP (a composed policy's learned IK in the ``else`` branch of an
``If``, so that it runs once per goal, its refinement from :mod:`mpc_clone.export_ik_refine`),
ONNX ``GRU`` ops with ``linear_before_reset=1`` (PyTorch's semantics) with the hidden state as an
explicit input and output; every output clamped per joint, ``max(min(y, high), low)``, as in the
other runtimes. Written by :mod:`mpc_clone.export_writers`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_clone.core.exported import ExportError
from mpc_clone.export_ik_refine import onnx_refine_nodes

ONNX_ACTIVATIONS = {"relu": "Relu", "tanh": "Tanh", "elu": "Elu", "leaky_relu": "LeakyRelu"}


def n_layers(arrays: dict[str, Any], kind: str) -> int:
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
            if "anchor_rest" in arrays:  # + x @ rest: the expert's rest on the goal (-d_hat)
                nodes.append(helper.make_node("MatMul", [x, const("anchor_rest", arrays["anchor_rest"])], ["y_rest"]))
                nodes.append(helper.make_node("Add", [y, "y_rest"], ["y_rested"]))
                y = "y_rested"
        nodes += clamp_nodes(helper, y, low, high)
        inputs = [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", d])]
        outputs = [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["B", n_out])]
        if kind == "composed":  # the goal's joint angles, computed once per goal: GOAL_STATE
            inputs += goal_io[0]
            outputs += goal_io[1]
    else:
        layers = n_layers(arrays, kind)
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
    and ``goal_out`` returns the goal's angles for the next call (``GOAL_STATE`` in
    :mod:`mpc_clone.export_writers`)."""
    from onnx import TensorProto, numpy_helper

    act = str(arrays["ik_activation"])
    ik: list = []  # the nodes of the IK's branch

    def cols(into: list, name: str, start: int, stop: int, src: str = "obs") -> str:
        bounds = [const_i64(inits, f"{name}_{k}", [v]) for k, v in (("s", start), ("e", stop), ("ax", 1))]
        into.append(helper.make_node("Slice", [src, *bounds], [name]))
        return name

    q, qd, p = cols(nodes, "in_q", 0, n), cols(nodes, "in_qd", n, 2 * n), cols(nodes, "in_p", 2 * n, 2 * n + 3)
    gate = _mlp_nodes(helper, ik, const, arrays, "ik_gate_", p, act)
    ik.append(helper.make_node("ArgMax", [gate], ["branch"], axis=1, keepdims=1))
    heads = sum(1 for k in arrays if k.startswith("ik_head") and k.endswith("_w0"))
    picked = []
    for k in range(heads):  # exact selection: the chosen head times 1, the others times 0
        y = _mlp_nodes(helper, ik, const, arrays, f"ik_head{k}_", p, act)
        ik += [
            helper.make_node("Equal", ["branch", const_i64(inits, f"branch{k}", [k])], [f"is{k}"]),
            helper.make_node("Cast", [f"is{k}"], [f"isf{k}"], to=1),
            helper.make_node("Mul", [y, f"isf{k}"], [f"pick{k}"]),
        ]
        picked.append(f"pick{k}")
    ik.append(helper.make_node("Sum", picked, ["y_ik"]))
    angles = []
    for j, (c, w) in enumerate(zip(np.asarray(arrays["ik_cols"]), np.asarray(arrays["ik_wrap"]), strict=True)):
        c = int(c)
        if w:
            s_, c_ = cols(ik, f"ik_s{j}", c, c + 1, "y_ik"), cols(ik, f"ik_c{j}", c + 1, c + 2, "y_ik")
            _atan2_nodes(helper, ik, const, s_, c_, f"ik_q{j}")
            angles.append(f"ik_q{j}")
        else:
            angles.append(cols(ik, f"ik_q{j}", c, c + 1, "y_ik"))
    ik.append(helper.make_node("Concat", angles, ["q_raw"], axis=1))
    lo, hi = const("ik_lower", arrays["ik_lower"]), const("ik_upper", arrays["ik_upper"])
    ik += [helper.make_node("Min", ["q_raw", hi], ["q_min"]), helper.make_node("Max", ["q_min", lo], ["q_hat"])]
    q_goal = "q_hat"
    if int(arrays.get("ik_refine_steps", 0)) > 0:  # Gauss-Newton steps on the arm's forward kinematics
        q_goal = onnx_refine_nodes(helper, numpy_helper, ik, inits, arrays, "q_hat", p)
    ik.append(helper.make_node("Identity", [q_goal], ["goal_learned"]))
    out = [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", n]) for name in ("goal_given", "goal_learned")]
    reuse = helper.make_graph([helper.make_node("Identity", ["goal_in"], ["goal_given"])], "reuse_goal", [], [out[0]])
    learn = helper.make_graph(ik, "learned_ik", [], [out[1]])
    nodes += [
        helper.make_node("If", ["reuse"], ["q_goal"], then_branch=reuse, else_branch=learn),
        helper.make_node("Identity", ["q_goal"], ["goal_out"]),
    ]
    goal = "q_goal"
    if str(arrays["goal"]) == "joint_error":
        nodes.append(helper.make_node("Sub", [goal, q], ["q_err"]))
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
