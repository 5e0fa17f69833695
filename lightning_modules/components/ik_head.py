"""A learned inverse kinematics: a gate picks one of K branch heads, each a smooth regression.

The IK the expert uses (DLS from a canonical start, with restarts) is a function of the target,
but not a continuous one: where it switches between solution branches (on the paper's arm, the
plane x = 0, where it flips from the forward to the backward shoulder branch), a single
regression averages the two branches and lands far from both. So the branches are found in the
data (:func:`discover_branches`: connected components of the targets' nearest-neighbour graph,
cut where the IK solution jumps), a classifier on the target picks the branch, and each branch
has its own head, trained on that branch's targets only. Joints whose range covers the whole
circle are learned as (sin, cos) pairs, so the atan2 wrap is no discontinuity either.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from .mlp import MLP

WRAP_SPAN = 2 * math.pi - 0.05  # a joint whose range is at least this is learned as (sin, cos)


def wrap_joints(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    return (np.asarray(upper) - np.asarray(lower)) >= WRAP_SPAN


def encode(q: np.ndarray, wrap: np.ndarray) -> np.ndarray:
    """Joint angles ``(N, n)`` to the learned form: (sin, cos) of wrap joints, the angle otherwise."""
    parts = [np.stack([np.sin(q[:, j]), np.cos(q[:, j])], 1) if w else q[:, j : j + 1] for j, w in enumerate(wrap)]
    return np.concatenate(parts, 1)


def discover_branches(
    targets: np.ndarray, q: np.ndarray, neighbours: int = 8, jump: float = 1.0, min_fraction: float = 0.01
) -> np.ndarray:
    """Branch label per sample: connected components of the k-nearest-neighbour graph of the
    targets, keeping an edge only when the two IK solutions differ by less than ``jump`` rad in
    every joint (wrapped). Components smaller than ``min_fraction`` of the samples join the branch
    most of their neighbours belong to. Labels are numbered by size, largest first."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(targets)
    _, idx = cKDTree(targets).query(targets, k=min(neighbours + 1, n))
    i = np.repeat(np.arange(n), idx.shape[1] - 1)
    j = idx[:, 1:].ravel()
    d = q[i] - q[j]
    dq = np.abs(np.arctan2(np.sin(d), np.cos(d))).max(1)
    keep = dq < jump
    graph = coo_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    big = sizes >= max(1, int(min_fraction * n))
    if not big.any():
        return np.zeros(n, dtype=np.int64)
    for _ in range(3):  # small islands take their neighbours' (large) branch
        small = ~big[labels]
        if not small.any():
            break
        votes = labels[idx[small, 1:]]
        labels[small] = [
            np.bincount(v[big[v]]).argmax() if big[v].any() else lab
            for v, lab in zip(votes, labels[small], strict=True)
        ]
    order = {old: new for new, old in enumerate(np.argsort(-np.bincount(labels, minlength=len(sizes))))}
    return np.array([order[v] for v in labels], dtype=np.int64)


