"""`benchmark train`: Lightning fit vs bare PyTorch loop on a tiny dataset (no wall-clock thresholds)."""

from __future__ import annotations

import io
import math

import pytest
import torch
from rich.console import Console

from mpc_clone.workflows.benchmark_train import bench_train


def test_bench_train_reports_both_sides_and_their_ratio(tiny_dataset):
    out = io.StringIO()
    threads_before = torch.get_num_threads()
    r = bench_train(
        str(tiny_dataset), epochs=1, batch_size=32, hidden_dims=[16, 8], console=Console(file=out, width=160)
    )
    assert torch.get_num_threads() == threads_before
    assert r["lightning_ms"] > 0 and r["bare_ms"] > 0
    assert r["ratio"] == pytest.approx(r["lightning_ms"] / r["bare_ms"])
    assert r["lightning_steps_per_s"] > 0 and r["bare_steps_per_s"] > 0
    assert r["samples"] > 0 and r["batches"] == math.ceil(r["samples"] / 32)
    # warm-up epoch + 1 timed epoch on each side
    assert len(r["lightning_epochs_ms"]) == 2 and len(r["bare_epochs_ms"]) == 2
    assert math.isfinite(r["lightning_loss"]) and math.isfinite(r["bare_loss"])
    text = out.getvalue()
    assert "ratio" in text
    assert "Lightning" in text and "bare" in text


def test_bench_train_needs_a_timed_epoch(tiny_dataset):
    with pytest.raises(ValueError, match="epochs"):
        bench_train(str(tiny_dataset), epochs=0, console=Console(file=io.StringIO()))
