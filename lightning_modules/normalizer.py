"""Affine normaliser whose statistics live in buffers (so they travel inside checkpoints)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class Normalizer(nn.Module):
    """``normalize(x) = (x - mean) / std`` and its inverse, with ``mean``/``std`` as buffers.

    Starts as the identity (mean 0, std 1). ``std`` is clamped to at least ``eps`` so constant
    features (zero variance in the training split, e.g. the height of a planar arm's target) do
    not blow up: 1e-3 is far below every real feature's spread (angles, velocities, metres) and
    keeps the normalisation foldable into float32 weights (exported policies) without
    cancellation.

    Args:
        dim: Size of the last axis of the tensors to normalise.
        eps: Lower bound applied to ``std``.
    """

    def __init__(self, dim: int, eps: float = 1e-3) -> None:
        super().__init__()
        self.dim = dim
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def set_stats(self, mean: Tensor, std: Tensor) -> None:
        """Copy statistics into the buffers (any float dtype / array-like accepted).

        Args:
            mean: Per-feature mean, shape ``[dim]``.
            std: Per-feature standard deviation, shape ``[dim]``; clamped to ``>= eps``.
        """
        mean = torch.as_tensor(mean).reshape(-1)
        std = torch.as_tensor(std).reshape(-1)
        if mean.numel() != self.dim or std.numel() != self.dim:
            raise ValueError(f"normalizer of dim {self.dim} got mean of {mean.numel()} and std of {std.numel()} values")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise ValueError("normalization statistics must be finite")
        self.mean.copy_(mean.to(self.mean))
        self.std.copy_(std.to(self.std).clamp_min(self.eps))

    def normalize(self, x: Tensor) -> Tensor:
        """Map raw values ``[..., dim]`` to normalised ones."""
        return (x - self.mean) / self.std

    def denormalize(self, y: Tensor) -> Tensor:
        """Map normalised values ``[..., dim]`` back to raw units."""
        return y * self.std + self.mean

    def extra_repr(self) -> str:
        return f"dim={self.dim}, eps={self.eps}"
