"""`benchmark train`: Lightning fit vs bare PyTorch loop on a tiny dataset (no wall-clock thresholds)."""

from __future__ import annotations

import io
import math
import statistics

import pytest
import torch
from rich.console import Console

from mpc_clone.workflows.benchmark.train import bench_train


def test_bench_train_reports_both_sides_and_their_ratio(tiny_dataset):
    out = io.StringIO()
    threads_before = torch.get_num_threads()
    r = bench_train(
        str(tiny_dataset), epochs=2, batch_size=32, hidden_dims=[16, 8], console=Console(file=out, width=160)
    )
    assert torch.get_num_threads() == threads_before
    # warm-up epoch + 2 timed epochs on each side; the figures are medians of the timed ones only
    assert len(r["lightning_epochs_ms"]) == 3 and len(r["bare_epochs_ms"]) == 3
    assert r["lightning_ms"] == pytest.approx(statistics.median(r["lightning_epochs_ms"][1:]))
    assert r["bare_ms"] == pytest.approx(statistics.median(r["bare_epochs_ms"][1:]))
    assert r["lightning_ms"] > 0 and r["bare_ms"] > 0 and r["ratio"] > 0
    pairs = [a / b for a, b in zip(r["lightning_epochs_ms"][1:], r["bare_epochs_ms"][1:], strict=True)]
    assert r["paired_ratio"] == pytest.approx(statistics.median(pairs))
    assert r["samples"] == 16 * 30 and r["batches"] == math.ceil(r["samples"] / 32)  # the training split
    assert r["lightning_steps_per_s"] == pytest.approx(r["batches"] / r["lightning_ms"] * 1e3)
    # equal work: same data, initial weights and optimiser give the same loss after the same epochs
    # (a bare loop that skipped the noise, the normalisation or the optimiser step would not)
    assert r["bare_loss"] == pytest.approx(r["lightning_loss"], rel=0.05)
    text = out.getvalue()
    assert "ratio" in text
    assert "Lightning" in text and "bare" in text


def test_bench_train_needs_a_timed_epoch_and_a_batch(tiny_dataset):
    from mpc_clone.core.errors import InputError

    with pytest.raises(InputError, match="--epochs must be >= 1"):
        bench_train(str(tiny_dataset), epochs=0, console=Console(file=io.StringIO()))
    with pytest.raises(InputError, match="--batch-size must be >= 1"):
        bench_train(str(tiny_dataset), batch_size=0, console=Console(file=io.StringIO()))


def test_the_bare_loop_trains_without_metrics(tiny_dataset):
    """The reference side does the arithmetic of training only: no metric is ever updated."""
    from mpc_clone.datamodules import MPCDataModule
    from mpc_clone.workflows.benchmark.train import BareLoop, make_policy

    dm = MPCDataModule(str(tiny_dataset), batch_size=32)
    dm.setup("fit")
    model = make_policy(dm, [16, 8], seed=0)
    before = [p.detach().clone() for p in model.parameters()]
    loop = BareLoop(dm, model, 32)
    assert loop.epoch() > 0 and math.isfinite(loop.loss)
    assert all(m.update_count == 0 for m in model.train_metrics.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))  # it did train
