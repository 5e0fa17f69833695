"""Models people bring: mesh and texture assets, position servos, a table in the scene, stall reasons."""

from __future__ import annotations

import pickle
import struct
import zlib
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from mpc_clone.core.dataset import DatasetError, validate
from mpc_clone.core.errors import InputError
from mpc_clone.core.expert import Expert, run_expert_episode
from mpc_clone.core.generation import PROFILES, generate
from mpc_clone.core.ik import IKResult, IKSolver
from mpc_clone.core.robot import Robot, RobotModelError, asset_path, decode_assets, encode_assets
from mpc_clone.core.sim import ArmSim
from mpc_clone.core.stall import StallParams
from mpc_clone.core.targets import BoxSampler, TargetCheck, check_target, make_sampler, parse_region
from tests.conftest import TWO_LINK_XML

FAST_STALL = StallParams(window=5)


# ---------------------------------------------------------------------- asset files written by the tests
def write_box_stl(path: Path, half: tuple[float, float, float], z0: float = 0.0) -> None:
    """A binary STL box (12 outward triangles) from z0 to z0 + 2 * half[2]."""
    hx, hy, hz = half
    v = [(x, y, z) for x in (-hx, hx) for y in (-hy, hy) for z in (z0, z0 + 2 * hz)]
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1)]
    faces += [(2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    out = bytearray(b"test box".ljust(80) + struct.pack("<I", len(faces)))
    for tri in faces:
        out += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v[i]) for i in tri) + b"\0\0"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(bytes(out))


def write_png(path: Path) -> None:
    """A 2x2 RGB PNG."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    raw = b"\0\xff\0\0\0\xff\0" + b"\0\0\0\xff\xff\xff\xff"
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png)


MESH_ARM = """
<mujoco model="mesh_arm">
  <compiler angle="radian" meshdir="parts/meshes" texturedir="parts/textures"/>
  <option timestep="0.002"/>
  <asset>
    <mesh name="link" file="link.stl"/>
    <texture name="skin" type="2d" file="skin.png"/>
    <material name="painted" texture="skin"/>
  </asset>
  <default><joint armature="0.05" damping="0.3" frictionloss="0.01"/><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <body name="l1" pos="0 0 0.2">
      <joint name="j1" axis="0 0 1" range="-2.5 2.5"/>
      <geom type="mesh" mesh="link" material="painted" euler="0 1.5708 0" mass="0.4"/>
      <body name="l2" pos="0.25 0 0">
        <joint name="j2" axis="0 0 1" range="-2.5 2.5"/>
        <geom type="mesh" mesh="link" euler="0 1.5708 0" mass="0.3"/>
        <site name="ee_site" pos="0.25 0 0"/>
      </body>
    </body>
  </worldbody>
  <include file="servos.xml"/>
</mujoco>
"""
MESH_SERVOS = """
<mujoco><actuator>
  <position joint="j1" kp="30" kv="0.5" gear="2" ctrlrange="-5 5" forcerange="-3 3"/>
  <position joint="j2" kp="20" ctrlrange="-2.5 2.5" forcerange="-2 2"/>
