"""Writers of an exported policy: the folded float32 arrays written as NumPy, ONNX and TorchScript.

``mpc-clone export`` (and ``compose``) turn a checkpoint into *arrays* (see
:mod:`mpc_clone.core.numpy_policy` for the keys: the training normalisation folded into the first
and last layers, the output clamp stated) and write them three ways from those same arrays:

* ``policy.npz`` + ``numpy_policy.py``: the dependency-free NumPy runtime;
* ``policy.onnx``: the graph written with ``onnx.helper`` (:mod:`mpc_clone.export_onnx`);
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
from mpc_clone.core.exported import FILES, quiet_torchscript
from mpc_clone.export_ik_refine import torch_refine
from mpc_clone.export_onnx import n_layers, onnx_model


def write_npz(arrays: dict[str, Any], path: Path) -> None:
    np.savez(path, **{k: np.asarray(v) for k, v in arrays.items()})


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
        """``net(x) - net(x * keep) + x @ rest``: the policy anchored at the goal (``anchor_keep``;
        ``anchor_rest``, the expert's rest there, zeros where the file has none)."""

        def __init__(self, net: nn.Module) -> None:
            super().__init__()
            self.net = net
            self.register_buffer("keep", t["anchor_keep"])
            rest = t.get("anchor_rest")
            self.register_buffer("rest", torch.zeros(len(t["anchor_keep"]), 0) if rest is None else rest)
            self.has_rest = rest is not None

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = self.net(x) - self.net(x * self.keep)
            return y + x @ self.rest if self.has_rest else y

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

    layers = n_layers(arrays, kind)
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
                example += (torch.zeros(n_layers(arrays, "gru"), 1, int(np.asarray(arrays["gru0_w_hh"]).shape[0])),)
            with torch.inference_mode(), quiet_torchscript():
                traced = torch.jit.freeze(torch.jit.trace(module, example))
        traced.save(str(out / FILES["torchscript"]))
        paths["torchscript"] = out / FILES["torchscript"]
    return paths
