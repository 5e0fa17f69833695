"""A cloned policy with nothing but NumPy: copy this file and ``policy.npz`` into a robot's process.

This module imports nothing from mpc-clone (``mpc-clone export`` copies it beside the weights).
The ``.npz`` holds float32 arrays with the training normalisation folded into the first and last
layers, so the policy takes raw SI observations and returns raw actions, clamped to the bounds
the manifest states::

    policy = NumpyPolicy("policy.npz")
    policy.reset(1)                       # a new episode (clears a GRU's hidden state)
    action = policy(observation[None])    # float32 [B, d] -> [B, n]

Keys: ``kind`` ("mlp" or "gru"), ``activation``; MLP: ``w0, b0, ..., wK, bK`` with ``x @ w + b``;
GRU: ``gru{l}_w_ih (in, 3H)``, ``gru{l}_w_hh (H, 3H)``, ``gru{l}_b_ih``, ``gru{l}_b_hh`` (gates
r, z, n as in PyTorch), ``head_w (H, n)``, ``head_b``; ``action_low``, ``action_high``.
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
        if self.kind == "mlp":
            self.act = _ACT[str(self.arrays["activation"])]
            n = sum(1 for k in self.arrays if k.startswith("w") and k[1:].isdigit())
            self.layers = [(self.arrays[f"w{i}"], self.arrays[f"b{i}"]) for i in range(n)]
        else:
            n = sum(1 for k in self.arrays if k.endswith("_w_ih"))
            self.gru = [tuple(self.arrays[f"gru{i}_{p}"] for p in ("w_ih", "w_hh", "b_ih", "b_hh")) for i in range(n)]
            self.hidden = self.gru[0][1].shape[0]
        self.h: list[np.ndarray] | None = None

    def reset(self, batch_size: int = 1) -> None:
        """Start new episodes (a GRU's hidden state back to zero)."""
        self.h = None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = obs if obs.dtype == np.float32 else obs.astype(np.float32)
        if self.kind == "mlp":
            for w, b in self.layers[:-1]:
                x = self.act(x @ w + b)
            w, b = self.layers[-1]
            y = x @ w + b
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
