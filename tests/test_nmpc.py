"""The nonlinear MPC: limits, its model against the simulation, warm starts, a closed-loop episode."""

from dataclasses import replace

import numpy as np
import pytest

from mpc_clone.core.episodes import make_episode
from mpc_clone.core.errors import InputError
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.nmpc import NMPC, NMPCParams
from mpc_clone.core.nmpc_expert import NMPCExpert, NMPCExpertSpec, run_nmpc_episode
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ArmSim
from mpc_clone.core.targets import make_sampler

FAR = np.array([-0.35, 0.1, 0.25])  # behind and low: the shoulder's torque limit binds from rest


@pytest.fixture(scope="module")
def bias_expert(paper_robot) -> NMPCExpert:
    return NMPCExpertSpec().make_expert(paper_robot)


@pytest.fixture(scope="module")
def frictionless_robot(paper_robot) -> Robot:
    xml = paper_robot.xml.replace('frictionloss="0.1"', 'frictionloss="0"')
    assert xml != paper_robot.xml
    return Robot(xml=xml)


def _plan_torques(mpc: NMPC, sol) -> np.ndarray:
    """Applied joint torque at every node of a plan, by the NMPC's own model function."""
    return np.array([np.array(mpc.applied_torque(sol.states[k], sol.plan[k])).ravel() for k in range(len(sol.plan))])


def test_the_plan_respects_torque_position_and_velocity_limits(paper_robot, bias_expert):
    expert = bias_expert
    sim = expert.spec.make_sim(paper_robot)
    sim.reset(paper_robot.home)
    expert.set_target(FAR)
    binding = 0
    for _ in range(4):
        lo, hi = expert.torque_bounds(sim)
        # the actuators' +-5 N*m less the 10 % margin and the 0.1 N*m frictionloss
        np.testing.assert_allclose(hi, 5.0 * 0.9 - 0.1)
        np.testing.assert_allclose(lo, -hi)
        dec = expert.act(sim)
        sol = expert.last
        assert dec.solved and sol.solved, sol.status
        tau = _plan_torques(expert.mpc, sol)
        assert np.all(tau <= hi + 1e-6) and np.all(tau >= lo - 1e-6)
        binding += int(np.sum(np.isclose(tau, hi, atol=1e-4) | np.isclose(tau, lo, atol=1e-4)))
        q, qd = sol.states[1:, :3], sol.states[1:, 3:]
        assert np.all(q >= paper_robot.lower - 1e-6) and np.all(q <= paper_robot.upper + 1e-6)
        assert np.all(np.abs(qd) <= expert.spec.nmpc.velocity_limit + 1e-6)
        # the executed torque is the plan's first torque: the bias plant adds qfrc_bias to u
        np.testing.assert_allclose(dec.u + sim.bias(), tau[0], atol=1e-6)
        info = sim.step(dec.u)
        assert info.saturated == 0  # the margin absorbs the change of the bias within the period
    assert binding > 0  # the torque limit really was active


def test_a_velocity_limit_binds(paper_robot):
    params = NMPCParams(velocity_limit=0.4, horizon=10)
    expert = NMPCExpert(paper_robot, NMPCExpertSpec(nmpc=params))
    sim = expert.spec.make_sim(paper_robot)
    sim.reset(paper_robot.home)
    expert.set_target(FAR)
    peak = 0.0
    for _ in range(8):
        expert.act(sim)
        sol = expert.last
        assert sol.solved
        assert np.all(np.abs(sol.states[1:, 3:]) <= 0.4 + 1e-6)
        peak = max(peak, float(np.abs(sol.states[1:, 3:]).max()))
        sim.step(sol.u)
    assert peak > 0.4 - 1e-4  # active, not merely satisfied


@pytest.mark.parametrize("actuation,q_tol,qd_tol", [("bias", 2e-5, 1e-4), ("computed_torque", 1e-4, 3e-3)])
def test_the_model_predicts_what_the_simulation_does(frictionless_robot, actuation, q_tol, qd_tol):
    """Without MuJoCo's frictionloss (a constraint force the model leaves out) the NMPC's predicted
    state one period ahead is what ArmSim.step(u) produces: in ``bias`` mode to 1e-5 (the model
    includes how MuJoCo's integrator takes positions and damping); in ``computed_torque`` mode
    the implicit damping's ``(M + h D)^-1 M u`` against the model's ``u`` leaves ~0.4 % of the
    velocity change."""
    spec = NMPCExpertSpec(nmpc=NMPCParams(actuation=actuation, horizon=8))
    expert = spec.make_expert(frictionless_robot)
    sim = spec.make_sim(frictionless_robot)
    sim.reset(np.array([0.3, -0.4, 0.8]), np.array([0.5, -0.3, 0.2]))
    expert.set_target(FAR)
    for _ in range(3):
        dec = expert.act(sim)
        predicted = expert.last.states[1]
        sim.step(dec.u)
        err = np.abs(sim.state() - predicted)
        assert err[:3].max() < q_tol and err[3:].max() < qd_tol, err


