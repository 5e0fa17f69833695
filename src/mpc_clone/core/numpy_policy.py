"""A cloned policy with nothing but NumPy: copy this file and ``policy.npz`` into a robot's process.

This module imports nothing from mpc-clone (``mpc-clone export`` copies it beside the weights).
The ``.npz`` holds float32 arrays with the training normalisation folded into the first and last
layers, so the policy takes raw SI observations and returns raw actions, clamped to the bounds
the manifest states::

    policy = NumpyPolicy("policy.npz")
    policy.reset(1)                       # a new episode (clears a GRU's hidden state)
    action = policy(observation[None])    # float32 [B, d] -> [B, n]

Keys: ``kind`` ("mlp", "gru" or "composed"), ``activation``; MLP: ``w0, b0, ..., wK, bK`` with
``x @ w + b``; GRU: ``gru{l}_w_ih (in, 3H)``, ``gru{l}_w_hh (H, 3H)``, ``gru{l}_b_ih``,
``gru{l}_b_hh`` (gates r, z, n as in PyTorch), ``head_w (H, n)``, ``head_b``; ``action_low``,
``action_high``; ``anchor_keep`` (an MLP anchored at the goal): the input's columns kept in the
anchor, ``y = mlp(x) - mlp(x * anchor_keep)``, so that at rest on the goal the policy commands 0;
``anchor_rest`` (d, n), when the expert's rest is not 0 (the observer mode's ``-d_hat``): ``+ x @ anchor_rest``.
A *composed* policy takes ``[q, qd, p_des]`` and needs no IK at run time: a
learned IK (``ik_gate_w{i}/b{i}``, ``ik_head{k}_w{i}/b{i}``, ``ik_cols``, ``ik_wrap``,
``ik_lower``, ``ik_upper``, ``ik_activation``) turns ``p_des`` into ``q_hat`` (the gate picks a
branch head; (sin, cos) columns of wrap joints decoded with atan2; clamped to the limits), and
the MLP above runs on ``[q, qd, q_hat - q]`` (``goal`` = "joint_error") or ``[q, qd, q_hat]``.
With ``ik_refine_steps`` > 0, ``q_hat`` is then refined by that many damped Gauss-Newton steps on
the arm's own forward kinematics (``ik_fk_*``: the chain's body offsets and rotations, its joints'
axes and anchors, the site; :func:`chain_fk`), ``q += J^T (J J^T + lambda^2 I)^-1 (p_des - fk(q))``
clamped to the limits, with a pull toward the posture ``ik_posture`` (``ik_posture_gain``,
``ik_refine_polish``, ``ik_refine_tol``: :func:`refine_ik`): the network's guess picks the solution
(branch and posture), the steps put the hand on the target. Still no solver and no simulator: a
few dozen 3 x 3 solves once per goal.
"""

from __future__ import annotations

import numpy as np

_ACT = {
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))),
    "silu": lambda x: x / (1.0 + np.exp(-x)),
    "leaky_relu": lambda x: np.where(x > 0, x, 0.01 * x),
}


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _layers(arrays: dict, prefix: str) -> list:
    n = sum(1 for k in arrays if k.startswith(f"{prefix}w") and k[len(prefix) + 1 :].isdigit())
    return [(arrays[f"{prefix}w{i}"], arrays[f"{prefix}b{i}"]) for i in range(n)]