</actuator></mujoco>
"""


@pytest.fixture
def mesh_arm(tmp_path) -> Path:
    write_box_stl(tmp_path / "parts/meshes/link.stl", (0.02, 0.02, 0.125))
    write_png(tmp_path / "parts/textures/skin.png")
    (tmp_path / "servos.xml").write_text(MESH_SERVOS)
    (tmp_path / "arm.xml").write_text(MESH_ARM)
    return tmp_path / "arm.xml"


def test_mesh_arm_travels_with_its_assets(mesh_arm, tmp_path):
    robot = Robot(mesh_arm)
    assert sorted(robot.assets) == ["parts/meshes/link.stl", "parts/textures/skin.png"]
    assert robot.assets["parts/meshes/link.stl"] == (tmp_path / "parts/meshes/link.stl").read_bytes()
    assert "<include" not in robot.xml and "meshdir" not in robot.xml
    q = np.array([0.4, -0.7])
    # a dataset header, a checkpoint's copy of it and a worker's pickle rebuild the same model
    for again in (Robot.from_header(robot.header_attrs()), pickle.loads(pickle.dumps(robot))):
        assert again.sha256 == robot.sha256 and again.n == 2
        np.testing.assert_allclose(again.fk(q), robot.fk(q), atol=1e-12)
    # the hash covers the assets: another mesh is another robot
    write_box_stl(tmp_path / "parts/meshes/link.stl", (0.03, 0.02, 0.125))
    assert Robot(mesh_arm).sha256 != robot.sha256


def test_missing_asset_is_one_clear_error(mesh_arm, tmp_path):
    (tmp_path / "parts/meshes/link.stl").unlink()
    with pytest.raises(RobotModelError, match=r"mesh 'link' uses .*parts/meshes/link\.stl, which does not exist"):
        Robot(mesh_arm)


def test_stored_assets_are_checked(mesh_arm):
    header = Robot(mesh_arm).header_attrs()
    assets = decode_assets(header["robot_assets"])
    with pytest.raises(RobotModelError, match="skin.png.*not among the model's assets"):
        Robot.from_header(
            {**header, "robot_assets": encode_assets({"parts/meshes/link.stl": assets["parts/meshes/link.stl"]})}
        )
    tampered = header["robot_assets"].replace('"sha256": "', '"sha256": "0', 1)
    with pytest.raises(RobotModelError, match="does not match its sha256"):
        Robot.from_header({**header, "robot_assets": tampered})
    other = dict(assets, **{"parts/textures/skin.png": assets["parts/textures/skin.png"] + b"\0"})
    with pytest.raises(RobotModelError, match="does not match its robot_sha256"):
        Robot.from_header({**header, "robot_assets": encode_assets(other)})


def test_old_headers_without_assets_still_read(paper_robot):
    old = {"robot_mjcf": paper_robot.xml, "robot_sha256": paper_robot.sha256, "site": "ee_site", "n_joints": 3}
    assert Robot.from_header(old).sha256 == paper_robot.sha256 == paper_robot.header_attrs()["robot_sha256"]


def test_mesh_dataset_round_trip(mesh_arm, tmp_path):
    robot = Robot(mesh_arm)
    path = tmp_path / "mesh.h5"
    generate(path, 2, seed=0, robot=robot, profile=replace(PROFILES["coverage"], steps=10))
    info = validate(path)
    assert Robot.from_header(info.header).sha256 == robot.sha256 == info.header["robot_sha256"]
    edited = dict(robot.assets, **{"parts/meshes/link.stl": robot.assets["parts/meshes/link.stl"][:-1] + b"\1"})
    with h5py.File(path, "a") as f:  # an edited asset: the file no longer matches its hash
        del f["robot_assets"]
        f.create_dataset("robot_assets", data=np.frombuffer(encode_assets(edited).encode(), dtype=np.uint8))
    with pytest.raises(DatasetError, match="robot_sha256 does not match the stored MJCF and assets"):
        validate(path)


# ---------------------------------------------------------------------- servos
SERVO_ARM = """
<mujoco model="servo_arm">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <default><joint armature="0.02" damping="0.05" frictionloss="0.02"/><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <body name="l1" pos="0 0 0.3">
      <joint name="shoulder" axis="0 1 0" range="-2.5 2.5"/>
      <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02" mass="0.3"/>
      <body name="l2" pos="0.2 0 0">
        <joint name="elbow" axis="0 1 0" range="-2.5 2.5"/>
        <geom type="capsule" fromto="0 0 0 0.15 0 0" size="0.015" mass="0.2"/>
        <site name="ee_site" pos="0.15 0 0"/>
        <body name="finger" pos="0.15 0 0.02">
          <joint name="finger" axis="0 1 0" range="-1 1" damping="0.01"/>
          <geom type="box" size="0.03 0.005 0.005" pos="0.03 0 0" mass="0.05"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="s_shoulder" joint="shoulder" gear="100" kp="0.002" kv="0.0001" ctrlrange="-250 250"
              forcerange="-0.04 0.04" damping="2e-5" armature="2e-6"/>
    <position name="s_elbow" joint="elbow" kp="20" ctrlrange="-2.5 2.5" forcerange="-2 2"/>
    <position name="s_finger" joint="finger" kp="2" dampratio="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def servo_robot(tmp_path_factory) -> Robot:
    path = tmp_path_factory.mktemp("servo") / "servo.xml"
    path.write_text(SERVO_ARM)
    return Robot(path)


def test_servo_arm_is_found_and_its_gearing_applied(servo_robot):
    r = servo_robot
    assert [j.name for j in r.joints] == ["shoulder", "elbow"]  # the finger is off the chain to the site
    assert [a.kind for a in r.actuators] == ["position", "position"] and not r.plain_motors
    np.testing.assert_allclose(r.torque_limit, [4.0, 2.0])  # forcerange x gear
    # actuator damping and armature act at the joint through gear^2
    np.testing.assert_allclose(r.damping, [0.05 + 2e-5 * 100**2, 0.05])
    assert [(h.actuator.name, h.mode) for h in r.held] == [("s_finger", "servo")]


