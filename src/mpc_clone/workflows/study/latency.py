"""Fig. 9: per-decision latency *distributions*, measured by ``benchmark latency`` itself (one
process, one thread, batch 1, blocks rotated over the states of real expert episodes of the
validation seed), keeping every sample instead of only the percentiles."""

from __future__ import annotations

from typing import Any

from mpc_clone.workflows.benchmark.latency import bench_latency


def latency_samples(checkpoint: str, decisions: int = 5000, warmup: int = 300) -> dict[str, Any]:
    """Raw decision times (µs) of the paper's MPC, our fast MPC (the expert's solve) and the
    checkpoint as eager PyTorch and exported (TorchScript, ONNX Runtime, NumPy)."""
    result = bench_latency(checkpoint, decisions=decisions, warmup=warmup, samples=True)
    return result | {"checkpoint": checkpoint}
