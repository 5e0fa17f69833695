import numpy as np
import pytest

from mpc_clone.core.sim import ArmSim


def test_zero_order_hold_period(paper_robot):
    sim = ArmSim(paper_robot, "bias", control_period=0.05)
    assert sim.substeps == 50
    sim.reset(np.zeros(3))
    t0 = sim.data.time
    sim.step(np.zeros(3))
    assert sim.data.time - t0 == pytest.approx(0.05)


def test_bias_mode_holds_a_bent_arm_against_gravity(paper_robot):
    sim = ArmSim(paper_robot, "bias")
    q0 = np.array([0.3, 0.5, 0.8])  # shoulder gravity torque below the 5 N*m limit
    sim.reset(q0)
    for _ in range(20):  # 1 s with u = 0: only the compensation acts
        info = sim.step(np.zeros(3))
    assert info.saturated == 0
    np.testing.assert_allclose(sim.state()[:3], q0, atol=1e-3)


def test_without_compensation_the_arm_falls(paper_robot):
    sim = ArmSim(paper_robot, "bias")
    q0 = np.array([0.0, 0.5, 0.8])
    sim.reset(q0)
    # cancel the bias on purpose: tau = u + bias with u = -bias is zero torque
    for _ in range(10):
        sim.step(-sim.bias())
    assert abs(sim.state()[1] - q0[1]) > 0.05


def test_computed_torque_matches_the_double_integrator(paper_robot):
    """q_dd = u up to dry friction (0.1 N*m / M ~ 0.2 rad/s^2); without M(q) the error is larger."""
    u = np.array([3.0, -2.0, 3.0])  # rad/s^2
    errors = {}
    for mode in ("computed_torque", "bias"):
        sim = ArmSim(paper_robot, mode)
        sim.reset(np.array([0.0, 0.3, 0.3]))
        x = sim.state()
        for _ in range(2):
            info = sim.step(u)
        dt = 0.1
        q_expected = x[:3] + 0.5 * u * dt**2
        errors[mode] = np.abs(sim.state()[:3] - q_expected).max()
        if mode == "computed_torque":
            np.testing.assert_allclose(sim.state()[:3], q_expected, atol=0.5 * 0.25 * dt**2)
            np.testing.assert_allclose(sim.state()[3:], u * dt, atol=0.25 * dt)
            assert info.saturated == 0
    assert errors["bias"] > 2 * errors["computed_torque"]


def test_torques_are_clamped_and_saturation_counted(paper_robot):
    sim = ArmSim(paper_robot, "bias")
    sim.reset(np.zeros(3))
    info = sim.step(np.array([100.0, 0.0, 0.0]))
    assert info.saturated == sim.substeps  # joint 1 clamped at every substep
    assert info.torque[0] == pytest.approx(5.0)


def test_non_finite_control_is_unstable_and_not_applied(paper_robot):
    sim = ArmSim(paper_robot, "bias")
    sim.reset(np.zeros(3))
    before = sim.state()
    info = sim.step(np.array([np.nan, 0.0, 0.0]))
    assert info.unstable
    np.testing.assert_array_equal(sim.state(), before)


def test_torque_bounds_make_feasible_controls(paper_robot):
    """A control at the MPC's upper bound drives every joint to its limit less the margin."""
    for mode in ("bias", "computed_torque"):
        sim = ArmSim(paper_robot, mode)
        sim.reset(np.array([0.2, 1.2, 0.4]), np.array([0.5, -0.5, 0.2]))
        tmap, lo, hi = sim.torque_bounds()
        t = np.eye(3) if tmap is None else tmap
        u = np.linalg.solve(t, hi)
        applied = t @ u + sim.bias()
        if mode == "computed_torque":
            mu = t @ u
            applied += paper_robot.damping * sim.state()[3:] + paper_robot.frictionloss * np.tanh(mu / 0.05)
        np.testing.assert_allclose(applied, paper_robot.torque_limit * (1 - sim.torque_margin), atol=1e-6)


