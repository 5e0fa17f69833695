"""The runtime guard (issue 21, part 4): a policy checked every step, the expert taking over where a
check fails; its fallbacks counted per episode by the evaluator."""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import numpy as np
import pytest

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, ExpertController, evaluate, expert_factory
from mpc_clone.core.evaluation.guard import GuardedController, GuardParams, guarded_factory

CFG = EvalConfig(episodes=3, steps=60)


class Constant:
    """A controller that always asks for the same action (0: hold still under computed torque)."""

    observation = None

    def __init__(self, robot, u):
        self.name, self.u = f"constant {u}", np.asarray(u, dtype=float)

    def reset(self, episodes):
        pass

    def act(self, step):
        return np.tile(self.u, (len(step.sims), 1))


@pytest.mark.parametrize("protocol", ["paper", "random-start"])
def test_a_guarded_expert_never_falls_back_and_is_the_expert(paper_robot, protocol):
    """From random starts the arm often swings round to its target (joint-space progress while its
    Cartesian error grows): that is progress, not a stall."""
    cfg = replace(CFG, protocol=protocol, episodes=4)
    expert = evaluate(paper_robot, expert_factory(cfg.expert), cfg, "expert", latency_decisions=0)
    guarded = evaluate(paper_robot, partial(guarded_factory, expert_factory(cfg.expert), cfg.expert, None), cfg,
                       "guarded", latency_decisions=0)  # fmt: skip
    assert guarded.summary["fallback_steps"] == 0 and guarded.summary["fallback_episodes"] == 0
    assert [e.final_error for e in guarded.episodes] == [e.final_error for e in expert.episodes]


def test_a_policy_that_does_nothing_is_taken_over_after_the_window(paper_robot):
    params = GuardParams(window=5)
    make = partial(guarded_factory, partial(Constant, u=[0.0, 0.0, 0.0]), CFG.expert, params)
    res = evaluate(paper_robot, make, CFG, "guarded", latency_decisions=0)
    # the first 5 steps make no progress (error at the start is the best), then the expert: latched
    assert [e.fallback_steps for e in res.episodes] == [CFG.steps - params.window] * 3
    bare = evaluate(paper_robot, partial(Constant, u=[0.0, 0.0, 0.0]), CFG, "bare", latency_decisions=0)
    assert bare.summary["success_rate"]["0.02"] == 0.0 and res.summary["success_rate"]["0.02"] == 1.0
    assert res.summary["fallback_steps"] == 3 * (CFG.steps - 5) and res.summary["fallback_episodes"] == 3


class ExpertThenAway:
    """The expert for ``after`` steps (it gets close to its target), then a constant push away."""

    observation = None
    name = "expert, then away"

    def __init__(self, robot, after):
        self.inner, self.after = ExpertController(robot), after

    def reset(self, episodes):
        self.inner.reset(episodes)
        self.t = 0

    def act(self, step):
        self.t += 1
        u = self.inner.act(step)
        return u if self.t <= self.after else np.tile([0.0, 30.0, -30.0], (len(u), 1))


def test_a_policy_leaving_its_target_is_taken_over_at_once(paper_robot):
    away, cfg = partial(ExpertThenAway, after=40), replace(CFG, steps=100)
    res = evaluate(paper_robot, partial(guarded_factory, away, cfg.expert, GuardParams(window=200)), cfg,
                   "guarded", latency_decisions=0)  # fmt: skip
    # the stall window cannot fire in 100 steps: the runaway check took over within 5 steps of the switch
    assert all(cfg.steps - 40 - 5 <= e.fallback_steps <= cfg.steps - 40 for e in res.episodes)
    assert res.summary["success_rate"]["0.01"] == 1.0
    bare = evaluate(paper_robot, away, cfg, "bare", latency_decisions=0)
    assert bare.summary["success_rate"]["0.05"] == 0.0


def test_without_latch_the_expert_decides_only_the_failing_steps(paper_robot):
    make = partial(guarded_factory, partial(Constant, u=[0.0] * 3), CFG.expert, GuardParams(window=5, latch=False))
    res = evaluate(paper_robot, make, CFG, "loose", latency_decisions=0)
    # the expert's push starts the arm moving; u = 0 (constant velocity under computed torque) then
    # makes progress, so the policy has the arm back: far fewer expert steps than latched (55)
    assert all(0 < e.fallback_steps < CFG.steps - 5 for e in res.episodes)


def test_the_guard_checks_each_episode_of_a_batch_on_its_own(paper_robot):
    from mpc_clone.core.evaluation import specs_for
    from mpc_clone.core.evaluation.controllers import StepBatch

    specs, _ = specs_for(paper_robot, CFG, range(2))
    guard = GuardedController(Constant(paper_robot, [0.0] * 3), ExpertController(paper_robot), GuardParams(window=2))
    sims = [CFG.expert.make_sim(paper_robot) for _ in specs]
    for sim, s in zip(sims, specs, strict=True):
        sim.reset(s.q0, s.qd0)
    guard.reset(specs)
    ee = np.array([s.ee_pos() for s in sims])
    step = StepBatch(np.array([s.state() for s in sims]), ee, sims, np.array([True, False]))
    for _ in range(3):
        guard.act(step)
    assert guard.fallback_steps.tolist() == [1, 0]  # the third step without progress; inactive: never
    nan = guard.check(step, np.array([[np.nan, 0, 0], [0, 0, 0]]))
    assert nan == [True, False]