def _mlp(x: np.ndarray, layers: list, act) -> np.ndarray:
    for w, b in layers[:-1]:
        x = act(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix of ``v (3,)``: ``skew(v) @ w = v x w``."""
    x, y, z = (float(c) for c in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rodrigues(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(B, 3, 3)`` about the unit ``axis`` by ``angle (B,)``."""
    k = skew(axis)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def chain_fk(q: np.ndarray, a: dict) -> tuple[np.ndarray, np.ndarray]:
    """End-effector position ``(B, 3)`` and positional Jacobian ``(B, 3, n)`` at joint angles
    ``q (B, n)`` from the ``ik_fk_*`` arrays (MuJoCo's frame arithmetic: each body's offset and
    rotation in its parent's frame, then each joint's rotation about its anchor or shift along its
    axis by ``q - qpos0``; a joint with ``arm`` -1 is held at ``value``). In float64."""
    b = len(q)
    rot = np.broadcast_to(np.eye(3), (b, 3, 3))
    x = np.zeros((b, 3))
    cols = []  # (arm index, hinge, world axis, world anchor)
    joints = list(zip(a["ik_fk_jbody"], a["ik_fk_hinge"], a["ik_fk_axis"], a["ik_fk_anchor"], a["ik_fk_arm"],
                      a["ik_fk_value"], a["ik_fk_qpos0"], strict=True))  # fmt: skip
    for i, (pos, r) in enumerate(zip(a["ik_fk_pos"], a["ik_fk_rot"], strict=True)):
        x = x + rot @ pos
        rot = rot @ r
        for body, hinge, axis, anchor, arm, value, qpos0 in joints:
            if body != i:
                continue
            angle = (q[:, arm] if arm >= 0 else np.full(b, value)) - qpos0
            w = rot @ axis
            if hinge:
                at = x + rot @ anchor
                rot = rot @ rodrigues(axis, angle)
                x = at - rot @ anchor
            else:
                at = x
                x = x + w * angle[:, None]
            if arm >= 0:
                cols.append((int(arm), bool(hinge), w, at))
    p = x + rot @ a["ik_fk_site"]
    jac = np.zeros((b, 3, q.shape[1]))
    for arm, hinge, w, at in cols:
        jac[:, :, arm] = np.cross(w, p - at) if hinge else w
    return p, jac


def _gn_step(q: np.ndarray, p: np.ndarray, a: dict, limits: tuple, damping: float, pull: float) -> np.ndarray:
    x, jac = chain_fk(q, a)
    jt = np.swapaxes(jac, 1, 2)
    pinv = jt @ np.linalg.inv(jac @ jt + damping**2 * np.eye(3))  # (B, n, 3)
    dq = (pinv @ (p - x)[:, :, None])[:, :, 0]
    if pull > 0:
        to_posture = a["ik_posture"] - q
        dq += pull * (to_posture - (pinv @ (jac @ to_posture[:, :, None]))[:, :, 0])
    return np.minimum(np.maximum(q + dq, limits[0]), limits[1])


def refine_ik(
    q: np.ndarray, p: np.ndarray, a: dict, steps: int, damping: float, posture_gain: float = 0.0,
    polish: int = 0, tol: float = 0.0,
) -> np.ndarray:  # fmt: skip
    """``steps`` damped Gauss-Newton steps from ``q (B, n)`` toward ``fk(q) = p (B, 3)``, each
    clamped to the joint limits ``ik_lower``/``ik_upper``. With ``posture_gain`` > 0 (a redundant
    arm), all steps but the last ``polish`` also move that fraction of the way to the posture
    ``ik_posture`` inside the null space of the hand's position, ``(I - J+ J) (q_posture - q)``;
    where that answer misses ``p`` by more than ``tol`` beyond what ``steps`` plain steps miss by
    (the pull can run a joint into its limit), the plain answer is taken."""
    start, p = q.astype(np.float64), p.astype(np.float64)
    limits = (a["ik_lower"].astype(np.float64), a["ik_upper"].astype(np.float64))
    chains = []
    for pull in (posture_gain, 0.0) if posture_gain > 0 else (0.0,):
        q = start
        for k in range(steps):
            q = _gn_step(q, p, a, limits, damping, pull if k < steps - polish else 0.0)
        chains.append(q)
    if posture_gain <= 0:
        return chains[0]
    miss = [np.linalg.norm(chain_fk(c, a)[0] - p, axis=1) for c in chains]
    return np.where((miss[0] <= miss[1] + tol)[:, None], chains[0], chains[1])


class NumpyPolicy:
    """Forward pass of an exported MLP or GRU policy.

    Args:
        path: the ``policy.npz`` written by ``mpc-clone export``.
    """

    def __init__(self, path: str):
        with np.load(path, allow_pickle=False) as z:
            self.arrays = {k: z[k] for k in z.files}
        self.kind = str(self.arrays["kind"])
        self.low, self.high = self.arrays["action_low"], self.arrays["action_high"]
        if self.kind in ("mlp", "composed"):
            self.act = _ACT[str(self.arrays["activation"])]
            self.layers = _layers(self.arrays, "")
            self.anchor_keep = self.arrays.get("anchor_keep")
            self.anchor_rest = self.arrays.get("anchor_rest")
        if self.kind == "composed":
            a = self.arrays
            self.ik_act = _ACT[str(a["ik_activation"])]
            self.gate = _layers(a, "ik_gate_")
            k = sum(1 for key in a if key.startswith("ik_head") and key.endswith("_w0"))
            self.ik_heads = [_layers(a, f"ik_head{i}_") for i in range(k)]
            self.ik_cols, self.ik_wrap = a["ik_cols"], a["ik_wrap"]
            self.ik_lower, self.ik_upper = a["ik_lower"], a["ik_upper"]
            self.joint_error = str(a["goal"]) == "joint_error"
            self.refine_steps = int(a.get("ik_refine_steps", 0))
            self.refine_damping = float(a.get("ik_refine_damping", 0.0))
            self.posture_gain = float(a.get("ik_posture_gain", 0.0))
            self.refine_polish, self.refine_tol = int(a.get("ik_refine_polish", 0)), float(a.get("ik_refine_tol", 0.0))
        if self.kind == "gru":
            n = sum(1 for k in self.arrays if k.endswith("_w_ih"))
            self.gru = [tuple(self.arrays[f"gru{i}_{p}"] for p in ("w_ih", "w_hh", "b_ih", "b_hh")) for i in range(n)]
            self.hidden = self.gru[0][1].shape[0]
        self.h: list[np.ndarray] | None = None
        self._ik_cache: tuple[tuple, np.ndarray] | None = None

    def reset(self, batch_size: int = 1) -> None:
        """Start new episodes (a GRU's hidden state back to zero)."""
        self.h = None

    def ik(self, p: np.ndarray) -> np.ndarray:
        """The learned IK of a composed policy: ``p_des (B, 3) -> q_hat (B, n)``. The goal is constant
        within an episode, so the answer for the last ``p_des`` is kept (exactly the same numbers)."""
        key = (p.shape, p.dtype.str, p.tobytes())  # exact, and cheaper than comparing arrays
        if self._ik_cache is not None and self._ik_cache[0] == key:
            return self._ik_cache[1]
        q_hat = self._ik(p)
        self._ik_cache = (key, q_hat)
        return q_hat

    def _ik(self, p: np.ndarray) -> np.ndarray:
        branch = _mlp(p, self.gate, self.ik_act).argmax(1)
        y = np.stack([_mlp(p, head, self.ik_act) for head in self.ik_heads], 1)[np.arange(len(p)), branch]
        q = np.array(
            [
                np.arctan2(y[:, c], y[:, c + 1]) if w else y[:, c]
                for c, w in zip(self.ik_cols, self.ik_wrap, strict=True)
            ]
        )
        q = np.maximum(np.minimum(q.T.astype(np.float32), self.ik_upper), self.ik_lower)
        if self.refine_steps:
            q = refine_ik(
                q, p, self.arrays, self.refine_steps, self.refine_damping, self.posture_gain, self.refine_polish,
                self.refine_tol,
            )  # fmt: skip
            q = q.astype(np.float32)
        return q

    def _compose(self, obs: np.ndarray) -> np.ndarray:
        n = len(self.ik_cols)
        q, qd, p = obs[:, :n], obs[:, n : 2 * n], obs[:, 2 * n : 2 * n + 3]
        q_hat = self.ik(p)
        return np.concatenate([q, qd, q_hat - q if self.joint_error else q_hat], 1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = obs if obs.dtype == np.float32 else obs.astype(np.float32)
        if self.kind == "composed":
            x = self._compose(x)
        if self.kind in ("mlp", "composed"):
            if self.anchor_keep is None:
                y = _mlp(x, self.layers, self.act)
            else:  # both passes in one: at batch 1 a NumPy call costs more than its arithmetic
                both = _mlp(np.concatenate([x, x * self.anchor_keep]), self.layers, self.act)
                y = both[: len(x)] - both[len(x) :]
                if self.anchor_rest is not None:
                    y = y + x @ self.anchor_rest
        else:
            if self.h is None or self.h[0].shape[0] != len(x):
                self.h = [np.zeros((len(x), self.hidden), np.float32) for _ in self.gru]
            for i, (w_ih, w_hh, b_ih, b_hh) in enumerate(self.gru):
                gi, gh = x @ w_ih + b_ih, self.h[i] @ w_hh + b_hh
                h3 = self.hidden
                r = _sigmoid(gi[:, :h3] + gh[:, :h3])
                z = _sigmoid(gi[:, h3 : 2 * h3] + gh[:, h3 : 2 * h3])
                n = np.tanh(gi[:, 2 * h3 :] + r * gh[:, 2 * h3 :])
                x = self.h[i] = (1.0 - z) * n + z * self.h[i]
            y = x @ self.arrays["head_w"] + self.arrays["head_b"]
        return np.maximum(np.minimum(y, self.high), self.low)  # the same clamp as the other runtimes
