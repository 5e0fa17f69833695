"""Table I baselines: split by episode, the project's metrics, a regressor as an evaluator policy."""

from __future__ import annotations

import pickle
from functools import partial

import numpy as np

from mpc_clone.core.evaluation import EvalConfig, evaluate
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.robot import Robot
from mpc_clone.workflows.study.baselines import SklearnPolicy, flat_split, make_model, offline_metrics, policy_factory
from mpc_clone.workflows.study.report.stats import stat


def test_regressor_policy_through_the_evaluator(tiny_dataset):
    train, test, dm = flat_split(str(tiny_dataset))
    # split by episode: the DataModule's held-out episodes, none of whose rows is in training
    assert len(train["obs"]) + len(test["obs"]) < 20 * 30 and dm.splits is not None
    assert not set(dm.splits["train"]) & set(dm.splits["test"])
    model = make_model("ridge", 0).fit(train["obs"], train["act"])
    metrics = offline_metrics(model.predict(test["obs"]), test["act"])
    mse = float(np.mean((model.predict(test["obs"]) - test["act"]) ** 2))
    assert abs(metrics["test/mse"] - mse) < 1e-4 * max(1.0, mse)
    assert {"test/mae", "test/explained_variance", "test/direction_accuracy", "test/mse_joint2"} <= set(metrics)
    policy = SklearnPolicy(model, "cartesian", dm.obs_dim, "ridge", (train["act"].min(0), train["act"].max(0)))
    restored = pickle.loads(pickle.dumps(policy))  # workers > 1 need it
    obs = test["obs"][:4].astype(np.float64)
    np.testing.assert_allclose(restored(obs), policy(obs))
    cfg = EvalConfig(episodes=2, steps=10, expert=ExpertSpec.from_header(dm.header), workers=1)
    res = evaluate(
        Robot.from_header(dm.header), partial(policy_factory, policy), cfg, name="ridge", latency_decisions=0
    )
    assert res.summary["controller"] == "ridge" and res.summary["episodes"] == 2
    assert set(res.summary["paper_success_rate"]) == {"0.02", "0.03", "0.05"}  # the evaluator's own


def test_statistics():
    # (the paper's success definition moved into the evaluator's summary: tests/test_evaluation.py)
    s = stat([1.0, 2.0, 3.0])
    assert s.mean == 2.0 and abs(s.std - 1.0) < 1e-12 and abs(s.ci95 - 4.302652729911275 / 3**0.5) < 1e-9
    assert stat([]).n == 0 and stat([5.0]).ci95 == 0.0
