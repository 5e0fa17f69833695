"""Contacts that belong to the model: a turret sitting on its base, MJCF <exclude>, --allow-contact,
and rejection summaries that name the contact pairs (core/robot/contacts.py, core/targets.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_clone.core.ik import IKSolver
from mpc_clone.core.robot import Robot, RobotModelError
from mpc_clone.core.targets import (
    BoxSampler,
    JointSpaceSampler,
    UnreachableTargetError,
    reason_text,
    rejection_summary,
)
from mpc_clone.workflows.cli import main

# a 3-DOF arm whose turret cylinder sits on the pedestal cylinder (1 mm into it: the two geoms
# touch at every configuration); the links collide with an optional wall (WALL) only
ARM = """<mujoco model="turret_arm">
  <compiler angle="radian"/>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <default>
    <joint armature="0.5" frictionloss="0.1"/>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="pedestal" pos="0 0 0">
      <geom name="pedestal_geom" type="cylinder" size="0.08 0.05" pos="0 0 0.05" contype="1" conaffinity="1"/>
    </body>
    {wall}
    <body name="turret" pos="0 0 0.099">
      <joint name="joint1" type="hinge" axis="0 0 1" range="-3.14 3.14" limited="true" damping="2"/>
      <geom name="turret_geom" type="cylinder" size="0.06 0.1" pos="0 0 0.1" mass="1" contype="1" conaffinity="1"/>
      <body name="link2" pos="0 0 0.2">
        <joint name="joint2" type="hinge" axis="0 1 0" range="-1.57 1.57" limited="true" damping="1.5"/>
        <geom name="link2_geom" type="capsule" fromto="0 0 0 0 0 0.30" size="0.04" mass="0.8" contype="2"/>
        <body name="link3" pos="0 0 0.30">
          <joint name="joint3" type="hinge" axis="0 1 0" range="-2.0 2.0" limited="true" damping="1"/>
          <geom name="link3_geom" type="capsule" fromto="0 0 0 0 0 0.25" size="0.035" mass="0.5" contype="2"/>
          <body name="end_effector" pos="0 0 0.25">
            <geom name="ee_geom" type="sphere" size="0.04" mass="0.1" contype="2"/>
            <site name="ee_site" pos="0 0 0" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  {contact}
  <actuator>
    <motor name="motor1" joint="joint1" gear="1" ctrlrange="-5 5" ctrllimited="true"/>
    <motor name="motor2" joint="joint2" gear="1" ctrlrange="-5 5" ctrllimited="true"/>
    <motor name="motor3" joint="joint3" gear="1" ctrlrange="-5 5" ctrllimited="true"/>
  </actuator>
