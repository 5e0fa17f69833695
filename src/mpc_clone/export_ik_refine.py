"""The composed policy's IK refinement in the ONNX and TorchScript forms of an export.

:func:`mpc_clone.core.numpy_policy.refine_ik` is the definition: from the learned IK's ``q_hat``,
``ik_refine_steps`` damped Gauss-Newton steps on the arm's forward kinematics (the ``ik_fk_*``
arrays), all but the last ``ik_refine_polish`` with a pull toward the posture ``ik_posture``
inside the null space of the hand's position, clamped to the joint limits; that answer unless it
misses the target by ``ik_refine_tol`` more than the same number of plain steps does. The two
writers here compute the same steps in float64 (the NumPy runtime's precision), unrolled: the
number of steps is fixed at export.

Both use the same arithmetic as the NumPy form, in a shape ONNX has operators for: a hinge's
Jacobian column ``w x (p - a)`` as ``R K R^T (p - a)`` (``R`` the joint frame's rotation, ``K``
the cross-product matrix of its axis in that frame), a 3 x 3 inverse by its adjugate (ONNX has no
inverse), joints held off the arm folded into constant rotations.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_clone.core.numpy_policy import rodrigues, skew


def chain_ops(arrays: dict[str, Any]) -> list[tuple]:
    """The chain as a list of operations, in order: ``("offset", pos)``, ``("rotate", R)`` (a body's
    rotation or a held joint's), ``("hinge", arm, axis, anchor, qpos0)``, ``("slide", arm, axis,
    qpos0)`` and ``("held_slide", shift)``; then ``("site", pos)``."""
    ops: list[tuple] = []
    joints = list(
        zip(
            arrays["ik_fk_jbody"], arrays["ik_fk_hinge"], arrays["ik_fk_axis"], arrays["ik_fk_anchor"],
            arrays["ik_fk_arm"], arrays["ik_fk_value"], arrays["ik_fk_qpos0"], strict=True,
        )
    )  # fmt: skip
    for i, (pos, rot) in enumerate(zip(arrays["ik_fk_pos"], arrays["ik_fk_rot"], strict=True)):
        ops += [("offset", np.asarray(pos, float)), ("rotate", np.asarray(rot, float))]
        for body, hinge, axis, anchor, arm, value, qpos0 in joints:
            if body != i:
                continue
            axis, anchor = np.asarray(axis, float), np.asarray(anchor, float)
            if arm >= 0:
                moving = ("hinge", int(arm), axis, anchor) if hinge else ("slide", int(arm), axis)
                ops.append((*moving, float(qpos0)))
            elif hinge:  # a held hinge: about its anchor by a constant angle
                rot = rodrigues(axis, np.array([float(value) - float(qpos0)]))[0]
                ops += [("offset", anchor), ("rotate", rot), ("offset", -(rot.T @ anchor))]
            else:
                ops.append(("offset", axis * (float(value) - float(qpos0))))
    ops.append(("site", np.asarray(arrays["ik_fk_site"], float)))
    return ops


def refine_settings(arrays: dict[str, Any]) -> tuple[int, float, float, int, float]:
    """``(steps, damping, posture_gain, polish, tol)`` of an export's refinement."""
    return (
        int(arrays["ik_refine_steps"]), float(arrays["ik_refine_damping"]), float(arrays.get("ik_posture_gain", 0.0)),
        int(arrays.get("ik_refine_polish", 0)), float(arrays.get("ik_refine_tol", 0.0)),
    )  # fmt: skip


