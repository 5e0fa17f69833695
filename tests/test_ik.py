import numpy as np
import pytest

from mpc_clone.core.ik import IKParams, IKSolver
from mpc_clone.core.targets import CylindricalSampler, JointSpaceSampler, UnreachableTargetError, make_sampler


@pytest.mark.parametrize("robot_name", ["paper_robot", "two_link_robot"])
def test_ik_reaches_random_reachable_targets(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    ik = IKSolver(robot)
    rng = np.random.default_rng(0)
    span = robot.upper - robot.lower
    done = 0
    while done < 25:
        q_true = rng.uniform(robot.lower + 0.1 * span, robot.upper - 0.1 * span)
        if np.linalg.svd(robot.jacobian(q_true)[1], compute_uv=False)[robot.n - 1] < 0.05:
            continue  # the stretched-out workspace boundary: DLS may stop short there (and says so)
        done += 1
        p = robot.fk(q_true)
        res = ik.solve(p)
        assert res.converged, (p, res)
        assert np.linalg.norm(robot.fk(res.q) - p) < 1e-4
        assert res.residual < 1e-4
        assert robot.within_limits(res.q)


def test_ik_flags_unreachable_targets(paper_robot):
    ik = IKSolver(paper_robot)
    for p in ([2.0, 0.0, 0.5], [0.0, 0.0, -1.0], [0.1, 0.1, 1.6]):
        res = ik.solve(np.array(p))
        assert not res.converged
        assert res.residual > 0.1
        assert paper_robot.within_limits(res.q)


def test_ik_respects_joint_limits_even_when_the_target_needs_more(paper_robot):
    # the point straight below the shoulder at full stretch needs |q2| > 1.57: not reachable in limits
    res = IKSolver(paper_robot).solve(np.array([0.0, 0.0, 0.40 - 0.55]))
    assert not res.converged
    assert paper_robot.within_limits(res.q)


def test_ik_from_singular_start_uses_restarts(paper_robot):
    # q = 0 is singular (arm straight up); with no restarts and no nudge a few targets still converge,
    # with restarts every sampled target does
    ik = IKSolver(paper_robot, IKParams(restarts=8))
    res = ik.solve(np.array([-0.3, -0.2, 0.3]), q0=np.zeros(3))
    assert res.converged and res.iterations >= 1


def test_ik_rejects_bad_target(paper_robot):
    with pytest.raises(ValueError, match="3 finite numbers"):
        IKSolver(paper_robot).solve(np.array([np.nan, 0, 0]))


def test_cylindrical_sampler_region_and_reachability(paper_robot):
    sampler = CylindricalSampler(IKSolver(paper_robot))
    rng = np.random.default_rng(1)
    for _ in range(20):
        t = sampler.sample(rng)
        r = np.hypot(*t.position[:2])
        assert 0.25 <= r <= 0.45 and 0.20 <= t.position[2] <= 0.50
        assert t.ik.converged and np.linalg.norm(paper_robot.fk(t.ik.q) - t.position) < 1e-4


def test_samplers_are_deterministic_and_auto_picks_by_arm(paper_robot, two_link_robot):
    ik3, ik2 = IKSolver(paper_robot), IKSolver(two_link_robot)
    assert isinstance(make_sampler("auto", ik3), CylindricalSampler)
    assert isinstance(make_sampler("auto", ik2), JointSpaceSampler)
    a = make_sampler("auto", ik2).sample(np.random.default_rng(5)).position
    b = make_sampler("auto", ik2).sample(np.random.default_rng(5)).position
    np.testing.assert_array_equal(a, b)


def test_cylindrical_region_on_a_small_arm_says_why(two_link_robot):
    sampler = CylindricalSampler(IKSolver(two_link_robot), max_tries=5)
    with pytest.raises(UnreachableTargetError, match="joint-space sampler"):
        sampler.sample(np.random.default_rng(0))