class BranchIK(nn.Module):
    """``p_des (B, 3) -> q (B, n)``: gate logits pick a head; the head's (sin, cos)/angle output is
    decoded and clamped to the joint limits. Normalisation statistics are buffers.

    Args:
        n_joints: joints of the arm.
        lower: lower joint limits.
        upper: upper joint limits.
        branches: number of branch heads K.
        hidden: hidden widths of each head.
        gate_hidden: hidden widths of the gate.
        activation: hidden activation.
    """

    def __init__(
        self,
        n_joints: int,
        lower: list[float],
        upper: list[float],
        branches: int = 1,
        hidden: list[int] = [256, 256, 256],  # noqa: B006
        gate_hidden: list[int] = [64, 64],  # noqa: B006
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.n_joints, self.branches = int(n_joints), int(branches)
        self.lower_list, self.upper_list = [float(v) for v in lower], [float(v) for v in upper]
        self.hidden, self.gate_hidden, self.activation = list(hidden), list(gate_hidden), activation
        wrap = wrap_joints(np.array(lower), np.array(upper))
        self.register_buffer("wrap", torch.as_tensor(wrap))
        self.enc_dim = int(n_joints + wrap.sum())
        self.heads = nn.ModuleList(MLP(3, self.enc_dim, self.hidden, activation=activation) for _ in range(branches))
        self.gate = MLP(3, max(branches, 1), self.gate_hidden, activation=activation)
        self.register_buffer("p_mean", torch.zeros(3))
        self.register_buffer("p_std", torch.ones(3))
        self.register_buffer("y_mean", torch.zeros(branches, self.enc_dim))
        self.register_buffer("y_std", torch.ones(branches, self.enc_dim))
        self.register_buffer("lower", torch.tensor(self.lower_list))
        self.register_buffer("upper", torch.tensor(self.upper_list))
        # column of each joint's first encoded value (sin for wrap joints)
        cols, c = [], 0
        for w in wrap:
            cols.append(c)
            c += 2 if w else 1
        self.cols = cols

    def raw_heads(self, p: Tensor) -> Tensor:
        """Normalised outputs of every head, ``(B, K, e)``."""
        x = (p - self.p_mean) / self.p_std
        return torch.stack([h(x) for h in self.heads], 1)

    def gate_logits(self, p: Tensor) -> Tensor:
        return self.gate((p - self.p_mean) / self.p_std)

    def decode(self, y: Tensor) -> Tensor:
        out = []
        for j, c in enumerate(self.cols):
            out.append(torch.atan2(y[:, c], y[:, c + 1]) if bool(self.wrap[j]) else y[:, c])
        q = torch.stack(out, 1)
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    def forward(self, p: Tensor) -> Tensor:
        heads = self.raw_heads(p) * self.y_std + self.y_mean  # (B, K, e)
        k = self.gate_logits(p).argmax(1)
        y = heads[torch.arange(len(p)), k]
        return self.decode(y)


def fit_branch_ik(
    targets: np.ndarray,
    q: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    epochs: int = 60,
    batch_size: int = 128,
    lr: float = 1e-3,
    hidden: list[int] = [256, 256, 256],  # noqa: B006
    seed: int = 0,
    log=None,
    fk: nn.Module | None = None,
    fk_weight: float = 1.0,
    fk_scale: float = 0.01,
) -> tuple[BranchIK, dict]:
    """Train a :class:`BranchIK` on IK solutions (AdamW, cosine decay to the end): the gate on
    every target, each head on its branch's targets. Returns the net and training facts.

    With ``fk`` (the arm's differentiable forward kinematics, :class:`~.fk.ChainFK`), each head
    also learns where its answer puts the hand: ``fk_weight * |fk(q_hat) - p|^2 / fk_scale^2``
    beside the distance to the expert's IK in joint space (on an arm whose solutions form a
    continuum, a few hundredths of a radian per joint are a centimetre at the hand)."""
    torch.manual_seed(seed)
    labels = discover_branches(targets, q)
    k = int(labels.max()) + 1
    net = BranchIK(q.shape[1], list(lower), list(upper), branches=k, hidden=hidden)
    wrap = wrap_joints(lower, upper)
    y = encode(q, wrap)
    p_t, y_t = torch.as_tensor(targets, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    lab_t = torch.as_tensor(labels)
    with torch.no_grad():
        net.p_mean.copy_(p_t.mean(0))
        net.p_std.copy_(p_t.std(0).clamp_min(1e-3))  # a planar arm's constant height: no blow-up
        for b in range(k):
            yb = y_t[lab_t == b]
            net.y_mean[b] = yb.mean(0)
            net.y_std[b] = yb.std(0).clamp_min(1e-3) if len(yb) > 1 else 1.0
    params = list(net.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    steps = epochs * math.ceil(len(p_t) / batch_size)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0))))
    gen = torch.Generator().manual_seed(seed)
    for epoch in range(epochs):
        perm = torch.randperm(len(p_t), generator=gen)
        total = 0.0
        for start in range(0, len(p_t), batch_size):
            rows = perm[start : start + batch_size]
            p, target, lab = p_t[rows], y_t[rows], lab_t[rows]
            heads = net.raw_heads(p)  # (B, K, e)
            own = heads[torch.arange(len(rows)), lab]
            loss = ((own - (target - net.y_mean[lab]) / net.y_std[lab]) ** 2).mean()
            if fk is not None:
                q_hat = net.decode(own * net.y_std[lab] + net.y_mean[lab])
                loss = loss + fk_weight * (((fk(q_hat) - p) / fk_scale) ** 2).sum(1).mean()
            if k > 1:
                loss = loss + nn.functional.cross_entropy(net.gate_logits(p), lab)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(rows)
        if log is not None:
            log(epoch, total / len(p_t))
    net.eval()
    facts = {"branches": k, "branch_sizes": np.bincount(labels).tolist(), "samples": len(targets)}
    return net, facts | ({"fk_weight": fk_weight, "fk_scale_m": fk_scale} if fk is not None else {})