def test_bad_guard_settings_are_one_error():
    with pytest.raises(InputError, match="guard checks must be among progress,feasible"):
        GuardParams(checks=("oracle",))
    with pytest.raises(InputError, match="window >= 1"):
        GuardParams(window=0)


# ---------------------------------------------------------------------- through the commands
def test_evaluate_and_certify_with_the_guard(fitted_checkpoint, tmp_path, capsys):
    import json

    from mpc_clone.workflows.cli import main

    ckpt = fitted_checkpoint("mlp_small", "joint_error").last
    out = tmp_path / "e.json"
    argv = ["evaluate", "--policy", ckpt, "--episodes", "2", "--steps", "40", "--workers", "1", "--guard", "default"]
    assert main([*argv, "--latency-decisions", "0", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["controller"].startswith("guarded(") and "fallback_steps" in summary
    assert sum(e["fallback_steps"] for e in summary["per_episode"]) == summary["fallback_steps"]
    assert "the expert decided" in capsys.readouterr().out
    # a moving task is not guarded: one line before any episode
    assert main([*argv, "--task", "circle", "--latency-decisions", "0"]) == 2
    assert "--guard checks progress to one target; the task circle moves" in capsys.readouterr().out
    cert = tmp_path / "c.json"
    tiny = ["--fail-rate", "0.5", "--confidence", "0.75", "--steps", "40", "--workers", "1"]
    assert main(["certify", ckpt, *tiny, "--guard", "progress", "--out", str(cert)]) == 0
    record = json.loads(cert.read_text())
    assert record["task"]["guard"] == "progress" and "fallback_steps" in record["evaluation"]
    assert main(["certify", "--verify", str(cert), ckpt, "--workers", "1", "--rerun", "2"]) == 0
    # the fallback expert is part of the certificate's task, and a rerun uses it again
    cert2 = tmp_path / "c2.json"
    argv = ["certify", ckpt, *tiny, "--guard", "progress", "--guard-expert-option", "offset_free=true"]
    assert main([*argv, "--out", str(cert2)]) == 0
    record = json.loads(cert2.read_text())
    assert record["task"]["guard_expert_option"] == ["offset_free=true"]
    assert "fallback linear MPC (fast, offset-free)" in record["policy"]["name"]
    assert main(["certify", "--verify", str(cert2), ckpt, "--workers", "1", "--rerun", "2"]) == 0


def test_the_fallback_expert_can_be_another_than_the_policys(fitted_checkpoint, tmp_path, paper_robot):
    """--guard-expert-option: a policy taken over on a plant it never saw is handed to an expert made
    for it (here the offset-free one, which holds a payload the plain expert does not); a guard over a
    policy that does nothing hands every episode to that expert and gets exactly its result."""
    import json

    from mpc_clone.core.perturbation import parse_perturbation
    from mpc_clone.workflows.cli import main

    ckpt = fitted_checkpoint("mlp_small", "joint_error").last
    out = tmp_path / "e.json"
    argv = ["evaluate", "--policy", ckpt, "--episodes", "2", "--steps", "40", "--workers", "1", "--guard", "default",
            "--guard-expert-option", "offset_free=true", "--latency-decisions", "0", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "fallback linear MPC (fast, offset-free)" in json.loads(out.read_text())["controller"]
    # the same fallback under the guard, on the core API: a do-nothing policy is the fallback's result
    cfg = replace(CFG, episodes=2, steps=80, perturbation=parse_perturbation("payload_rel=0.2"))
    offset_free = replace(cfg.expert, offset_free=True)
    make = partial(guarded_factory, partial(Constant, u=[0.0, 0.0, 0.0]), offset_free, GuardParams(window=1))
    guarded = evaluate(paper_robot, make, cfg, "guarded", latency_decisions=0)
    alone = evaluate(paper_robot, expert_factory(offset_free), cfg, "offset-free", latency_decisions=0)
    plain = evaluate(paper_robot, expert_factory(cfg.expert), cfg, "plain", latency_decisions=0)
    assert guarded.summary["success_rate"]["0.01"] == alone.summary["success_rate"]["0.01"] == 1.0
    assert plain.summary["mean_final_error_m"] > 5 * alone.summary["mean_final_error_m"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["evaluate", "--policy", "expert", "--guard", "default"], "--policy expert has nothing to guard"),
        (["evaluate", "--policy", "expert", "--guard", "oracle"], "--guard: guard checks must be among"),
        (["certify", "expert", "--guard", "oracle"], "--guard: guard checks must be among"),
        (["evaluate", "--policy", "expert", "--guard-expert-option", "offset_free=true"], "it needs --guard"),
        (["certify", "expert", "--guard-expert-option", "offset_free=true"], "it needs --guard"),
        (["certify", "expert", "--guard", "progress", "--task", "circle"], "a moving task (--task) is not guarded"),
    ],
)
def test_bad_guard_flags_are_one_line(argv, message, tmp_path, capsys):
    from mpc_clone.workflows.cli import main

    assert main(argv) == 2
    text = capsys.readouterr().out
    assert message in text and len(text.strip().splitlines()) <= 3
