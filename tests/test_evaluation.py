"""The shared closed-loop evaluator: batching, workers, observations, failures, JSON, cache, CLI."""

import json
from dataclasses import replace
from functools import partial

import numpy as np
import pytest

from mpc_clone.core.episodes import DATA_STREAM, EVAL_STREAM, make_episode
from mpc_clone.core.evaluation import (
    EvalConfig,
    ExpertController,
    MixtureController,
    PolicyController,
    as_controller,
    cost_ratio,
    evaluate,
    evaluate_expert_cached,
    expert_cache_key,
    expert_factory,
    specs_for,
    wilson_lower,
)
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.observation import build_observations
from mpc_clone.core.targets import make_sampler
from mpc_clone.workflows.cli import main


class JointPD:
    """A policy in joint_target mode: u = kp (q_des - q) - kd qd (an acceleration: computed torque)."""

    observation = "joint_target"
    window = 1

    def __init__(self, robot=None, kp=30.0, kd=10.0):
        self.kp, self.kd = kp, kd
        self.resets: list[int] = []

    def reset(self, batch_size):
        self.resets.append(batch_size)

    def __call__(self, obs):
        n = obs.shape[1] // 3
        q, qd, q_des = obs[:, :n], obs[:, n : 2 * n], obs[:, 2 * n :]
        return self.kp * (q_des - q) - self.kd * qd


class HalfNaN(JointPD):
    def __call__(self, obs):
        out = super().__call__(obs)
        out[::2] = np.nan
        return out


class Shaky(JointPD):
    """JointPD plus a command alternating +-A every control step: a limit cycle at rest."""

    A = 0.5

    def __init__(self, robot=None):
        super().__init__(robot)
        self.calls = 0

    def __call__(self, obs):
        self.calls += 1
        return super().__call__(obs) + self.A * (-1.0) ** self.calls


class WindowProbe:
    """Records what a window policy is given."""

    observation = "cartesian"
    window = 3

    def __init__(self):
        self.seen = []

    def __call__(self, obs):
        self.seen.append(obs.copy())
        return np.zeros((len(obs), 3))


def test_same_seed_same_episodes_and_eval_stream_differs_from_data(paper_robot):
    cfg = EvalConfig(episodes=4, seed=3)
    a, _ = specs_for(paper_robot, cfg, range(4))
    b, _ = specs_for(paper_robot, cfg, range(4))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.target.position, y.target.position)
    sampler = make_sampler("auto", IKSolver(paper_robot))
    data = make_episode(paper_robot, sampler, 3, 0, stream=DATA_STREAM)
    ev = make_episode(paper_robot, sampler, 3, 0, stream=EVAL_STREAM)
    assert not np.array_equal(data.target.position, ev.target.position)
    other, _ = specs_for(paper_robot, EvalConfig(episodes=1, seed=4), range(1))
    assert not np.array_equal(other[0].target.position, a[0].target.position)


def test_a_plain_policy_reaches_and_batching_changes_nothing(paper_robot):
    one = evaluate(paper_robot, JointPD, EvalConfig(episodes=6, steps=60, batch_per_worker=1), latency_decisions=0)
    many = evaluate(paper_robot, JointPD, EvalConfig(episodes=6, steps=60, batch_per_worker=6), latency_decisions=0)
    assert one.summary["success_rate"]["0.02"] == 1.0
    for a, b in zip(one.episodes, many.episodes, strict=True):
        np.testing.assert_allclose(a.errors, b.errors, rtol=0, atol=1e-12)


def test_chatter_measures_a_command_that_alternates_at_rest(paper_robot, tmp_path):
    cfg = EvalConfig(episodes=3, steps=80)
    calm = evaluate(paper_robot, JointPD, cfg, latency_decisions=0)
    shaky = evaluate(paper_robot, Shaky, cfg, latency_decisions=0)
    assert calm.summary["success_rate"]["0.02"] == shaky.summary["success_rate"]["0.02"] == 1.0  # tiers do not see it
    assert calm.summary["chatter"]["max"] < 0.05 * Shaky.A
    # the largest joint's std over the last 30 steps: the alternation's amplitude, and the PD's answer to it
    assert Shaky.A < shaky.summary["chatter"]["median"] < 2 * Shaky.A
    assert shaky.summary["chatter"]["steps"] == 30 and shaky.summary["chatter"]["episodes"] == 3
    per = json.loads(shaky.to_json())["per_episode"]
    assert [e["chatter"] for e in per] == [e.chatter for e in shaky.episodes]
    nan = evaluate(paper_robot, HalfNaN, EvalConfig(episodes=2, steps=40, batch_per_worker=1), latency_decisions=0)
    assert nan.episodes[0].chatter != nan.episodes[0].chatter  # a failed episode measures none (NaN)


