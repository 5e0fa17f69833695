"""Tracking metrics of moving tasks in the evaluator (issue 19 part 4), its JSON, CLI and cache keys."""

from __future__ import annotations

import json
import math
from dataclasses import fields, replace

import numpy as np
import pytest

from mpc_clone.core.evaluation import EvalConfig, EvalResult, evaluate, expert_factory, specs_for
from mpc_clone.core.evaluation.cache import expert_cache_key
from mpc_clone.core.evaluation.config import SETTLE_STEPS
from mpc_clone.core.evaluation.results import EpisodeResult
from mpc_clone.core.evaluation.tracking import EPISODE_FIELDS, first_settle
from mpc_clone.core.experts.episode import run_expert_episode
from mpc_clone.core.task import TaskSpec
from mpc_clone.workflows.cli import main

CIRCLE = TaskSpec.parse("circle:radius=0.05")  # lead-in 2.5 s: 50 steps at 20 Hz
STEPS = 80


@pytest.fixture(scope="module")
def circle_run(paper_robot):
    cfg = EvalConfig(episodes=2, steps=STEPS, workers=1, task=CIRCLE, record_trajectories=True)
    return cfg, evaluate(paper_robot, expert_factory(cfg.expert), cfg, latency_decisions=0)


@pytest.fixture(scope="module")
def jump_run(paper_robot):
    cfg = EvalConfig(episodes=2, steps=120, workers=1, task=TaskSpec(kind="jump"), record_trajectories=True)
    return cfg, evaluate(paper_robot, expert_factory(cfg.expert), cfg, latency_decisions=0)


def test_circle_errors_are_to_the_reference_of_each_step_and_match_the_expert_episode(paper_robot, circle_run):
    cfg, res = circle_run
    specs, _ = specs_for(paper_robot, cfg, [0, 1])
    for spec, e in zip(specs, res.episodes, strict=True):
        ref = spec.target.reference
        np.testing.assert_array_equal(e.reference_positions, ref.positions[: STEPS + 1])
        errors = np.linalg.norm(e.ee_pos - ref.positions[: STEPS + 1], axis=1)
        np.testing.assert_allclose(e.errors, errors, rtol=0, atol=1e-15)
        # the same expert run by the data generator's episode loop: the same path
        traj = run_expert_episode(cfg.expert.make_expert(paper_robot), cfg.expert.make_sim(paper_robot),
                                  spec.target.position, spec.q0, spec.qd0, STEPS, ik=spec.target.ik,
                                  reference=ref)  # fmt: skip
        np.testing.assert_allclose(traj.ee_pos, e.ee_pos[:STEPS], atol=1e-12)
        assert e.stop_reason == "" and e.failed is None  # no stall diagnosis on a moving reference


def test_circle_metrics_equal_the_ones_computed_by_hand(circle_run):
    cfg, res = circle_run
    lead = round(CIRCLE.lead_in / cfg.control_period)
    for e in res.episodes:
        err = np.asarray(e.errors)[lead:]
        assert e.transient_steps == lead
        assert e.tracking_rmse_m == pytest.approx(math.sqrt(sum(v * v for v in err) / len(err)), rel=1e-12)
        assert e.tracking_max_error_m == max(err)
        assert math.isfinite(e.tracking_rmse_m) and e.tracking_rmse_m < 0.03  # the expert tracks the circle
        for tol in cfg.tolerances:
            assert e.time_within[str(tol)] == pytest.approx(sum(v < tol for v in err) / len(err))
        assert e.torque_limit_steps == sum(int(s > 0) for s in e.saturated_steps[lead:])
        assert e.segment_starts is None and e.settling_steps is None
    track = res.summary["tracking"]
    assert track["transient_steps"] == lead and track["episodes"] == 2
    assert track["rmse_m"]["mean"] == pytest.approx(np.mean([e.tracking_rmse_m for e in res.episodes]))
    assert track["max_error_m"]["max"] == max(e.tracking_max_error_m for e in res.episodes)
    assert track["torque_limit_steps"] == sum(e.torque_limit_steps for e in res.episodes)
    assert "settle_rate" not in track
    assert res.summary["task"] == CIRCLE.to_dict() and res.summary["task_fingerprint"] == CIRCLE.fingerprint()