def test_inverted_servos_follow_the_double_integrator(servo_robot):
    sim = ArmSim(servo_robot, "computed_torque")
    q0 = np.array([0.3, -0.5])
    sim.reset(q0)
    u = np.array([2.0, -3.0])
    for _ in range(2):
        info = sim.step(u)
    dt = 0.1
    np.testing.assert_allclose(sim.state()[:2], q0 + 0.5 * u * dt**2, atol=2e-3)
    np.testing.assert_allclose(sim.state()[2:], u * dt, atol=0.03)
    assert info.saturated == 0
    # the finger, not an arm joint, is held where it started by its own servo
    assert abs(sim.data.qpos[2]) < 0.05


def test_servo_torque_bounds_follow_the_state(servo_robot):
    """At rest the shoulder can give +-4 N*m; near its ctrl limit a position servo cannot push on."""
    sim = ArmSim(servo_robot, "bias")
    sim.reset(np.array([0.0, 0.0]))
    lo, hi = sim.torque_interval()
    np.testing.assert_allclose([lo[0], hi[0]], [-4.0, 4.0])
    sim.reset(np.array([0.0, 2.49]))  # elbow 0.01 rad from its ctrlrange edge: kp * 0.01 = 0.2 N*m left
    lo, hi = sim.torque_interval()
    assert hi[1] == pytest.approx(0.2, abs=1e-6) and lo[1] == pytest.approx(-2.0)
    _, b_lo, b_hi = sim.torque_bounds()  # what the MPC sees: inside that interval, less the margin
    bias = sim.bias()
    assert b_hi[1] + bias[1] <= 0.2 and b_lo[1] + bias[1] >= -2.0


def test_servo_arm_expert_reaches(servo_robot):
    expert = Expert(servo_robot)
    sim = ArmSim(servo_robot, "computed_torque")
    target = servo_robot.fk(np.array([0.6, -0.9]))
    traj = run_expert_episode(expert, sim, target, servo_robot.home, steps=40)
    assert traj.final_error < 0.01 and traj.stop_reason == ""
    assert np.all(np.abs(traj.torques) <= servo_robot.torque_limit + 1e-9)


def test_non_invertible_actuators_are_refused_by_name(tmp_path):
    for attrs, why in (('timeconst="0.05"', "activation dynamics"), ("", None)):
        xml = SERVO_ARM.replace('name="s_elbow" joint="elbow"', f'name="s_elbow" joint="elbow" {attrs}')
        path = tmp_path / "arm.xml"
        path.write_text(xml)
        if why is None:
            Robot(path)
        else:
            with pytest.raises(RobotModelError, match=f"actuator 's_elbow' on joint 'elbow'.*{why}"):
                Robot(path)
    damper = SERVO_ARM.replace(
        '<position name="s_elbow" joint="elbow" kp="20" ctrlrange="-2.5 2.5" forcerange="-2 2"/>',
        '<damper name="d_elbow" joint="elbow" kv="1" ctrlrange="0 1"/>',
    )
    path.write_text(damper)
    with pytest.raises(RobotModelError, match="'d_elbow'.*gain is zero at rest"):
        Robot(path)


def test_joint_selection_and_free_non_arm_joints(servo_robot, tmp_path):
    path = tmp_path / "servo.xml"
    path.write_text(SERVO_ARM)
    elbow_only = Robot(path, joints=["elbow"])
    assert [j.name for j in elbow_only.joints] == ["elbow"] and elbow_only.sha256 != servo_robot.sha256
    assert sorted(h.actuator.name for h in elbow_only.held) == ["s_finger", "s_shoulder"]
    again = Robot.from_header(elbow_only.header_attrs())
    assert again.sha256 == elbow_only.sha256 and again.n == 1
    with pytest.raises(RobotModelError, match="does not move the end-effector site"):
        Robot(path, joints=["finger"])
    with pytest.raises(RobotModelError, match="no joint named 'wrist'"):
        Robot(path, joints=["wrist"])
    # held: the unselected shoulder stays up; free: it falls under gravity
    for mode, moves in (("hold", False), ("free", True)):
        r = Robot(path, joints=["elbow"], non_arm=mode)
        sim = ArmSim(r, "computed_torque")
        sim.reset(np.zeros(1))
        for _ in range(6):
            sim.step(np.zeros(1))
        assert (abs(sim.data.qpos[0]) > 0.05) == moves, (mode, sim.data.qpos[0])