def test_workers_give_the_same_result(two_link_robot):
    cfg = EvalConfig(episodes=4, steps=40, batch_per_worker=2)
    a = evaluate(two_link_robot, JointPD, cfg, latency_decisions=0)
    b = evaluate(two_link_robot, JointPD, replace(cfg, workers=2), latency_decisions=0)
    assert [e.final_error for e in a.episodes] == [e.final_error for e in b.episodes]
    assert a.summary["success_rate"]["0.02"] == 1.0  # the evaluator drives a 2-link arm too


def test_expert_reaches_on_the_two_link_arm(two_link_robot):
    res = evaluate(two_link_robot, ExpertController, EvalConfig(episodes=3, steps=80), "expert", latency_decisions=0)
    assert res.summary["success_rate"]["0.02"] == 1.0
    ratio = cost_ratio(res.episodes, json.loads(res.to_json()))
    assert ratio == {"median": 1.0, "p95": 1.0, "episodes": 3}  # the expert against itself


def test_a_worse_controller_costs_more_than_the_expert(paper_robot, tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path))
    cfg = EvalConfig(episodes=3, steps=60)
    expert = evaluate_expert_cached(paper_robot, cfg)
    slow = evaluate(paper_robot, lambda _r: JointPD(kp=2.0, kd=3.0), cfg, latency_decisions=0)
    ratio = cost_ratio(slow.episodes, expert)
    assert ratio["median"] > 1.1  # a sluggish PD stays far from the target longer than the MPC
    assert all(np.isfinite(e.cost) and e.cost > 0 for e in slow.episodes)


def test_evaluate_with_expert_is_the_manual_sequence(paper_robot, tmp_path, monkeypatch):
    from mpc_clone.core.evaluation import evaluate_with_expert

    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path))
    cfg = EvalConfig(episodes=3, steps=30)
    factory = partial(JointPD, kp=2.0, kd=3.0)
    res, expert = evaluate_with_expert(paper_robot, factory, cfg, "pd", latency_decisions=20)
    # what the callers did by hand: evaluate, the expert on the same episodes (cached), the ratio
    manual = evaluate(paper_robot, factory, cfg, "pd", latency_decisions=0)
    reference = evaluate_expert_cached(paper_robot, cfg)
    assert res.summary["cost_ratio"] == cost_ratio(manual.episodes, reference)
    assert res.summary["cost_ratio"]["episodes"] == 3 and res.summary["cost_ratio"]["median"] > 1.0
    assert [e.final_error for e in res.episodes] == [e.final_error for e in manual.episodes]
    # the expert's JSON is the cached one, with its latency measured now beside the controller's
    assert {k: v for k, v in expert.items() if k not in ("latency_us", "cpu_percent")} == {
        k: v for k, v in reference.items() if k not in ("latency_us", "cpu_percent")
    }
    assert set(expert["latency_us"]) == set(res.summary["latency_us"]) == {"p50", "p95", "p99", "mean"}
    assert set(expert["paper_success_rate"]) == {"0.02", "0.03", "0.05"}  # the cached JSON carries it (format 3)


def test_wilson_lower_bound_matches_hand_values():
    assert wilson_lower(0, 10) == 0.0
    assert wilson_lower(100, 100) == pytest.approx(0.9736, abs=1e-4)  # z = 1.645: n / (n + z^2)
    assert wilson_lower(50, 100) == pytest.approx(0.4189, abs=1e-4)
    assert wilson_lower(50, 100) < 0.5 < wilson_lower(900, 1000)