def test_the_cost_is_along_the_reference(paper_robot, circle_run):
    cfg, res = circle_run
    cost = cfg.expert.closed_loop_cost(paper_robot)
    specs, _ = specs_for(paper_robot, cfg, [0])
    ref, e = specs[0].target.reference, res.episodes[0]
    total = sum(cost.stage(e.states[t], e.ee_pos[t], e.actions[t], ref.target_at(t)) for t in range(STEPS))
    total += cost.terminal(e.states[STEPS], e.ee_pos[STEPS], ref.target_at(STEPS))
    assert e.cost == pytest.approx(total, rel=1e-12)
    fixed = sum(cost.stage(e.states[t], e.ee_pos[t], e.actions[t], specs[0].target) for t in range(STEPS))
    assert abs(fixed - total) > 1e-3 * total  # not the cost to the first point


def test_first_settle_finds_the_first_run():
    inside = np.array([0, 1, 1, 0] + [1] * SETTLE_STEPS + [0], dtype=bool)
    assert first_settle(inside) == 4
    assert first_settle(inside[:-2]) is None  # the run is cut short
    assert first_settle(np.ones(SETTLE_STEPS, dtype=bool)) == 0


def test_jump_segments_settle_as_counted_by_hand(jump_run):
    cfg, res = jump_run
    jump = round(TaskSpec(kind="jump").jump_at * cfg.steps)
    segments = 0
    settled = dict.fromkeys(map(str, cfg.tolerances), 0)
    for e in res.episodes:
        assert e.segment_starts == [0, jump] and e.transient_steps == 0
        err = np.asarray(e.errors)
        bounds = [(0, jump), (jump, cfg.steps + 1)]
        for tol in cfg.tolerances:
            for k, (a, b) in enumerate(bounds):
                runs = [t for t in range(a, b - SETTLE_STEPS + 1) if all(err[t : t + SETTLE_STEPS] < tol)]
                assert e.settling_steps[str(tol)][k] == (runs[0] - a if runs else None)
                settled[str(tol)] += bool(runs)
        segments += 2
        assert all(s is not None for s in e.settling_steps["0.05"])  # the expert settles after each jump
        assert max(e.errors) > 0.1  # the jump is a surprise: a large error right after it
    track = res.summary["tracking"]
    assert track["segments"] == segments
    assert track["settle_rate"] == {k: v / segments for k, v in settled.items()}
    assert all(0 <= track["settle_lower95"][k] <= track["settle_rate"][k] for k in settled)


def test_reach_has_no_tracking_fields_and_keeps_its_keys(paper_robot):
    cfg = EvalConfig(episodes=2, steps=20, workers=1)
    res = evaluate(paper_robot, expert_factory(cfg.expert), cfg, latency_decisions=0)
    data = json.loads(res.to_json())
    assert data["task"] == {"kind": "reach"} and "tracking" not in data and "task_fingerprint" not in data
    before = {f.name for f in fields(EpisodeResult)} - set(EPISODE_FIELDS) - {
        "reference_positions", "qpos", "states", "ee_pos", "actions", "torques", "saturated_steps", "q_target"
    }  # fmt: skip
    assert set(data["per_episode"][0]) == before
    assert all(getattr(e, f) is None for e in res.episodes for f in EPISODE_FIELDS)
    moving = replace(cfg, task=CIRCLE)
    assert expert_cache_key(paper_robot, moving) != expert_cache_key(paper_robot, cfg)
    assert expert_cache_key(paper_robot, moving) != expert_cache_key(
        paper_robot, replace(moving, task=CIRCLE.with_(radius=0.06))
    )


