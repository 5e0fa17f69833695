import numpy as np
import pytest

from mpc_clone.core.episodes import make_episode
from mpc_clone.core.expert import Expert, run_expert_episode
from mpc_clone.core.sim import ArmSim
from mpc_clone.core.targets import make_sampler


@pytest.mark.parametrize(
    "robot_name,actuation",
    [
        ("paper_robot", "bias"),
        ("paper_robot", "computed_torque"),
        ("two_link_robot", "computed_torque"),
    ],
)
def test_expert_episode_reaches_its_target(robot_name, actuation, request):
    robot = request.getfixturevalue(robot_name)
    expert = Expert(robot)
    sim = ArmSim(robot, actuation)
    sampler = make_sampler("auto", expert.ik)
    for i in range(2):
        spec = make_episode(robot, sampler, seed=7, index=i)
        traj = run_expert_episode(expert, sim, spec.target.position, spec.q0, steps=100, ik=spec.target.ik)
        assert traj.final_error < 0.02, traj.final_error
        assert traj.solved.all() and not traj.unstable
        n = robot.n
        assert traj.states.shape == (100, 2 * n) and traj.actions.shape == (100, n)
        assert traj.targets.shape == (100, 3) and traj.ee_pos.shape == (100, 3)
        # applied torques never exceed the actuators
        assert np.all(np.abs(traj.torques) <= robot.torque_limit + 1e-9)


def test_labels_are_feasible_for_the_actuators(paper_robot):
    """In bias mode the label u plus the bias at decision time is inside the +-5 N*m limits."""
    expert = Expert(paper_robot)
    sim = ArmSim(paper_robot, "bias")
    spec = make_episode(paper_robot, make_sampler("auto", expert.ik), seed=1, index=0)
    expert.set_joint_target(spec.target.ik.q)
    sim.reset(spec.q0)
    for _ in range(30):
        bias = sim.bias()
        dec = expert.act(sim)
        assert np.all(np.abs(dec.u + bias) <= 5.0 + 1e-5)
        sim.step(dec.u)


def test_stop_at_first_entry_like_the_paper(paper_robot):
    expert = Expert(paper_robot)
    sim = ArmSim(paper_robot, "bias")
    spec = make_episode(paper_robot, make_sampler("auto", expert.ik), seed=3, index=0)
    traj = run_expert_episode(expert, sim, spec.target.position, spec.q0, steps=150, stop_tol=0.02, ik=spec.target.ik)
    assert traj.reached and len(traj) < 150
    errors = np.linalg.norm(traj.ee_pos - spec.target.position, axis=1)
    assert np.all(errors >= 0.02)  # every recorded step is before the first entry


def test_same_seed_same_episodes(paper_robot, two_link_robot):
    for robot in (paper_robot, two_link_robot):
        sampler = make_sampler("auto", Expert(robot).ik)
        a = make_episode(robot, sampler, 11, 4, initial="random")
        b = make_episode(robot, sampler, 11, 4, initial="random")
        c = make_episode(robot, sampler, 11, 5, initial="random")
        np.testing.assert_array_equal(a.target.position, b.target.position)
        np.testing.assert_array_equal(a.q0, b.q0)
        assert not np.array_equal(a.target.position, c.target.position)
        assert robot.within_limits(a.q0)


def test_expert_through_the_shared_evaluator(paper_robot, two_link_robot):
    from mpc_clone.core.evaluation import EvalConfig, ExpertController, evaluate

    for robot in (paper_robot, two_link_robot):
        res = evaluate(robot, ExpertController, EvalConfig(episodes=3, steps=120), "expert", latency_decisions=0)
        s = res.summary
        assert set(s["success_rate"]) == {"0.001", "0.0025", "0.005", "0.01", "0.02", "0.03", "0.05"}
        assert s["success_rate"]["0.02"] == 1.0 and s["failed_episodes"] == 0
        for e in res.episodes:  # the first entry into 2 cm is a step whose logged error is below 2 cm
            first = e.steps_to_first_entry["0.02"]
            assert len(e.errors) == 121 and e.errors[first] < 0.02 <= min(e.errors[:first], default=1.0)