def test_warm_start_keeps_the_optimum_and_saves_iterations(paper_robot, bias_expert):
    expert = bias_expert
    sim = expert.spec.make_sim(paper_robot)
    sim.reset(paper_robot.home)
    expert.set_target(FAR)
    for _ in range(5):
        sim.step(expert.act(sim).u)
    lo, hi = expert.torque_bounds(sim)
    warm = expert.mpc.solve(sim.state(), FAR, lo, hi, warm=True, q_goal=expert.q_goal)
    cold = expert.mpc.solve(sim.state(), FAR, lo, hi, warm=False, q_goal=expert.q_goal)
    assert warm.solved and cold.solved
    np.testing.assert_allclose(warm.u, cold.u, atol=1e-5)
    np.testing.assert_allclose(warm.plan, cold.plan, atol=1e-4)
    assert abs(warm.cost - cold.cost) <= 1e-6 * max(1.0, abs(cold.cost))
    assert warm.iterations < cold.iterations, (warm.iterations, cold.iterations)


def test_a_closed_loop_episode_ends_at_its_target(paper_robot, bias_expert):
    spec = make_episode(paper_robot, make_sampler("auto", IKSolver(paper_robot)), seed=0, index=3, stream=1)
    sim = bias_expert.spec.make_sim(paper_robot)
    traj = run_nmpc_episode(bias_expert, sim, spec, steps=60)
    assert traj.solved.all() and not traj.unstable
    assert traj.final_error < 0.005, traj.final_error
    assert np.all(np.abs(traj.torques) <= paper_robot.torque_limit + 1e-9)
    assert traj.actions.shape == (60, 3) and traj.states.shape == (60, 6)
    # no IK at run time: the expert's target is the Cartesian point (within the sampler's 0.1 mm)
    assert np.linalg.norm(bias_expert.p_des - spec.target.position) < 1e-4


def test_spec_round_trip_and_fingerprint():
    spec = NMPCExpertSpec(nmpc=NMPCParams(position_weight=500.0), control_period=0.04)
    assert spec.nmpc.dt == 0.04
    back = NMPCExpertSpec.from_dict(spec.to_dict())
    assert back == spec and back.fingerprint() == spec.fingerprint()
    assert spec.to_dict()["kind"] == "nmpc"
    other = replace(spec, nmpc=replace(spec.nmpc, velocity_limit=2.0))
    assert other.fingerprint() != spec.fingerprint()
    with pytest.raises(InputError, match="kind"):
        NMPCExpertSpec.from_dict({**spec.to_dict(), "kind": "linear"})


@pytest.mark.parametrize(
    "kwargs,match",
    [({"solver": "snopt"}, "solver"), ({"actuation": "torque"}, "actuation"), ({"horizon": 0}, "horizon"),
     ({"goal_posture_weight": -1.0}, "goal_posture_weight")],  # fmt: skip
)
def test_bad_parameters_are_input_errors(kwargs, match):
    with pytest.raises(InputError, match=match):
        NMPCParams(**kwargs)


def test_the_expert_refuses_another_plant_and_a_bad_target(paper_robot, bias_expert):
    with pytest.raises(InputError, match="3-vector"):
        bias_expert.set_target(np.array([0.3, 0.1]))
    bias_expert.set_target(FAR)
    sim = ArmSim(paper_robot, "computed_torque")
    sim.reset(paper_robot.home)
    with pytest.raises(InputError, match="bias"):
        bias_expert.act(sim)


@pytest.mark.parametrize("solver,hessian", [("ipopt", "exact"), ("sqp", "cost")])
def test_ctrl_c_inside_a_solve_ends_the_run_and_never_becomes_a_label(paper_robot, solver, hessian):
    """IPOPT swallows CasADi's KeyboardInterruptException into a failed status (which the expert
    would turn into a zero action) and sqpmethod raises it as a RuntimeError: both must come out
    as KeyboardInterrupt."""
    import os
    import signal
    import threading

    spec = NMPCExpertSpec(nmpc=NMPCParams(solver=solver, hessian=hessian, horizon=10))
    expert = spec.make_expert(paper_robot)
    sim = spec.make_sim(paper_robot)
    sim.reset(paper_robot.home)
    expert.set_target(FAR)
    labels = []
    timer = threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            for _ in range(2000):  # cold solves back to back: the signal lands inside one
                expert.mpc.reset()
                dec = expert.act(sim)
                assert dec.solved, expert.last.status
                labels.append(dec.u)
    finally:
        timer.cancel()
    assert 0 < len(labels) < 2000


