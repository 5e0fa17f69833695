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
``action_high``. A *composed* policy takes ``[q, qd, p_des]`` and needs no IK at run time: a
learned IK (``ik_gate_w{i}/b{i}``, ``ik_head{k}_w{i}/b{i}``, ``ik_cols``, ``ik_wrap``,
``ik_lower``, ``ik_upper``, ``ik_activation``) turns ``p_des`` into ``q_hat`` (the gate picks a
branch head; (sin, cos) columns of wrap joints decoded with atan2; clamped to the limits), and
the MLP above runs on ``[q, qd, q_hat - q]`` (``goal`` = "joint_error") or ``[q, qd, q_hat]``.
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
        if self.kind == "composed":
            a = self.arrays
            self.ik_act = _ACT[str(a["ik_activation"])]
            self.gate = _layers(a, "ik_gate_")
            k = sum(1 for key in a if key.startswith("ik_head") and key.endswith("_w0"))
            self.ik_heads = [_layers(a, f"ik_head{i}_") for i in range(k)]
            self.ik_cols, self.ik_wrap = a["ik_cols"], a["ik_wrap"]
            self.ik_lower, self.ik_upper = a["ik_lower"], a["ik_upper"]
            self.joint_error = str(a["goal"]) == "joint_error"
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
        return np.maximum(np.minimum(q.T.astype(np.float32), self.ik_upper), self.ik_lower)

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
            y = _mlp(x, self.layers, self.act)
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