def test_a_failed_moving_episode_has_infinite_rmse(paper_robot):
    from mpc_clone.core.evaluation.tracking import episode_tracking

    cfg = EvalConfig(episodes=1, steps=60, workers=1, task=CIRCLE)
    ref = specs_for(paper_robot, cfg, [0])[0][0].target.reference
    errors = np.full(61, np.nan)
    errors[:55] = 0.01
    out = episode_tracking(errors, np.zeros(60), ref, (0.02,), failed=True)
    assert out["tracking_rmse_m"] == math.inf and out["tracking_max_error_m"] == math.inf
    assert out["time_within"]["0.02"] == pytest.approx(5 / 11)  # steps 50..54 of 50..60 inside


def test_evaluate_task_cli_writes_tracking_json_and_a_figure(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    out, fig = tmp_path / "circle.json", tmp_path / "circle.png"
    args = ["evaluate", "--policy", "expert", "--episodes", "2", "--steps", "70", "--workers", "1",
            "--latency-decisions", "0", "--task", "circle:radius=0.05", "--out", str(out), "--figure", str(fig),
            "--figure-episodes", "2"]  # fmt: skip
    assert main(args) == 0
    data = json.loads(out.read_text())
    assert data["task"]["kind"] == "circle" and data["tracking"]["transient_steps"] == 50
    assert math.isfinite(data["tracking"]["rmse_m"]["mean"])
    assert data["per_episode"][0]["tracking_rmse_m"] > 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "tracking: task circle" in text and "no stall diagnosis" in text


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--task", "nonsense"], "--task"),
        (["--task", "circle:radius=-1"], "--task"),
        (["--figure", "x.gif"], "--figure"),
        (["--figure-episodes", "0"], "--figure-episodes"),
    ],
)
def test_evaluate_refuses_a_bad_task_or_figure_in_one_line(tmp_path, monkeypatch, capsys, flags, named):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--policy", "expert", "--episodes", "1", *flags]) == 2
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert len(lines) == 1 and named in lines[0] and lines[0].startswith("error")
    assert not any(tmp_path.iterdir())  # nothing left behind


def test_the_callback_metrics_and_the_task_of_a_header(circle_run):
    from mpc_clone.callbacks.closed_loop_eval import eval_metrics
    from mpc_clone.core.dataset import header_task as task_from_header
    from mpc_clone.core.errors import InputError

    _, res = circle_run
    metrics = eval_metrics(res.summary)
    assert metrics["eval/tracking_rmse_m"] == res.summary["tracking"]["rmse_m"]["mean"]
    assert metrics["eval/time_within@0.02"] == res.summary["tracking"]["time_within"]["0.02"]
    assert "eval/settle@0.01" not in metrics
    assert task_from_header({}).is_reach and task_from_header({"task": ""}).is_reach
    assert task_from_header({"task": CIRCLE.to_json()}) == CIRCLE
    with pytest.raises(InputError, match="task"):
        task_from_header({"task": "{not json"})


def test_certify_a_moving_task_labels_the_sampled_state_at_its_own_step(tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "cert.json"
    args = ["certify", "expert", "--task", "circle:radius=0.05", "--episodes", "3", "--steps", "70", "--workers",
            "1", "--no-mlflow", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    cert = json.loads(out.read_text())
    assert cert["task"]["task"] == CIRCLE.to_dict()
    assert cert["evaluation"]["tracking"]["episodes"] == 3
    # the expert labelling its own visited states along the reference: its own actions, to rounding
    errors = [max(row) for row in cert["action_error"]["samples"]["abs_error"]]
    assert len(errors) == 3 and max(errors) < 1e-6
    assert main(["certify", "expert", "--verify", str(out), "--rerun", "2", "--workers", "1"]) == 0


def test_to_json_keeps_tracking_fields_only_for_moving_episodes(circle_run):
    _, res = circle_run
    data = json.loads(EvalResult(res.summary, res.episodes).to_json())
    assert all(k in data["per_episode"][0] for k in ("tracking_rmse_m", "time_within", "transient_steps"))
    assert "reference_positions" not in data["per_episode"][0]