def test_the_7dof_arm_with_held_fingers_plans_within_its_limits():
    """n = 7, fingers held as rigid mass, 87 / 12 N*m actuators: a short horizon keeps the build small."""
    from mpc_clone.core.robot import asset_path

    robot = Robot(asset_path("arm7dof_table.xml"))
    spec = NMPCExpertSpec(nmpc=NMPCParams(horizon=4, degree=1))
    expert = spec.make_expert(robot)
    sim = spec.make_sim(robot)
    sim.reset(robot.home)
    start = robot.fk(robot.home)
    expert.set_target(start + np.array([0.1, 0.1, -0.1]))
    for _ in range(3):
        lo, hi = expert.torque_bounds(sim)
        np.testing.assert_allclose(hi, np.array([87.0] * 4 + [12.0] * 3) * 0.9 - robot.frictionloss)
        dec = expert.act(sim)
        sol = expert.last
        assert dec.solved, sol.status
        tau = _plan_torques(expert.mpc, sol)
        assert np.all(tau <= hi + 1e-6) and np.all(tau >= lo - 1e-6)
        assert np.all(sol.states[1:, :7] >= robot.lower - 1e-6) and np.all(sol.states[1:, :7] <= robot.upper + 1e-6)
        info = sim.step(dec.u)
        assert not info.unstable and info.saturated == 0
    # moving towards the target
    assert np.linalg.norm(sim.ee_pos() - expert.p_des) < np.linalg.norm(start - expert.p_des)


def test_an_episode_depends_on_the_episode_alone(paper_robot):
    """Labels are bit-identical whatever the expert solved before (the warm start is reset per
    episode), so data made by any number of workers is the same."""
    sampler = make_sampler("auto", IKSolver(paper_robot))
    first, other = (make_episode(paper_robot, sampler, seed=5, index=i, stream=1) for i in (0, 1))
    spec = NMPCExpertSpec(nmpc=NMPCParams(horizon=8))
    used, fresh = spec.make_expert(paper_robot), spec.make_expert(paper_robot)
    sim = spec.make_sim(paper_robot)
    a = run_nmpc_episode(used, sim, first, steps=6).actions
    run_nmpc_episode(used, sim, other, steps=3)
    b = run_nmpc_episode(used, sim, first, steps=6).actions
    c = run_nmpc_episode(fresh, spec.make_sim(paper_robot), first, steps=6).actions
    assert np.array_equal(a, b) and np.array_equal(a, c)


def test_the_goal_posture_term_takes_the_arm_to_the_goals_branch(paper_robot):
    """At rest on the other elbow branch of its target, the Cartesian cost alone is already least
    where the arm is: without the term the NMPC stays there; with it the arm moves to the goal's
    joint configuration (the sampler's IK answer, the joint goal a policy is given) and still ends
    at the target."""
    q_goal = np.array([0.3, 0.6, 0.9])
    p_des = paper_robot.fk(q_goal)
    other = IKSolver(paper_robot).follow(p_des, np.array([0.3, 1.4, -0.9]))
    assert other.converged and np.abs(other.q - q_goal).max() > 1.5
    ends = {}
    for w in (0.0, 1000.0):
        spec = NMPCExpertSpec(nmpc=NMPCParams(goal_posture_weight=w))
        expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
        sim.reset(other.q)
        expert.set_target(p_des, q_goal)
        for _ in range(80):
            sim.step(expert.act(sim).u)
        ends[w] = sim.state()[:3]
        assert np.linalg.norm(sim.ee_pos() - p_des) < 0.005, (w, sim.ee_pos())
    assert np.abs(ends[0.0] - other.q).max() < 0.1  # stayed on the start's branch
    assert np.abs(ends[1000.0] - q_goal).max() < 0.05  # moved to the goal's


def test_the_goal_posture_needs_a_goal_and_old_records_have_none(paper_robot):
    spec = NMPCExpertSpec()
    assert spec.nmpc.goal_posture_weight == 1000.0
    assert spec.to_dict()["nmpc"]["goal_posture_weight"] == 1000.0
    # a record written before the term existed is the NMPC without it, fingerprint unchanged
    plain = NMPCExpertSpec(nmpc=NMPCParams(goal_posture_weight=0.0))
    legacy = plain.to_dict()
    assert "goal_posture_weight" not in legacy["nmpc"]
    assert NMPCExpertSpec.from_dict(legacy) == plain
    expert = spec.make_expert(paper_robot)
    with pytest.raises(ValueError, match="q_goal"):
        expert.mpc.solve(np.zeros(6), FAR)
    # a Cartesian goal alone: the expert's own IK finds the joint goal once
    expert.set_target(FAR)
    np.testing.assert_allclose(paper_robot.fk(expert.q_goal), FAR, atol=1e-4)
    with pytest.raises(InputError, match="no IK solution"):
        expert.set_target(np.array([3.0, 0.0, 0.5]))  # beyond the arm's reach