def test_paper_success_rate_follows_the_papers_definition(paper_robot):
    from mpc_clone.core.evaluation import TOLERANCES, EpisodeResult, paper_success_rate
    from mpc_clone.core.evaluation.results import summarize

    def episode(i: int, errors: list[float], failed: str | None = None) -> EpisodeResult:
        final = float("inf") if failed else errors[-1]
        first = {str(t): next((k for k, e in enumerate(errors) if e < t), None) for t in TOLERANCES}
        return EpisodeResult(i, [0.3, 0.0, 0.3], [0.0] * 3, final, errors, first, failed, 0, 0.0)

    nan = float("nan")
    episodes = [
        episode(0, [0.30, 0.019, 0.08]),  # entered 2 cm, drifted out: counts at every tier
        episode(1, [0.30, 0.10, 0.04]),  # never entered: its final error counts (3 < 4 < 5 cm)
        episode(2, [0.30, 0.20, nan], failed="unstable simulation at step 1"),  # failed, never entered
        episode(3, [0.30, 0.06, 0.025]),  # 2.5 cm at the end: the 3 and 5 cm tiers
        episode(4, [0.30, 0.015, nan], failed="non-finite action at step 1"),  # entered, then failed: every tier
        episode(5, [0.30, 0.02, 0.02]),  # exactly 2 cm is not inside (strict, as success_rate)
    ]
    want = {"0.02": 2 / 6, "0.03": 4 / 6, "0.05": 5 / 6}
    assert paper_success_rate(episodes) == pytest.approx(want)
    summary = summarize("probe", None, paper_robot, EvalConfig(episodes=6, steps=2), episodes, 0, None, 1.0)
    assert summary["paper_success_rate"] == pytest.approx(want)
    # beside the final-error success of the same episodes (0 / 6 at 2 cm, 3 / 6 at 5 cm)
    assert (summary["success_rate"]["0.02"], summary["success_rate"]["0.05"]) == pytest.approx((0.0, 3 / 6))
    assert paper_success_rate([]) == {"0.02": 0.0, "0.03": 0.0, "0.05": 0.0}


def test_latency_percentiles_match_hand_values():
    from mpc_clone.core.evaluation.latency import LATENCY_KEYS, percentiles

    # seconds in, microseconds out; linear interpolation: p95 of 1..4 = 3 + 0.85 (rank 0.95 * 3 = 2.85)
    out = percentiles([4e-6, 1e-6, 3e-6, 2e-6])
    assert tuple(out) == LATENCY_KEYS
    assert out == pytest.approx({"p50": 2.5, "p95": 3.85, "p99": 3.97, "mean": 2.5}, abs=1e-9)
    assert percentiles(np.full(7, 0.001)) == pytest.approx({k: 1000.0 for k in LATENCY_KEYS})
    with pytest.raises(ValueError, match="no decision times"):
        percentiles([])


def test_random_start_protocol_starts_inside_the_limits_and_differs(paper_robot):
    paper, _ = specs_for(paper_robot, EvalConfig(episodes=3), range(3))
    random, _ = specs_for(paper_robot, EvalConfig(episodes=3, protocol="random-start"), range(3))
    assert all(np.array_equal(s.q0, np.zeros(3)) for s in paper)
    assert all(paper_robot.within_limits(s.q0) and np.abs(s.q0).max() > 0.05 for s in random)
    res = evaluate(paper_robot, JointPD, EvalConfig(episodes=3, steps=80, protocol="random-start"), latency_decisions=0)
    assert res.summary["protocol"] == "random-start" and res.summary["success_rate"]["0.02"] == 1.0
    assert [e.q0 for e in res.episodes] == [s.q0.tolist() for s in random]


def test_closed_loop_observations_equal_the_training_views(paper_robot):
    """The observation a policy gets at step t is row t of what the datamodule builds from the episode."""

    class Recorder(JointPD):
        def __init__(self, observation, window):
            super().__init__()
            self.observation, self.window, self.seen = observation, window, []

        def __call__(self, obs):
            self.seen.append(obs.copy())
            n = 3
            return np.zeros((len(obs), n))

    cfg = EvalConfig(episodes=2, steps=6, record_trajectories=True)
    modes = (("joint_error", 1), ("cartesian_error", 1), ("joint_target", 4), ("cartesian", 3))
    # the track modes on reach episodes: the constant target (tests/test_tracking_data.py: a moving one)
    modes += (("joint_track", 1), ("cartesian_track", 2))
    for mode, window in modes:
        rec = Recorder(mode, window)
        res = evaluate(paper_robot, lambda _r, rec=rec: rec, cfg, latency_decisions=0)
        for b, ep in enumerate(res.episodes):
            ee = np.array([paper_robot.fk(x[:3]) for x in ep.states[:-1]])
            targets = np.tile(ep.target, (cfg.steps, 1))
            train = build_observations(mode, ep.states[:-1], targets, ee, ep.q_target, window)
            live = np.array([step[b] for step in rec.seen])
            np.testing.assert_allclose(live, train, rtol=0, atol=1e-12, err_msg=f"{mode} window {window}")


