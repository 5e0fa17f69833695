"""A MuJoCo arm: the hinges on the chain to an end-effector site, driven by affine actuators.

Everything is looked up by name; nothing assumes a number of joints. One module per job:

* :mod:`.common` the error type and the defaults (site name, ``home`` keyframe, non-arm modes);
* :mod:`.identity` the model's hash and the asset encoding datasets and checkpoints store;
* :mod:`.mjcf` the shipped arms, a file bundled into one text plus its asset files, compiling;
* :mod:`.actuators` actuator laws (force affine in the control) and their torque intervals;
* :mod:`.discovery` which joints are the arm, which actuators are held, which bodies move;
* :mod:`.kinematics` forward kinematics, Jacobian, joint limits;
* :mod:`.contacts` collision queries on the arm's bodies, the model's own contacts, allowed pairs;
* :mod:`.model` :class:`Robot`, which puts them together.

* **The arm** is, by default, every hinge on the kinematic chain from the world to the
  end-effector site that is driven (joint transmission) by an actuator whose force is affine in
  its control: ``force = gain * ctrl + bias`` with ``gain = g0 + g1 l + g2 v`` and
  ``bias = b0 + b1 l + b2 v`` (MuJoCo's ``motor``, ``position``, ``velocity`` and ``general``
  with fixed/affine gain and bias, no activation dynamics). ``joints=[...]`` names them instead.
  The simulation inverts each actuator's own law to apply the torque the expert wants.
* **Other joints** belong to the simulation: free objects and unactuated props are left to
  physics; actuated joints off the arm (a gripper finger, an unselected chain joint) are *held*
  at their initial position by their own actuator (``non_arm="hold"``, the default) or left to
  physics with zero actuator force (``non_arm="free"``).
* **Home**: a keyframe named ``home`` gives the start pose of the paper protocol, the canonical
  IK start and the pose of everything that is not the arm; without it, q = 0 (within the limits)
  and the model's ``qpos0``.
* **Assets**: a model loaded from a file travels as one MJCF text (``<include>`` merged) plus the
  bytes of every mesh, texture, height field and skin file it uses (``meshdir``/``texturedir``
  resolved and removed; files keyed by their path relative to the model's directory).
  :meth:`Robot.header_attrs` is what datasets and checkpoints store, :meth:`Robot.from_header`
  rebuilds the same model and checks its hash; :attr:`Robot.sha256` covers the text, every asset
  and a non-default arm selection.
"""

from mpc_clone.core.robot.actuators import ACTUATOR_KINDS, AffineActuator, HeldActuator, affine_actuator
from mpc_clone.core.robot.common import (
    DEFAULT_NON_ARM,
    DEFAULT_SITE,
    HOME_KEY,
    NON_ARM_MODES,
    RobotModelError,
    header_text,
)
from mpc_clone.core.robot.discovery import ArmJoint
from mpc_clone.core.robot.identity import (
    ROBOT_ALLOW_CONTACT_KEY,
    ROBOT_HEADER_KEYS,
    decode_assets,
    encode_assets,
    model_sha256,
)
from mpc_clone.core.robot.mjcf import asset_path, paper_arm_path
from mpc_clone.core.robot.model import Robot

__all__ = [
    "ACTUATOR_KINDS",
    "DEFAULT_NON_ARM",
    "DEFAULT_SITE",
    "HOME_KEY",
    "NON_ARM_MODES",
    "ROBOT_ALLOW_CONTACT_KEY",
    "ROBOT_HEADER_KEYS",
    "AffineActuator",
    "ArmJoint",
    "HeldActuator",
    "Robot",
    "RobotModelError",
    "affine_actuator",
    "asset_path",
    "decode_assets",
    "encode_assets",
    "header_text",
    "model_sha256",
    "paper_arm_path",
]
