import numpy as np
import pytest

from mpc_clone.core.robot import Robot, RobotModelError
from tests.conftest import TWO_LINK_XML


def test_paper_arm_facts(paper_robot):
    r = paper_robot
    assert r.n == 3
    assert [j.name for j in r.joints] == ["joint1", "joint2", "joint3"]
    np.testing.assert_allclose(r.lower, [-3.14, -1.57, -2.0])
    np.testing.assert_allclose(r.upper, [3.14, 1.57, 2.0])
    np.testing.assert_allclose(r.torque_limit, [5, 5, 5])
    np.testing.assert_allclose(r.damping, [2, 1.5, 1])
    assert r.timestep == pytest.approx(0.001)
    np.testing.assert_allclose(r.fk(np.zeros(3)), [0, 0, 0.95], atol=1e-12)
    # shoulder at pi/2 lays the arm along +x at the shoulder height (0.40 m)
    np.testing.assert_allclose(r.fk(np.array([0, np.pi / 2, 0])), [0.55, 0, 0.40], atol=1e-9)


def test_two_link_is_found_by_name_not_index(two_link_robot):
    r = two_link_robot
    assert r.n == 2
    # the actuators are declared elbow-first; the arm order follows the joints, and gear is applied
    assert [j.name for j in r.joints] == ["shoulder", "elbow"]
    np.testing.assert_allclose(r.torque_limit, [3.0, 2.0])
    # the free prop is part of the simulation, not of the arm state
    assert r.model.nq == 2 + 7
    np.testing.assert_allclose(r.fk(np.zeros(2)), [0.55, 0, 0.2], atol=1e-12)


@pytest.mark.parametrize("robot_name", ["paper_robot", "two_link_robot"])
def test_jacobian_matches_finite_differences(robot_name, request):
    r = request.getfixturevalue(robot_name)
    rng = np.random.default_rng(3)
    q = rng.uniform(r.lower * 0.8, r.upper * 0.8)
    _, jac = r.jacobian(q)
    eps = 1e-6
    fd = np.stack([(r.fk(q + eps * e) - r.fk(q - eps * e)) / (2 * eps) for e in np.eye(r.n)], axis=1)
    np.testing.assert_allclose(jac, fd, atol=1e-6)


def test_missing_site_is_named(two_link_path):
    with pytest.raises(RobotModelError, match="no site named 'ee_site'.*tip"):
        Robot(two_link_path)  # default site name


def test_unactuated_hinge_on_the_chain(tmp_path):
    xml = TWO_LINK_XML.replace('<motor name="m_elbow" joint="elbow" gear="2" ctrlrange="-1 1"/>', "")
    path = tmp_path / "bad.xml"
    path.write_text(xml)
    with pytest.raises(RobotModelError, match="hinge 'elbow'.*no actuator"):
        Robot(path, site="tip")


def test_unparsable_and_missing_files(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(RobotModelError, match="cannot parse MJCF"):
        Robot(bad)
    with pytest.raises(RobotModelError, match="not found"):
        Robot(tmp_path / "nope.xml")


def test_no_actuator_at_all(tmp_path):
    xml = (
        "<mujoco><worldbody><body><joint type='hinge'/><geom size='.1'/>"
        "<site name='ee_site'/></body></worldbody></mujoco>"
    )
    path = tmp_path / "nomotor.xml"
    path.write_text(xml)
    with pytest.raises(RobotModelError, match="no actuator"):
        Robot(path)


def test_hash_is_of_the_mjcf_text(paper_robot):
    again = Robot(xml=paper_robot.xml)
    assert again.sha256 == paper_robot.sha256 and len(again.sha256) == 64


def test_included_files_travel_with_the_text(tmp_path, paper_robot):
    import numpy as np

    src = paper_robot.xml
    start, end = src.index("<actuator>"), src.index("</actuator>") + len("</actuator>")
    (tmp_path / "actuators.xml").write_text("<mujoco>" + src[start:end] + "</mujoco>")
    (tmp_path / "arm.xml").write_text(src[:start] + '<include file="actuators.xml"/>' + src[end:])
    robot = Robot(tmp_path / "arm.xml")
    again = Robot(xml=robot.xml)  # what a worker, a dataset or a checkpoint rebuilds
    assert again.n == 3 and "<include" not in robot.xml
    q = np.array([0.3, 0.5, -0.4])
    np.testing.assert_allclose(again.fk(q), paper_robot.fk(q), atol=1e-9)
    np.testing.assert_allclose(again.torque_limit, paper_robot.torque_limit)