# ---------------------------------------------------------------------- TorchScript
def torch_refine(arrays: dict[str, Any]):
    """An ``nn.Module`` ``(q_hat (B, n) float32, p (B, 3) float32) -> q (B, n) float32`` (traced)."""
    import torch
    from torch import nn

    steps, damping, gain, polish, tol = refine_settings(arrays)

    def d(v) -> torch.Tensor:
        return torch.as_tensor(np.asarray(v, float), dtype=torch.float64)

    # the chain's constants as tensors once (the trace bakes them in): vectors as (3, 1) columns
    ops: list[tuple] = []
    for op in chain_ops(arrays):
        if op[0] in ("offset", "site"):
            ops.append((op[0], d(op[1]).view(3, 1)))
        elif op[0] == "rotate":
            ops.append((op[0], d(op[1])))
        elif op[0] == "hinge":
            k = skew(op[2])
            ops.append(("hinge", op[1], d(k), d(k @ k), d(op[3]).view(3, 1), op[4]))
        else:
            ops.append(("slide", op[1], d(op[2]).view(3, 1), op[3]))
    eye = torch.eye(3, dtype=torch.float64)

    class Refine(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("lower", d(arrays["ik_lower"]))
            self.register_buffer("upper", d(arrays["ik_upper"]))
            self.register_buffer("posture", d(arrays["ik_posture"] if gain > 0 else [0.0]))

        def fk(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            b, n = q.shape
            rot = torch.eye(3, dtype=q.dtype).expand(b, 3, 3)
            x = torch.zeros(b, 3, 1, dtype=q.dtype)
            cols: list = [None] * n
            for op in ops:
                if op[0] in ("offset", "site"):
                    x = x + rot @ op[1]
                elif op[0] == "rotate":
                    rot = rot @ op[1]
                elif op[0] == "hinge":
                    _, arm, k, kk, anchor, qpos0 = op
                    angle = (q[:, arm] - qpos0).view(b, 1, 1)
                    at = x + rot @ anchor
                    cols[arm] = ("hinge", rot, at, k)
                    rot = rot @ (eye + torch.sin(angle) * k + (1 - torch.cos(angle)) * kk)
                    x = at - rot @ anchor
                else:  # slide
                    _, arm, axis, qpos0 = op
                    w = rot @ axis
                    cols[arm] = ("slide", w)
                    x = x + w * (q[:, arm] - qpos0).view(b, 1, 1)
            jac = []
            for c in cols:
                if c[0] == "hinge":
                    _, r, at, k = c
                    jac.append(r @ (k @ (r.transpose(1, 2) @ (x - at))))
                else:
                    jac.append(c[1])
            return x, torch.cat(jac, 2)

        def step(self, q: torch.Tensor, target: torch.Tensor, pull: float) -> torch.Tensor:
            x, jac = self.fk(q)
            jt = jac.transpose(1, 2)
            pinv = jt @ torch.linalg.inv(jac @ jt + damping**2 * eye)
            dq = pinv @ (target - x)
            if pull > 0:
                to_posture = (self.posture - q).unsqueeze(2)
                dq = dq + pull * (to_posture - pinv @ (jac @ to_posture))
            return torch.maximum(torch.minimum(q + dq.squeeze(2), self.upper), self.lower)

        def forward(self, q_hat: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
            start, target = q_hat.double(), p.double().unsqueeze(2)
            chains = []
            for pull in [gain, 0.0] if gain > 0 else [0.0]:
                q = start
                for k in range(steps):
                    q = self.step(q, target, pull if k < steps - polish else 0.0)
                chains.append(q)
            if gain > 0:
                miss = [(self.fk(c)[0] - target).squeeze(2).norm(dim=1, keepdim=True) for c in chains]
                chains = [torch.where(miss[0] <= miss[1] + tol, chains[0], chains[1])]
            return chains[0].float()

    return Refine()


# ---------------------------------------------------------------------- ONNX
class _Graph:
    """Fresh names for the nodes of the refinement (prefix ``gn_``), float64 constants."""

    def __init__(self, helper, numpy_helper, nodes: list, inits: list) -> None:
        self.helper, self.numpy_helper, self.nodes, self.inits = helper, numpy_helper, nodes, inits
        self.count = 0

    def name(self) -> str:
        self.count += 1
        return f"gn_{self.count}"

    def const(self, value, dtype=np.float64) -> str:
        name = self.name()
        self.inits.append(self.numpy_helper.from_array(np.array(value, dtype=dtype), name))  # 0-d stays 0-d
        return name

    def op(self, kind: str, *inputs: str, **attrs) -> str:
        out = self.name()
        self.nodes.append(self.helper.make_node(kind, list(inputs), [out], name=out, **attrs))
        return out


def onnx_refine_nodes(
    helper, numpy_helper, nodes: list, inits: list, arrays: dict[str, Any], q_hat: str, p: str
) -> str:
    """Nodes from ``q_hat (B, n)`` and ``p (B, 3)`` (float32) to the refined ``q`` (float32); returns its name."""
    g = _Graph(helper, numpy_helper, nodes, inits)
    ops = chain_ops(arrays)
    steps, damping, gain, polish, tol = refine_settings(arrays)
    n = len(np.asarray(arrays["ik_lower"]))
    lower, upper = g.const(np.asarray(arrays["ik_lower"], float)), g.const(np.asarray(arrays["ik_upper"], float))
    eye = g.const(np.eye(3))
    axis12, axis1, axis2 = g.const([1, 2], np.int64), g.const([1], np.int64), g.const([2], np.int64)
    target = g.op("Unsqueeze", g.op("Cast", p, to=11), axis2)  # (B, 3, 1) float64
    # the 3 x 3 inverse by cofactors: C[i][j] = A[i+1][j+1] A[i+2][j+2] - A[i+1][j+2] A[i+2][j+1] (mod 3)
    shifts = ((1, 1), (2, 2), (1, 2), (2, 1))
    idx = [[((i + a) % 3) * 3 + (j + b) % 3 for i in range(3) for j in range(3)] for a, b in shifts]
    idx_c = [g.const(v, np.int64) for v in idx]
    first_row = g.const([0, 1, 2], np.int64)
    shape9, shape33 = g.const([-1, 9], np.int64), g.const([-1, 3, 3], np.int64)

    def fk(q: str) -> tuple[str, str]:  # (B, 3, 1) position, (B, 3, n) Jacobian
        rot, x = g.const(np.eye(3)[None]), g.const(np.zeros((1, 3, 1)))  # (1 or B, 3, 3), (1 or B, 3, 1)
        cols: dict[int, tuple] = {}

        def mat(r: str, m: np.ndarray) -> str:  # r @ m for a constant 3 x 3 or 3 x 1
            return g.op("MatMul", r, g.const(m))

        for op in ops:
            if op[0] in ("offset", "site"):
                x = g.op("Add", x, mat(rot, op[1].reshape(3, 1)))
            elif op[0] == "rotate":
                rot = mat(rot, op[1])
            elif op[0] == "hinge":
                _, arm, axis, anchor, qpos0 = op
                k = skew(axis)
                angle = g.op("Sub", g.op("Gather", q, g.const(arm, np.int64), axis=1), g.const(qpos0))  # (B,)
                angle = g.op("Unsqueeze", angle, axis12)  # (B, 1, 1)
                turn = g.op(
                    "Add",
                    g.op("Add", g.const(np.eye(3)), g.op("Mul", g.op("Sin", angle), g.const(k))),
                    g.op("Mul", g.op("Sub", g.const(1.0), g.op("Cos", angle)), g.const(k @ k)),
                )
                at = g.op("Add", x, mat(rot, anchor.reshape(3, 1)))
                cols[arm] = ("hinge", rot, at, k)
                rot = g.op("MatMul", rot, turn)
                x = g.op("Sub", at, g.op("MatMul", rot, g.const(anchor.reshape(3, 1))))
            else:  # slide
                _, arm, axis, qpos0 = op
                w = mat(rot, axis.reshape(3, 1))
                cols[arm] = ("slide", w)
                shift = g.op("Sub", g.op("Gather", q, g.const(arm, np.int64), axis=1), g.const(qpos0))
                x = g.op("Add", x, g.op("Mul", w, g.op("Unsqueeze", shift, axis12)))
        jac_cols = []
        for arm in range(n):
            c = cols[arm]
            if c[0] == "hinge":
                _, r_j, at, k = c
                r_t = g.op("Transpose", r_j, perm=[0, 2, 1])
                local = g.op("MatMul", g.const(k), g.op("MatMul", r_t, g.op("Sub", x, at)))
                jac_cols.append(g.op("MatMul", r_j, local))
            else:
                jac_cols.append(c[1])
        return x, g.op("Concat", *jac_cols, axis=2)

    def step(q: str, pull: float) -> str:
        x, jac = fk(q)
        jt = g.op("Transpose", jac, perm=[0, 2, 1])
        a = g.op("Add", g.op("MatMul", jac, jt), g.op("Mul", g.const(damping**2), eye))
        flat = g.op("Reshape", a, shape9)
        prods = [g.op("Gather", flat, i, axis=1) for i in idx_c]
        cof = g.op("Sub", g.op("Mul", prods[0], prods[1]), g.op("Mul", prods[2], prods[3]))  # (B, 9), symmetric
        det = g.op(
            "ReduceSum",
            g.op("Mul", g.op("Gather", flat, first_row, axis=1), g.op("Gather", cof, first_row, axis=1)),
            axis1,
            keepdims=1,
        )  # (B, 1)
        inv = g.op("Reshape", g.op("Div", cof, det), shape33)
        pinv = g.op("MatMul", jt, inv)  # (B, n, 3)
        dq = g.op("MatMul", pinv, g.op("Sub", target, x))  # (B, n, 1)
        if pull > 0:
            to_posture = g.op("Unsqueeze", g.op("Sub", g.const(np.asarray(arrays["ik_posture"], float)), q), axis2)
            null = g.op("Sub", to_posture, g.op("MatMul", pinv, g.op("MatMul", jac, to_posture)))
            dq = g.op("Add", dq, g.op("Mul", g.const(pull), null))
        q = g.op("Add", q, g.op("Squeeze", dq, axis2))
        return g.op("Max", g.op("Min", q, upper), lower)

    def miss(q: str) -> str:  # (B, 1): |fk(q) - p|
        x, _ = fk(q)
        d = g.op("Squeeze", g.op("Sub", x, target), axis2)
        return g.op("Sqrt", g.op("ReduceSum", g.op("Mul", d, d), axis1, keepdims=1))

    start = g.op("Cast", q_hat, to=11)
    chains = []
    for pull in ([gain, 0.0] if gain > 0 else [0.0]):
        q = start
        for k in range(steps):
            q = step(q, pull if k < steps - polish else 0.0)
        chains.append(q)
    if gain > 0:  # the posture's answer unless it misses the target by tol more than the plain steps'
        keep = g.op("LessOrEqual", miss(chains[0]), g.op("Add", miss(chains[1]), g.const(tol)))
        chains = [g.op("Where", keep, chains[0], chains[1])]
    return g.op("Cast", chains[0], to=1)
