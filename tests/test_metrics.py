"""Offline metrics: DirectionAccuracy against hand-computed and numpy values; the collection vs numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpc_clone.lightning_modules.metrics import DirectionAccuracy, make_metrics


def test_direction_accuracy_hand_computed_with_zero_targets():
    preds = torch.tensor([[1.0, -2.0, 0.0], [0.5, 0.1, -3.0], [0.0, 4.0, 2.0]])
    target = torch.tensor([[2.0, -1.0, 0.0], [-1.0, 0.0, -0.5], [1.0, 3.0, -2.0]])
    # counted (target != 0): (1,2) hit, (-2,-1) hit, (0.5,-1) miss, (-3,-0.5) hit,
    # (0,1) miss (zero prediction is wrong), (4,3) hit, (2,-2) miss  -> 4 / 7
    metric = DirectionAccuracy()
    metric.update(preds, target)
    assert metric.compute().item() == pytest.approx(4 / 7)


def test_direction_accuracy_accumulates_and_resets():
    metric = DirectionAccuracy()
    metric.update(torch.tensor([1.0, 1.0]), torch.tensor([1.0, -1.0]))  # 1 / 2
    metric.update(torch.tensor([1.0, -1.0, 3.0]), torch.tensor([1.0, -1.0, 0.0]))  # 2 / 2 (one excluded)
    assert metric.compute().item() == pytest.approx(3 / 4)
    metric.reset()
    metric.update(torch.tensor([-1.0]), torch.tensor([1.0]))
    assert metric.compute().item() == 0.0


def test_direction_accuracy_no_countable_element_returns_zero_division():
    metric = DirectionAccuracy()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert metric.compute().item() == 0.0  # no update at all
    metric.update(torch.tensor([1.0, -1.0]), torch.zeros(2))
    assert metric.compute().item() == 0.0
    nan_metric = DirectionAccuracy(zero_division=float("nan"))
    nan_metric.update(torch.tensor([1.0]), torch.tensor([0.0]))
    assert math.isnan(nan_metric.compute().item())


def test_direction_accuracy_matches_numpy_on_random_data():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3)).astype(np.float32)
    t = (p + rng.normal(scale=1.0, size=p.shape)).astype(np.float32)
    t[rng.random(size=t.shape) < 0.1] = 0.0  # some exact zeros
    valid = t != 0
    expected = np.mean((np.sign(p) == np.sign(t))[valid])
    metric = DirectionAccuracy()
    for chunk in np.array_split(np.arange(500), 4):
        metric.update(torch.from_numpy(p[chunk]), torch.from_numpy(t[chunk]))
    assert metric.compute().item() == pytest.approx(expected, abs=1e-6)
    assert 0.5 < expected < 1.0  # the data is informative, not trivially 0 or 1


def _ev(y, yhat):
    return 1.0 - np.var(y - yhat, axis=0) / np.var(y, axis=0)


def test_collection_keys_are_prefixed_and_scalar():
    coll = make_metrics(act_dim=3, prefix="val/")
    expected = {"val/mse", "val/rmse", "val/mae", "val/explained_variance", "val/direction_accuracy"}
    expected |= {f"val/{k}_joint{j}" for k in ("mse", "ev") for j in range(3)}
    coll.update(torch.randn(8, 3), torch.randn(8, 3))
    out = coll.compute()
    assert set(out) == expected
    assert all(v.dim() == 0 for v in out.values())


def test_collection_matches_numpy_over_several_batches():
    rng = np.random.default_rng(1)
    scale = np.array([0.5, 3.0, 1.0], dtype=np.float32)  # joints on different scales
    y = (rng.normal(size=(300, 3)) * scale).astype(np.float32)
    yhat = (y + rng.normal(scale=0.3, size=y.shape)).astype(np.float32)
    coll = make_metrics(act_dim=3, prefix="test/")
    for chunk in np.array_split(np.arange(300), 3):
        coll.update(torch.from_numpy(yhat[chunk]), torch.from_numpy(y[chunk]))
    out = {k: v.item() for k, v in coll.compute().items()}

    err = yhat - y
    assert out["test/mse"] == pytest.approx(np.mean(err**2), rel=1e-5)
    assert out["test/rmse"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-5)
    assert out["test/mae"] == pytest.approx(np.mean(np.abs(err)), rel=1e-5)
    ev = _ev(y.astype(np.float64), yhat.astype(np.float64))
    assert out["test/explained_variance"] == pytest.approx(ev.mean(), rel=1e-4)
    for j in range(3):
        assert out[f"test/mse_joint{j}"] == pytest.approx(np.mean(err[:, j] ** 2), rel=1e-5)
        assert out[f"test/ev_joint{j}"] == pytest.approx(ev[j], rel=1e-4)
    # the per-joint values really differ (the joints are on different scales), so columns are not mixed up
    assert out["test/ev_joint0"] < out["test/ev_joint1"]


def test_per_joint_metrics_not_merged_when_columns_coincide():
    coll = make_metrics(act_dim=2, prefix="")
    preds = torch.tensor([[1.0, 1.0], [2.0, 2.0]])
    target = torch.zeros(2, 2)
    coll.update(preds, target)  # identical columns on the first update
    coll.update(torch.tensor([[0.0, 3.0]]), torch.zeros(1, 2))
    out = coll.compute()
    assert out["mse_joint0"].item() == pytest.approx((1 + 4 + 0) / 3)
    assert out["mse_joint1"].item() == pytest.approx((1 + 4 + 9) / 3)


def test_the_epoch_accumulator_gives_the_values_of_a_per_step_update():
    """Rows held and given to the collection in chunks (and at the epoch's end) give every metric the
    value that updating the collection every step gives; the loss is the row-weighted mean."""
    from mpc_clone.lightning_modules.metrics import EpochAccumulator

    rng = np.random.default_rng(2)
    sizes = [64, 64, 17, 64, 40]  # a last short batch, as a real epoch has
    steps = [
        (torch.from_numpy(rng.normal(size=(k, 3)).astype(np.float32)), rng.normal(size=(k, 3)).astype(np.float32))
        for k in sizes
    ]
    per_step, chunked = make_metrics(3, "train/"), make_metrics(3, "train/")
    acc = EpochAccumulator(chunk_rows=100)  # flushes mid-epoch (after 128 and 209+ rows) and at the end
    losses = []
    for preds, t in steps:
        target = torch.from_numpy(t)
        per_step.update(preds, target)
        loss = torch.mean((preds - target) ** 2)
        losses.append((loss.item(), len(preds)))
        acc.add(loss, preds, target, chunked)
    assert acc.rows == sum(sizes)
    acc.flush(chunked)
    expected, got = per_step.compute(), chunked.compute()
    assert set(got) == set(expected)
    for key in expected:
        assert got[key].item() == pytest.approx(expected[key].item(), rel=1e-5, abs=1e-7), key
    weighted = sum(v * k for v, k in losses) / sum(sizes)
    assert acc.loss_mean().item() == pytest.approx(weighted, rel=1e-6)
    acc.reset()
    assert acc.loss_mean() is None and acc.rows == 0
    acc.flush(chunked)  # nothing held: no update
    assert chunked.compute()["train/mse"].item() == pytest.approx(expected["train/mse"].item(), rel=1e-5)