def test_mixture_is_the_expert_at_beta_one_and_the_policy_at_zero(paper_robot):
    cfg = EvalConfig(episodes=2, steps=30)

    def mix(beta):
        return lambda r: MixtureController(ExpertController(r), PolicyController(JointPD(), r), beta, seed=5)

    expert = evaluate(paper_robot, ExpertController, cfg, latency_decisions=0)
    policy = evaluate(paper_robot, JointPD, cfg, latency_decisions=0)
    assert [e.errors for e in evaluate(paper_robot, mix(1.0), cfg, latency_decisions=0).episodes] == [
        e.errors for e in expert.episodes
    ]
    assert [e.errors for e in evaluate(paper_robot, mix(0.0), cfg, latency_decisions=0).episodes] == [
        e.errors for e in policy.episodes
    ]
    half_a = evaluate(paper_robot, mix(0.5), cfg, latency_decisions=0)
    half_b = evaluate(paper_robot, mix(0.5), cfg, latency_decisions=0)
    assert [e.errors for e in half_a.episodes] == [e.errors for e in half_b.episodes]  # seeded draws
    assert half_a.episodes[0].errors not in ([e.errors for e in expert.episodes] + [e.errors for e in policy.episodes])


def test_recorded_trajectories_hold_states_and_applied_actions(paper_robot):
    res = evaluate(paper_robot, JointPD, EvalConfig(episodes=2, steps=5, record_trajectories=True), latency_decisions=0)
    ep = res.episodes[0]
    assert ep.states.shape == (6, 6) and ep.actions.shape == (5, 3)
    q, qd = ep.states[0, :3], ep.states[0, 3:]
    np.testing.assert_allclose(ep.actions[0], 30.0 * (ep.q_target - q) - 10.0 * qd)
    assert "states" not in json.loads(res.to_json())["per_episode"][0]


def test_as_controller_passes_controllers_through(paper_robot):
    expert = ExpertController(paper_robot)
    assert as_controller(expert, paper_robot) is expert
    assert isinstance(as_controller(JointPD(), paper_robot), PolicyController)
    assert expert_factory(ExpertSpec(actuation="bias"))(paper_robot).spec.actuation == "bias"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"episodes": 0}, "episodes must be >= 1"),
        ({"episodes": -2}, "episodes must be >= 1"),
        ({"steps": 0}, "steps must be >= 1"),
        ({"workers": 0}, "workers must be >= 1"),
        ({"protocol": "other"}, "protocol must be one of"),
    ],
)
def test_bad_evaluation_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EvalConfig(**kwargs)


def test_nan_policy_fails_its_episodes_without_crashing(paper_robot):
    res = evaluate(paper_robot, HalfNaN, EvalConfig(episodes=6, steps=30), latency_decisions=0)
    s = res.summary
    assert s["failed_episodes"] == 3 and s["failure_reasons"] == {"non-finite action": 3}
    assert [e.failed is not None for e in res.episodes] == [True, False] * 3
    assert np.isfinite(s["mean_final_error_m"])  # over the episodes that ran
    assert all(np.isinf(e.final_error) for e in res.episodes if e.failed)

    def no_nan(token):
        raise AssertionError(f"non-standard JSON constant {token}")

    data = json.loads(res.to_json(), parse_constant=no_nan)  # strict JSON: failed episodes are null
    assert data["per_episode"][0]["final_error"] is None


def test_window_observations_stack_states_and_reset_per_batch(paper_robot):
    probe = WindowProbe()
    evaluate(paper_robot, lambda _r: probe, EvalConfig(episodes=2, steps=3), latency_decisions=0)
    first, second = probe.seen[0], probe.seen[1]
    assert first.shape == (2, 3 * 6 + 3)
    np.testing.assert_array_equal(first[:, 0:6], first[:, 12:18])  # start: the first state repeated
    np.testing.assert_array_equal(second[:, 6:12], first[:, 12:18])  # then it shifts, oldest first
    pd = JointPD()
    evaluate(paper_robot, lambda _r: pd, EvalConfig(episodes=5, steps=2, batch_per_worker=2), latency_decisions=0)
    assert pd.resets == [2, 2, 1]


