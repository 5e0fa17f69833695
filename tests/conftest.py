"""Shared fixtures: the paper's arm, a 2-link planar arm written to a temporary MJCF."""

from __future__ import annotations

from pathlib import Path

import pytest

from mpc_clone.core.robot import Robot

TWO_LINK_XML = """
<mujoco model="two_link">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <default>
    <joint armature="0.1" damping="0.5" frictionloss="0.02"/>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="l1" pos="0 0 0.2">
      <joint name="shoulder" type="hinge" axis="0 0 1" range="-2.5 2.5" limited="true"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="0.5"/>
      <body name="l2" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" range="-2.5 2.5" limited="true"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" mass="0.3"/>
        <site name="tip" pos="0.25 0 0"/>
      </body>
    </body>
    <body name="prop" pos="1 1 0.1"><freejoint/><geom type="box" size="0.05 0.05 0.05" mass="0.2"/></body>
  </worldbody>
  <actuator>
    <motor name="m_elbow" joint="elbow" gear="2" ctrlrange="-1 1"/>
    <motor name="m_shoulder" joint="shoulder" gear="1" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="session")
def paper_robot() -> Robot:
    return Robot()


@pytest.fixture(scope="session")
def two_link_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("mjcf") / "two_link.xml"
    path.write_text(TWO_LINK_XML)
    return path


@pytest.fixture(scope="session")
def two_link_robot(two_link_path) -> Robot:
    return Robot(two_link_path, site="tip")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, paper_robot) -> Path:
    """20 coverage episodes x 30 steps of the paper's arm (about 1 s to make)."""
    from dataclasses import replace

    from mpc_clone.core.generation import PROFILES, generate

    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    generate(path, 20, seed=0, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=30))
    return path