def test_friction_compensation_only_in_computed_torque(paper_robot):
    assert ArmSim(paper_robot, "computed_torque").friction_compensation
    assert not ArmSim(paper_robot, "computed_torque", friction_compensation=False).friction_compensation
    assert not ArmSim(paper_robot, "bias").friction_compensation


def test_unknown_actuation_mode(paper_robot):
    with pytest.raises(ValueError, match="actuation must be one of"):
        ArmSim(paper_robot, "magic")


def _trajectory(sim: ArmSim, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[int, ...]]]:
    states, torques, saturated = [], [], []
    for u in controls:
        info = sim.step(u)
        states.append(sim.state())
        torques.append(info.torque)
        saturated.append(info.saturated_joints)
    return np.array(states), np.array(torques), saturated


@pytest.mark.parametrize("actuation", ["bias", "computed_torque"])
@pytest.mark.parametrize("arm", ["paper_robot", "two_link_robot"])
def test_the_general_substep_loop_gives_the_motor_loops_trajectory(arm, actuation, request):
    # the motor loop is the fast special case of the affine law (core/robot/actuators.py: affine_law);
    # on a motor arm (the 2-link arm has gears 2 and 1) the general loop must give the same trajectory,
    # clamps (controls large enough to saturate) and saturation counts included
    robot = request.getfixturevalue(arm)
    motor, general = ArmSim(robot, actuation=actuation), ArmSim(robot, actuation=actuation)
    general._affine = True  # the general loop on plain motors (what an arm with any servo runs)
    assert not motor._affine and robot.plain_motors
    rng = np.random.default_rng(3)
    scale = 8.0 if actuation == "bias" else 30.0
    controls = rng.normal(0.0, scale, size=(40, robot.n))
    q0 = 0.5 * (robot.lower + robot.upper) + 0.1
    for sim in (motor, general):
        sim.reset(q0, np.full(robot.n, 0.2))
    s_m, t_m, sat_m = _trajectory(motor, controls)
    s_g, t_g, sat_g = _trajectory(general, controls)
    assert sum(map(sum, sat_m)) > 0  # the clamp was exercised
    assert sat_g == sat_m
    np.testing.assert_allclose(s_g, s_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t_g, t_m, rtol=0, atol=1e-12)


def test_the_torque_interval_of_a_force_clamped_servo_is_what_mujoco_can_apply():
    # a position servo far from its set point: every control gives a force beyond forcerange, so the
    # actuator applies exactly the clamped force; the interval is that one value, not an inverted range
    from mpc_clone.core.robot import AffineActuator
    from mpc_clone.core.robot.actuators import affine_law

    servo = AffineActuator(0, "s", "position", 2.0, (100.0, 0.0, 0.0), (0.0, -100.0, 0.0), (-1.0, 1.0), (-50.0, 50.0))
    assert servo.torque_interval(3.0, 0.0) == (-100.0, -100.0)  # force in [-400, -200] clamped to -50, gear 2
    assert servo.torque_interval(0.0, 0.0) == (-100.0, 100.0)  # force in [-100, 100] clamped to +-50
    gain, bias, lo, hi = affine_law(servo.law, 0.25, 0.0)
    assert (gain, bias) == (100.0, -25.0) and (lo, hi) == (-100.0, 100.0)
    tau = 30.0  # the control the simulation applies for a torque inside the interval gives that torque
    ctrl = (tau / servo.gear - bias) / gain
    assert servo.gear * (gain * ctrl + bias) == pytest.approx(tau, abs=1e-12)
    flipped = AffineActuator(0, "m", "motor", -2.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (-1.0, 3.0), (-np.inf, np.inf))
    assert flipped.torque_interval(0.0, 0.0) == (-6.0, 2.0)  # a negative gear flips the interval
