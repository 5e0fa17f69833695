"""The offset-free linear expert (issue 18, part 2): the shifted QP, the disturbance observer, its
record, and the closed loop on the paper arm (the offset of the plain expert removed)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, evaluate, expert_factory
from mpc_clone.core.expert import DisturbanceObserver, ExpertSpec
from mpc_clone.core.experts.registry import expert_spec, expert_spec_from_dict
from mpc_clone.core.mpc import LinearMPC, MPCParams, double_integrator
from mpc_clone.core.perturbation import PRESETS, PerturbationSpec


def test_the_shifted_qp_is_the_qp_in_du_with_moved_bounds():
    n, p = 2, MPCParams(horizon=8)
    x0, x_ref = np.array([0.2, -0.1, 0.0, 0.3]), np.zeros(4)
    shift = np.array([1.5, -0.7])
    plain = LinearMPC(n, p).solve(x0, x_ref)
    shifted = LinearMPC(n, p).solve(x0, x_ref, u_shift=shift)
    # no bound active: du is the plain optimum (the cost is |du|_R^2), u = du + u_s
    np.testing.assert_allclose(shifted.u, plain.u + shift, atol=1e-6)
    np.testing.assert_allclose(shifted.plan, plain.plan + shift, atol=1e-6)
    # bounds hold on u itself: a torque box lo <= T u <= hi and the u_max box
    tmap = np.array([[1.2, 0.1], [0.1, 0.8]])
    lo, hi = np.array([-0.5, -0.5]), np.array([0.5, 0.5])
    far = np.array([1.0, -1.0, 0.0, 0.0])
    sol = LinearMPC(n, p).solve(far, x_ref, tmap, lo, hi, u_shift=shift)
    mapped = sol.plan @ tmap.T
    assert sol.solved and np.all(mapped >= lo - 1e-5) and np.all(mapped <= hi + 1e-5)
    small = LinearMPC(n, MPCParams(horizon=8, u_max=2.0)).solve(far, x_ref, u_shift=shift)
    assert np.all(np.abs(small.plan) <= 2.0 + 1e-5) and np.max(np.abs(small.plan)) > 1.9


def test_the_observer_finds_a_constant_disturbance_on_the_mpcs_model():
    dt, d_true = 0.05, np.array([0.8, -1.3, 0.2])
    a, b = double_integrator(3, dt)
    obs = DisturbanceObserver(3, dt, gain=0.5)
    x = np.zeros(6)
    rng = np.random.default_rng(0)
    u = None
    for _ in range(30):
        obs.update(x, u)
        u = rng.normal(0.0, 1.0, 3)
        obs.record(x, u)
        x = a @ x + b @ (u + d_true)
    assert np.allclose(obs.update(x, u), d_true, atol=1e-6)  # the error decays as 0.5^k
    assert np.array_equal(obs.update(x, None), obs.d)  # no period elapsed: held
    obs.reset()
    assert np.all(obs.update(x, u) == 0.0)


def test_record_plain_unchanged_offset_free_distinct_and_bad_settings():
    plain = ExpertSpec()
    assert "offset_free" not in plain.to_dict() and "observer_gain" not in plain.to_dict()
    of = expert_spec("linear", {"offset_free": True, "observer_gain": 0.3})
    assert of.offset_free and of.fingerprint() != plain.fingerprint() and "offset-free" in of.label
    assert expert_spec_from_dict(of.to_dict()) == of
    assert expert_spec_from_dict(plain.to_dict()) == plain
    with pytest.raises(InputError, match="offset_free needs the fast MPC"):
        ExpertSpec(offset_free=True, mpc_impl="reference")
    with pytest.raises(InputError, match="observer_gain must be in"):
        ExpertSpec(offset_free=True, observer_gain=0.0)


@pytest.mark.parametrize("perturb", ["none", "realistic"])
def test_offset_free_removes_the_offset_on_the_paper_arm(paper_robot, perturb):
    cfg = EvalConfig(episodes=3, steps=150, seed=1000, workers=1, perturbation=PRESETS[perturb])
    finals = {}
    for of in (False, True):
        spec = ExpertSpec(offset_free=of)
        res = evaluate(paper_robot, expert_factory(spec), replace(cfg, expert=spec), latency_decisions=0)
        finals[of] = np.array([e.final_error for e in res.episodes])
    # on realistic plants (noise, a delay) the default observer's slower gain, the price of holding
    # two periods of delay, leaves a little more in 150 steps: 1.2 mm mean on these three
    assert np.all(finals[True] < 0.0025) and finals[True].mean() < (0.001 if perturb == "none" else 0.0015)
    assert finals[False].mean() > 0.0025  # the plain expert's residual: friction and model error


def test_the_observer_reads_the_executed_command_dart_noise_included(paper_robot):
    spec = ExpertSpec(offset_free=True, observer_gain=0.5, assumed_delay=0)
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    sim.reset(np.zeros(3))
    assert sim.last_command is None
    noise = np.array([0.5, -0.2, 0.1])
    from mpc_clone.core.experts.protocol import joint_goal

    expert.reset(joint_goal(paper_robot, np.array([0.3, 0.2, -0.4])))
    u = expert.act(sim).u
    sim.step(u + noise)
    np.testing.assert_array_equal(sim.last_command, u + noise)
    x_prev = np.concatenate([np.zeros(3), np.zeros(3)])
    x = sim.state()
    expert.act(sim)  # the estimate's first correction: gain * ((qd - qd_prev) / dt - (u + noise))
    expected = 0.5 * ((x[3:] - x_prev[3:]) / spec.control_period - (u + noise))
    np.testing.assert_allclose(expert.observer.d, expected, atol=1e-12)


def test_an_assumed_delay_predicts_through_the_commands_in_flight_and_holds_two_periods(paper_robot):
    obs = DisturbanceObserver(3, 0.05, gain=0.5, delay=2)
    x = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    obs.record(x, np.ones(3))
    obs.record(x, 2.0 * np.ones(3))  # in flight: 1 then 2 rad/s^2 (d = 0)
    q, qd = x[:3] + 0.05 * x[3:], x[3:] + 0.05 * 1.0
    q, qd = q + 0.05 * qd, qd + 0.05 * 2.0
    np.testing.assert_allclose(obs.predict(x), np.concatenate([q, qd]), atol=1e-15)
    with pytest.raises(InputError, match="assumed_delay needs offset_free=true"):
        expert_spec("linear", {"assumed_delay": 1})
    with pytest.raises(InputError, match="observer_gain needs offset_free=true"):
        expert_spec("linear", {"observer_gain": 0.2})
    # the default assumes one period (recorded); none assumed is the record as before the option,
    # and an offset-free record without the key (every file before the default) assumed none
    assert ExpertSpec(offset_free=True).to_dict()["assumed_delay"] == 1
    assert "assumed_delay" not in ExpertSpec(offset_free=True, assumed_delay=0).to_dict()
    legacy = {"offset_free": True, "observer_gain": 0.5}
    assert expert_spec_from_dict(legacy).observer_params().delay == 0
    late = PerturbationSpec.from_dict({"base": "realistic", "delay_steps": [2, 2]})
    cfg = EvalConfig(episodes=3, steps=150, seed=1000, workers=1, perturbation=late)
    finals = {}
    for delay in (0, 2):
        spec = ExpertSpec(offset_free=True, observer_gain=0.5, assumed_delay=delay)
        res = evaluate(paper_robot, expert_factory(spec), replace(cfg, expert=spec), latency_decisions=0)
        finals[delay] = np.array([e.final_error for e in res.episodes])
    assert np.all(finals[2] < 0.01) and np.all(finals[0] > 0.01)  # two periods late: the observer alone rings
