"""The CasADi rigid-body model against MuJoCo's own dynamics, to 1e-6, on three arms."""

import mujoco
import numpy as np
import pytest

from mpc_clone.core.dynamics import ArmDynamics, spd_solve
from mpc_clone.core.robot import Robot, RobotModelError, asset_path

TOL = 1e-6


@pytest.fixture(scope="module")
def panda_robot() -> Robot:
    return Robot(asset_path("arm7dof_table.xml"))


def _unconstrained(robot: Robot) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The robot's model with MuJoCo's constraint solver off (frictionloss, limits, contacts are
    constraint forces there, which the rigid-body model leaves out by design)."""
    m = mujoco.MjModel.from_xml_string(robot.xml, dict(robot.assets)) if robot.assets else (
        mujoco.MjModel.from_xml_string(robot.xml))  # fmt: skip
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return m, mujoco.MjData(m)


def _set(robot: Robot, d: mujoco.MjData, q, qd, qdd=None) -> None:
    """Everything at home, at rest; the arm at (q, qd, qdd); the other joints' accelerations zero."""
    d.qpos[:] = robot.qpos_home
    d.qvel[:] = 0.0
    d.qacc[:] = 0.0
    d.qfrc_applied[:] = 0.0
    d.ctrl[:] = 0.0
    d.qpos[robot.qpos_idx] = q
    d.qvel[robot.dof_idx] = qd
    if qdd is not None:
        d.qacc[robot.dof_idx] = qdd


@pytest.mark.parametrize("name", ["paper_robot", "two_link_robot", "panda_robot"])
def test_rnea_mass_matrix_bias_fk_match_mujoco(name, request):
    robot = request.getfixturevalue(name)
    dyn = ArmDynamics(robot)
    m, d = _unconstrained(robot)
    rng = np.random.default_rng(0)
    idx = np.ix_(robot.dof_idx, robot.dof_idx)
    full = np.zeros((m.nv, m.nv))
    for _ in range(10):
        q = rng.uniform(robot.lower, robot.upper)
        qd = rng.uniform(-3.0, 3.0, robot.n)
        qdd = rng.uniform(-10.0, 10.0, robot.n)
        _set(robot, d, q, qd, qdd)
        mujoco.mj_inverse(m, d)
        inverse = d.qfrc_inverse[robot.dof_idx].copy()
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        np.testing.assert_allclose(np.array(dyn.inverse(q, qd, qdd)).ravel(), inverse, rtol=0, atol=TOL)
        # inverse = rnea - passive: rnea alone is M qdd + bias
        rnea = np.array(dyn.rnea(q, qd, qdd)).ravel()
        np.testing.assert_allclose(rnea, full[idx] @ qdd + d.qfrc_bias[robot.dof_idx], rtol=0, atol=TOL)
        np.testing.assert_allclose(np.array(dyn.mass_matrix(q)), full[idx], rtol=0, atol=TOL)
        np.testing.assert_allclose(np.array(dyn.bias(q, qd)).ravel(), d.qfrc_bias[robot.dof_idx], rtol=0, atol=TOL)
        passive = np.array(dyn.passive(q, qd)).ravel()
        np.testing.assert_allclose(passive, d.qfrc_passive[robot.dof_idx], rtol=0, atol=TOL)
        np.testing.assert_allclose(np.array(dyn.fk(q)).ravel(), d.site_xpos[robot.site_id], rtol=0, atol=TOL)
        np.testing.assert_allclose(np.array(dyn.fk(q)).ravel(), robot.fk(q), rtol=0, atol=TOL)
    assert np.any(np.abs(passive) > 0.1)  # the damping is really in the comparison


@pytest.mark.parametrize("name", ["paper_robot", "two_link_robot"])
def test_forward_dynamics_match_mj_forward(name, request):
    """qdd = M^-1 (tau - bias + passive) is MuJoCo's unconstrained acceleration for an applied tau."""
    robot = request.getfixturevalue(name)
    dyn = ArmDynamics(robot)
    m, d = robot.model, mujoco.MjData(robot.model)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.uniform(robot.lower, robot.upper)
        qd = rng.uniform(-3.0, 3.0, robot.n)
        tau = rng.uniform(-5.0, 5.0, robot.n)
        _set(robot, d, q, qd)
        d.qfrc_applied[robot.dof_idx] = tau
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(
            np.array(dyn.forward(q, qd, tau)).ravel(), d.qacc_smooth[robot.dof_idx], rtol=0, atol=TOL
        )


def test_forward_dynamics_of_the_7dof_arm_hold_the_fingers(panda_robot):
    """On the 7-DOF arm the fingers are held rigid: the arm block of MuJoCo's M, bias and passive
    forces give the acceleration (fingers at rest, their accelerations zero)."""
    robot = panda_robot
    dyn = ArmDynamics(robot)
    m, d = _unconstrained(robot)
    full = np.zeros((m.nv, m.nv))
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = rng.uniform(robot.lower, robot.upper)
        qd = rng.uniform(-2.0, 2.0, robot.n)
        tau = rng.uniform(-20.0, 20.0, robot.n)
        _set(robot, d, q, qd)
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        dofs = robot.dof_idx
        rhs = tau - d.qfrc_bias[dofs] + d.qfrc_passive[dofs]
        want = np.linalg.solve(full[np.ix_(dofs, dofs)], rhs)
        np.testing.assert_allclose(np.array(dyn.forward(q, qd, tau)).ravel(), want, rtol=0, atol=TOL)
        # and an inverse/forward round trip closes
        back = np.array(dyn.inverse(q, qd, dyn.forward(q, qd, tau))).ravel()
        np.testing.assert_allclose(back, tau, rtol=0, atol=TOL)


def test_spd_solve_is_a_linear_solve():
    import casadi as ca

    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 5))
    a = a @ a.T + 5 * np.eye(5)
    b = rng.normal(size=5)
    x = ca.SX.sym("x", 5)
    f = ca.Function("f", [x], [spd_solve(ca.SX(a), x)])
    np.testing.assert_allclose(np.array(f(b)).ravel(), np.linalg.solve(a, b), atol=1e-12)


def test_joints_that_move_with_the_arm_but_are_not_held_are_refused():
    """non_arm='free' leaves the 7-DOF arm's fingers to physics: the rigid model cannot freeze them."""
    robot = Robot(asset_path("arm7dof_table.xml"), non_arm="free")
    with pytest.raises(RobotModelError, match="finger_left"):
        ArmDynamics(robot)


def test_gravity_compensation_is_refused(paper_robot):
    link3 = '<body name="link3" pos="0 0 0.30">'
    xml = paper_robot.xml.replace(link3, link3[:-1] + ' gravcomp="1">')
    assert xml != paper_robot.xml
    with pytest.raises(RobotModelError, match="gravcomp"):
        ArmDynamics(Robot(xml=xml))
