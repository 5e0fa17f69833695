"""core/robot_diff.py: what differs between two arms, in words."""

from __future__ import annotations

from mpc_clone.core.robot import Robot, asset_path, paper_arm_path
from mpc_clone.core.robot_diff import describe_difference, summary

XML = paper_arm_path().read_text()


def _variant(old: str, new: str) -> Robot:
    assert old in XML
    return Robot(xml=XML.replace(old, new))


def test_the_same_arm_has_no_difference(paper_robot):
    assert describe_difference(paper_robot, Robot()) == []


def test_another_arm_differs_in_its_joints_first(paper_robot):
    diff = describe_difference(paper_robot, Robot(asset_path("arm7dof_table.xml")))
    assert diff[0].startswith("joints: 3 (joint1, joint2, joint3) vs 7 (joint1,")
    assert "and " in summary(diff, limit=2) and summary(diff, limit=2).count(";") == 2


def test_link_lengths_masses_actuators_and_ranges(paper_robot):
    longer = _variant('<body name="end_effector" pos="0 0 0.25">', '<body name="end_effector" pos="0 0 0.35">')
    assert describe_difference(paper_robot, longer) == ["body end_effector position (0, 0, 0.25) vs (0, 0, 0.35) m"]
    heavier = _variant('size="0.035" mass="0.5"', 'size="0.035" mass="0.6"')
    assert any(d.startswith("body link3 mass 0.5 vs 0.6 kg") for d in describe_difference(paper_robot, heavier))
    weaker = _variant('<motor name="motor3" joint="joint3" gear="1" ctrlrange="-5 5"',
                      '<motor name="motor3" joint="joint3" gear="1" ctrlrange="-4 4"')  # fmt: skip
    assert describe_difference(paper_robot, weaker) == [
        "actuator of joint3 ctrlrange (-5, 5) vs (-4, 4)",
        "actuator of joint3 torque limit 5 vs 4",
    ]
    narrower = _variant('range="-2.0 2.0"', 'range="-1.5 1.5"')
    assert describe_difference(paper_robot, narrower) == ["joint joint3 range (-2, 2) vs (-1.5, 1.5) rad"]


def test_a_difference_elsewhere_is_still_named(paper_robot):
    recoloured = _variant('rgba="0.9 0.3 0.2 1"', 'rgba="0.9 0.3 0.3 1"')
    assert recoloured.sha256 != paper_robot.sha256
    assert describe_difference(paper_robot, recoloured) == [
        "elsewhere in the MJCF (geometry, contacts, options or assets: the robot hashes differ)"
    ]