# ---------------------------------------------------------------------- a table in the scene
TABLE_ARM = """
<mujoco model="table_arm">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <default><joint armature="0.1" damping="0.5" frictionloss="0.02"/><geom contype="1" conaffinity="1"/></default>
  <worldbody>
    <geom name="table_top" type="box" size="0.3 0.3 0.02" pos="0.5 0 0.2"/>
    <body name="l1" pos="0 0 0.4">
      <joint name="shoulder" axis="0 1 0" range="-2.5 2.5"/>
      <geom name="l1_geom" type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="0.5"/>
      <body name="l2" pos="0.3 0 0">
        <joint name="elbow" axis="0 1 0" range="-2.5 2.5"/>
        <geom name="l2_geom" type="capsule" fromto="0 0 0 0.25 0 0" size="0.02" mass="0.3"/>
        <site name="ee_site" pos="0.25 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" ctrlrange="-20 20"/>
    <motor joint="elbow" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def table_robot(tmp_path_factory) -> Robot:
    path = tmp_path_factory.mktemp("table") / "table.xml"
    path.write_text(TABLE_ARM)
    return Robot(path)


def test_sampler_rejects_targets_in_contact(table_robot):
    r, ik = table_robot, IKSolver(table_robot)
    assert r.can_collide
    # the tip pressed 3 cm into the table top (z = 0.22) is refused; the same point higher up is kept
    _, why = check_target(ik, np.array([0.5, 0.0, 0.19]), TargetCheck())
    assert why == "contact"
    _, why = check_target(ik, np.array([0.5, 0.0, 0.30]), TargetCheck())
    assert why is None
    sampler = BoxSampler(ik, (0.25, 0.0, 0.10), (0.55, 0.0, 0.45))  # the arm's plane, reaching into the table
    rng = np.random.default_rng(0)
    rejected = 0
    for _ in range(15):
        t = sampler.sample(rng)
        rejected += t.rejected.get("contact", 0) + t.rejected.get("path", 0)
        assert not r.contacts_at(t.ik.q, 0.005) and np.linalg.norm(r.fk(t.ik.q) - t.position) < 1e-4
    assert rejected > 0


def test_random_starts_avoid_contact(table_robot):
    from mpc_clone.core.episodes import make_episode

    sampler = make_sampler("box:0.2,0.5,0,0,0.3,0.5", IKSolver(table_robot))
    for i in range(8):
        spec = make_episode(table_robot, sampler, 0, i, initial="random")
        assert not table_robot.contacts_at(spec.q0)


def test_regions_parse_and_refuse_nonsense():
    assert parse_region("cylinder:0.2,0.4,0.1,0.3") == ("cylinder", (0.2, 0.4, 0.1, 0.3))
    assert parse_region("box:0,1,0,1,0,1")[0] == "box"
    for bad in ("box:1,0,0,1,0,1", "cylinder:1,2", "sphere:1", "box:a,b,c,d,e,f"):
        with pytest.raises(InputError):
            parse_region(bad)


# ---------------------------------------------------------------------- the expert says why it stopped
def _run(robot, q_des, target=None, steps=40, actuation="computed_torque", q0=None):
    expert, sim = Expert(robot), ArmSim(robot, actuation)
    target = robot.fk(q_des) if target is None else target
    ik = IKResult(q=np.asarray(q_des, float), converged=True, residual=0.0, iterations=0)
    q0 = robot.home if q0 is None else q0
    return run_expert_episode(expert, sim, target, q0, steps=steps, ik=ik, stall=FAST_STALL)


def test_stall_blocked_by_contact(table_robot):
    traj = _run(table_robot, np.array([0.9, 0.3]), q0=np.array([-0.2, 0.0]))  # the tip would go through the table
    assert traj.stop_reason == "contact" and len(traj) < 40
    assert "table_top" in traj.stop_detail and "l2_geom (l2)" in traj.stop_detail


def test_stall_at_a_joint_limit(two_link_robot):
    traj = _run(two_link_robot, np.array([3.0, 0.5]))  # beyond the shoulder's 2.5 rad limit
    assert traj.stop_reason == "joint_limit" and "shoulder at its upper limit" in traj.stop_detail


def test_stall_torque_saturated(tmp_path):
    xml = TABLE_ARM.replace('ctrlrange="-20 20"', 'ctrlrange="-0.3 0.3"').replace(
        '<geom name="table_top"', '<geom name="table_top" contype="0" conaffinity="0"'
    )
    path = tmp_path / "weak.xml"
    path.write_text(xml)
    robot = Robot(path)  # 0.3 N*m cannot hold the arm level against ~2 N*m of gravity
    traj = _run(robot, np.array([0.0, 0.0]), q0=np.array([1.2, 0.0]), steps=60)
    assert traj.stop_reason == "torque_saturated" and "shoulder" in traj.stop_detail


def test_stall_ik_unreachable(two_link_robot):
    expert, sim = Expert(two_link_robot), ArmSim(two_link_robot)
    traj = run_expert_episode(expert, sim, np.array([2.0, 0.0, 0.2]), two_link_robot.home, steps=40, stall=FAST_STALL)
    assert traj.stop_reason == "ik_unreachable" and "IK residual" in traj.stop_detail


def test_stall_mpc_infeasible(tmp_path):
    path = tmp_path / "sticky.xml"
    path.write_text(TWO_LINK_XML.replace('frictionloss="0.02"', 'frictionloss="5"'))
    robot = Robot(path, site="tip")  # friction above the torque limits: no control is feasible
    traj = _run(robot, np.array([0.8, 0.4]), steps=20)
    assert traj.stop_reason == "mpc_infeasible" and not traj.solved.any()


def test_a_causeless_stall_does_not_hide_a_later_contact(table_robot):
    # stalled without a cause first (up in the air, no progress), then pressed into the table and
    # still not progressing: the reason is the contact, at the step it was found
    import mujoco

    from mpc_clone.core.sim import StepInfo
    from mpc_clone.core.stall import EpisodeMonitor

    robot, free_q, touch_q = table_robot, np.array([-0.5, 0.0]), np.array([0.4, 0.0])
    assert not robot.contacts_at(free_q) and robot.contacts_at(touch_q)
    q_des = 0.5 * (free_q + touch_q)  # as far from either pose: no joint-space progress between them
    data = mujoco.MjData(robot.model)

    def pose(q):
        data.qpos[:] = robot.qpos_home
        data.qpos[robot.qpos_idx] = q
        mujoco.mj_forward(robot.model, data)  # collision detection included

    monitor = EpisodeMonitor(robot, q_des, True, 0.0, FAST_STALL, substeps=1)
    info = StepInfo(torque=np.zeros(2), saturated=0, unstable=False, saturated_joints=(0, 0))
    pose(free_q)
    flags = [monitor.update(t, 0.3, data, info, True) for t in range(8)]
    assert flags.index(True) == FAST_STALL.window and sum(flags) == 1 and monitor.stall.reason == "no_progress"
    pose(touch_q)
    flags = [monitor.update(t, 0.3, data, info, True) for t in range(8, 12)]
    assert flags == [True, False, False, False]  # found once; a stall with a cause is final
    assert (monitor.stall.reason, monitor.stall.step) == ("contact", 8) and "table_top" in monitor.stall.detail
    assert monitor.result(0.3, data).reason == "contact"
    pose(free_q)  # leaving the table later does not turn the contact back into no progress
    assert not monitor.update(12, 0.3, data, info, True) and monitor.result(0.3, data).reason == "contact"


def test_reasons_reach_the_evaluation_json(two_link_robot):
    from mpc_clone.core.evaluation import EvalConfig, evaluate

    class Idle:  # a policy that never moves: every episode stalls
        observation, name = "joint_target", "idle"

        def __call__(self, obs):
            return np.zeros((len(obs), 2))

    res = evaluate(two_link_robot, lambda r: Idle(), EvalConfig(episodes=2, steps=30), "idle", latency_decisions=0)
    s = res.summary
    assert sum(s["stop_reasons"].values()) == sum(e.final_error >= 0.01 for e in res.episodes) > 0
    assert s["target_rejection"]["kept"] == 2 and s["target_rejection"]["draws"] >= 2
    assert all(e.stop_reason for e in res.episodes if e.final_error >= 0.01)


def test_shipped_arms_load():
    panda = Robot(asset_path("arm7dof_table.xml"))
    assert panda.n == 7 and panda.can_collide and not panda.contacts_at(panda.home, 0.005)
    servo = Robot(asset_path("servo6dof/arm.xml"))
    assert servo.n == 5 and len(servo.assets) == 7 and [h.actuator.name for h in servo.held] == ["gripper_servo"]
    assert not servo.contacts_at(servo.home, 0.005)