</mujoco>
"""
# a wall the links (contype 2) hit on the +x side: a fixed body, not touching at home
WALL = '<body name="wall" pos="0.35 0 0.4">'
WALL += '<geom name="wall_geom" type="box" size="0.1 0.6 0.4" conaffinity="2"/></body>'
EXCLUDE = '<contact><exclude body1="pedestal" body2="turret"/></contact>'
TOUCHING = ("pedestal_geom (pedestal) / turret_geom (turret)", "turret_geom (turret) / pedestal_geom (pedestal)")


def _arm(tmp_path, wall: bool = False, exclude: bool = False):
    path = tmp_path / f"turret{'_wall' if wall else ''}{'_excl' if exclude else ''}.xml"
    path.write_text(ARM.format(wall=WALL if wall else "", contact=EXCLUDE if exclude else ""))
    return path


def _name(robot: Robot, pair: tuple[int, int]) -> str:
    return robot.contact_name(*pair)


def test_a_turret_on_its_base_is_the_models_own_contact(tmp_path):
    robot = Robot(_arm(tmp_path))
    assert robot.can_collide
    raw = robot.contacts_at(robot.home, ignore=False)
    assert raw and {robot.body_pair(g1, g2) for g1, g2, _ in raw} <= {"pedestal/turret", "turret/pedestal"}
    assert [robot.body_pair(*p) for p in robot.model_contacts] in (["pedestal/turret"], ["turret/pedestal"])
    note = robot.model_contact_note()
    assert note is not None and ("turret_geom (turret)" in note and "pedestal_geom (pedestal)" in note)
    # left out of the checks: nothing touches at home, targets are found with no contact rejection
    assert robot.contacts_at(robot.home) == [] and robot.contacts_at(robot.home, 0.005) == []
    sampler = JointSpaceSampler(IKSolver(robot))
    rng = np.random.default_rng(0)
    targets = [sampler.sample(rng) for _ in range(5)]
    assert all("contact" not in t.rejected and "path" not in t.rejected for t in targets)
    # a sampled contact (an obstacle met at some configurations only) is not the model's own
    walled = Robot(_arm(tmp_path, wall=True))
    assert [walled.body_pair(*p) for p in walled.model_contacts] == [robot.body_pair(*robot.model_contacts[0])]


def test_mjcf_exclude_is_honoured(tmp_path):
    robot = Robot(_arm(tmp_path, exclude=True))
    # MuJoCo drops the excluded pair from collision detection; the checks read its contact list
    assert robot.contacts_at(robot.home, 0.01, ignore=False) == []
    assert robot.model_contacts == () and robot.model_contact_note() is None


def test_allow_contact_pairs_are_ignored_and_recorded(tmp_path):
    path = _arm(tmp_path, wall=True)
    plain = Robot(path)
    assert "robot_allow_contact" not in plain.header_attrs()
    q = np.array([0.0, 1.2, 0.0])  # leaning into the wall
    hits = plain.contacts_at(q)
    assert hits and {plain.body_pair(g1, g2) for g1, g2, _ in hits} & {"wall/link3", "link3/wall", "wall/link2",
                                                                       "link2/wall", "wall/end_effector",
                                                                       "end_effector/wall"}
    bodies = sorted({plain.body_pair(g1, g2) for g1, g2, _ in hits})
    allow = [tuple(b.split("/")) for b in bodies]
    allowed = Robot(path, allow_contact=allow)
    assert allowed.contacts_at(q) == [] and allowed.contacts_at(q, ignore=False)
    assert allowed.sha256 != plain.sha256
    head = allowed.header_attrs()
    again = Robot.from_header(head)
    assert again.allow_contact == allowed.allow_contact and again.sha256 == allowed.sha256
    assert "allowed (--allow-contact)" in (allowed.model_contact_note() or "")
    with pytest.raises(RobotModelError, match="no body named 'nope'"):
        Robot(path, allow_contact=[("turret", "nope")])


@pytest.mark.parametrize(
    "flag, message",
    [("turret:nope", "--allow-contact: MJCF"), ("turret", "--allow-contact 'turret': give two body names")],
)
def test_allow_contact_bad_body_is_one_error_naming_the_flag(tmp_path, capsys, flag, message):
    out = tmp_path / "d.h5"
    argv = ["generate", "--robot", str(_arm(tmp_path)), "--allow-contact", flag, "--out", str(out)]
    assert main([*argv, "--episodes", "1", "--seed", "0"]) == 2
    text = capsys.readouterr().out
    assert message in " ".join(text.split()) and "Traceback" not in text
    assert not out.exists()


def test_rejection_summary_and_failure_name_the_pairs(tmp_path):
    robot = Robot(_arm(tmp_path, wall=True))
    sampler = JointSpaceSampler(IKSolver(robot))
    rng = np.random.default_rng(1)
    targets = [sampler.sample(rng) for _ in range(30)]
    summary = rejection_summary((t.draws, t.rejected, t.rejected_pairs) for t in targets)
    assert summary["by_reason"].get("contact", 0) + summary["by_reason"].get("path", 0) > 0
    pairs = {p for by in summary["by_pair"].values() for p in by}
    assert pairs and all("wall" in p for p in pairs)
    text = reason_text(summary["by_reason"], summary["by_pair"])
    assert "wall" in text and "contact" in text
    for reason, by in summary["by_pair"].items():
        assert sum(by.values()) <= summary["by_reason"][reason]
    # two-element items (records without pairs) summarise as before, without by_pair
    assert "by_pair" not in rejection_summary((t.draws, t.rejected) for t in targets)
    # a box inside the wall: every reachable point is rejected by the wall; the message names the pair
    box = BoxSampler(IKSolver(robot), (0.30, -0.1, 0.3), (0.34, 0.1, 0.4), max_tries=15)
    with pytest.raises(UnreachableTargetError) as err:
        box.sample(np.random.default_rng(0))
    msg = str(err.value)
    assert "wall" in msg and "--allow-contact" in msg and ("--allow-contact wall:" in msg or ":wall" in msg)


def test_touching_arm_runs_generate_fit_evaluate(tmp_path, capsys):
    from mpc_clone.workflows.train import config_path
    from tests.conftest import TINY_FIT

    arm, data = str(_arm(tmp_path)), tmp_path / "d.h5"
    gen = ["generate", "--robot", arm, "--out", str(data), "--episodes", "6", "--seed", "0", "--steps", "40"]
    assert main([*gen, "--workers", "1"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert sum(out.count(t) for t in TOUCHING) == 1 and "targets:" in out, out
    root, uri = tmp_path / "ck", f"sqlite:///{tmp_path}/mlflow.db"
    fit = ["fit", "--config", config_path("mlp_small"), "--data.path", str(data), "--checkpoint.root", str(root)]
    assert main([*fit, "--trainer.logger.init_args.tracking_uri", uri, *TINY_FIT]) == 0
    capsys.readouterr()
    ckpt = next(root.glob("**/best*.ckpt"))
    assert main(["evaluate", "--policy", str(ckpt), "--episodes", "2", "--steps", "40", "--workers", "1"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert sum(out.count(t) for t in TOUCHING) == 1, out


def test_allowed_pairs_travel_with_the_data_and_name_a_mismatch(tmp_path, capsys):
    from mpc_clone.core.dataset import validate
    from mpc_clone.core.robot_diff import describe_difference

    arm, data = str(_arm(tmp_path, wall=True)), tmp_path / "w.h5"
    gen = ["generate", "--robot", arm, "--out", str(data), "--episodes", "2", "--seed", "0", "--steps", "10"]
    assert main([*gen, "--workers", "1", "--allow-contact", "wall:link3", "--allow-contact", "link3:wall"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "allowed (--allow-contact): link3:wall" in out
    named = out.split("targets:")[1]  # the generate summary names the pairs that rejected draws
    assert "end_effector/wall" in named
    head = validate([data]).header  # its robot_sha256 is checked against the recomputed one
    robot = Robot.from_header(head)
    assert robot.allow_contact == (("link3", "wall"),) and robot.sha256 == head["robot_sha256"]
    assert describe_difference(robot, Robot(arm)) == ["allowed contacts (--allow-contact) link3:wall vs none"]
    assert main(["check", str(data)]) == 0
    assert "end_effector/wall" in capsys.readouterr().out  # read back from the episodes' attributes


def test_the_demo_takes_allow_contact_and_refuses_a_bad_pair_before_any_work(tmp_path, capsys):
    """`demo --allow-contact`: the pairs reach the robot the demo builds; a bad one is one line."""
    from mpc_clone.workflows.demo import DemoSettings

    path = _arm(tmp_path, wall=True)
    robot = DemoSettings(robot=str(path), data=str(tmp_path / "d.h5"), allow_contact=["wall:link3"]).check()
    assert robot.allow_contact == (("link3", "wall"),)
    argv = ["demo", "--robot", str(path), "--allow-contact", "wall:nope", "--data", str(tmp_path / "x.h5")]
    assert main(argv) == 2
    text = " ".join(capsys.readouterr().out.split())
    assert "--allow-contact: MJCF" in text and "Traceback" not in text and not (tmp_path / "x.h5").exists()