def test_policy_for_another_arm_is_refused(two_link_robot):
    class Wrong(JointPD):
        input_dim = 9  # a 3-joint policy

    with pytest.raises(ValueError, match="is --robot the arm the policy was trained on"):
        evaluate(two_link_robot, Wrong, EvalConfig(episodes=1, steps=2), latency_decisions=0)


def test_summary_json_has_the_contract_keys(paper_robot, tmp_path):
    res = evaluate(paper_robot, JointPD, EvalConfig(episodes=2, steps=20), name="pd", latency_decisions=100)
    data = json.loads(res.to_json(tmp_path / "x.json"))
    for key in (
        "controller",
        "observation",
        "episodes",
        "steps",
        "seed",
        "robot_sha256",
        "success_rate",
        "first_passage_rate",
        "mean_final_error_m",
        "mean_tracking_error_m",
        "latency_us",
        "cpu_percent",
    ):
        assert key in data, key
    assert set(data["success_rate"]) >= {"0.005", "0.01", "0.02", "0.03", "0.05"}
    assert set(data["success_lower95"]) == set(data["success_rate"])
    assert set(data["latency_us"]) == {"p50", "p95", "p99", "mean"}
    assert data["latency_decisions"] == 100 and data["observation"] == "joint_target"
    assert len(data["per_episode"]) == 2


def test_expert_is_cached(paper_robot, tmp_path, monkeypatch):
    cfg = EvalConfig(episodes=2, steps=20)
    first = evaluate_expert_cached(paper_robot, cfg, tmp_path)
    import mpc_clone.core.evaluation.cache as cache

    monkeypatch.setattr(cache, "evaluate", lambda *a, **k: pytest.fail("the cache was not used"))
    assert evaluate_expert_cached(paper_robot, replace(cfg, workers=2, batch_per_worker=1), tmp_path) == first


def test_expert_cache_key_follows_what_the_expert_depends_on(paper_robot, two_link_robot):
    cfg = EvalConfig(episodes=2, steps=20)
    key = expert_cache_key(paper_robot, cfg)
    assert expert_cache_key(paper_robot, replace(cfg, workers=2, record_qpos=1)) == key  # how, not what
    changed = [
        replace(cfg, seed=1),
        replace(cfg, protocol="random-start"),
        replace(cfg, steps=21),
        replace(cfg, expert=ExpertSpec(actuation="bias")),
        replace(cfg, expert=ExpertSpec(torque_margin=0.2)),
        replace(cfg, expert=ExpertSpec(control_period=0.04)),
        replace(cfg, expert=ExpertSpec(torque_constraint=False)),
    ]
    keys = {expert_cache_key(paper_robot, c) for c in changed} | {expert_cache_key(two_link_robot, cfg)}
    assert key not in keys and len(keys) == len(changed) + 1


def test_evaluate_cli_writes_json_and_refuses_missing_checkpoints(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "expert.json"
    args = ["evaluate", "--policy", "expert", "--episodes", "2", "--steps", "80", "--workers", "1"]
    assert main(args + ["--latency-decisions", "50", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["controller"] == "expert" and data["success_rate"]["0.05"] == 1.0
    assert "paper: MPC expert" in capsys.readouterr().out
    assert main(["evaluate", "--policy", str(tmp_path / "nope.ckpt"), "--episodes", "1"]) == 2
    assert "nope.ckpt" in capsys.readouterr().out


def test_a_gru_module_runs_statefully_through_the_evaluator(paper_robot):
    import torch

    from mpc_clone.lightning_modules import BCPolicy, GRUNet
    from mpc_clone.lightning_modules.module_policy import ModulePolicy

    torch.manual_seed(0)
    module = BCPolicy(GRUNet(9, 3, hidden=8, layers=1))
    policy = ModulePolicy(module)
    seen = []
    real_step = module.step

    def step(obs):
        seen.append(None if module._h is None else module._h.clone())
        return real_step(obs) * 0.0  # keep the arm still: this checks the plumbing, not control

    module.step = step
    res = evaluate(paper_robot, lambda _r: policy, EvalConfig(episodes=3, steps=4), latency_decisions=0)
    assert res.summary["failed_episodes"] == 0
    assert seen[0] is None and all(h is not None for h in seen[1:4])  # carried within the episode batch
    assert policy.window == 1 and policy.observation == "cartesian"
