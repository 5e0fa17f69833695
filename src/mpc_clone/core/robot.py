"""A MuJoCo arm: the hinge joints driven by ``motor`` actuators plus an end-effector site.

Everything is looked up by name; nothing assumes a number of joints. Other joints in the model
(free objects, props on slides) belong to the simulation, not to the arm's state.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from mpc_clone.core.errors import InputError

DEFAULT_SITE = "ee_site"


class RobotModelError(InputError):
    """The MJCF cannot be used as an arm (does not parse, no site, unactuated hinge, ...)."""


def _self_contained_xml(model: mujoco.MjModel, path: Path) -> str:
    """The model as one MJCF text (``<include>`` files merged), so that workers, datasets and
    checkpoints can rebuild it from text alone; its sha256 then covers the included files too."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "model.xml"
        mujoco.mj_saveLastXML(str(out), model)
        xml = out.read_text()
    try:
        mujoco.MjModel.from_xml_string(xml)
    except Exception as exc:
        raise RobotModelError(
            f"MJCF {path} uses files (meshes, textures) that cannot travel as text: {exc}; "
            "inline them or use primitive geoms"
        ) from exc
    return xml


def paper_arm_path() -> Path:
    """Path of the paper's 3-DOF arm MJCF shipped inside the package."""
    return Path(str(resources.files("mpc_clone.core") / "assets" / "arm3dof.xml"))


@dataclass(frozen=True)
class ArmJoint:
    """One actuated hinge of the arm."""

    name: str
    joint_id: int
    qpos_adr: int
    dof_adr: int
    actuator_id: int
    gear: float
    lower: float
    upper: float
    torque_limit: float  # symmetric bound |tau| <= torque_limit in N*m at the joint
    damping: float
    frictionloss: float


class Robot:
    """An arm loaded from MJCF.

    Args:
        path: MJCF file; the paper's arm when ``None``.
        site: name of the end-effector site.
        xml: MJCF text instead of a path (the dataset stores the MJCF text it was made with).
    """

    def __init__(self, path: str | Path | None = None, site: str = DEFAULT_SITE, xml: str | None = None):
        if xml is None:
            path = Path(path) if path is not None else paper_arm_path()
            if not path.is_file():
                raise RobotModelError(f"robot MJCF not found: {path}")
            source = str(path)
            try:
                model = mujoco.MjModel.from_xml_path(str(path))
            except Exception as exc:  # mujoco raises ValueError with the parser's message
                raise RobotModelError(f"cannot parse MJCF {path}: {exc}") from exc
            xml = path.read_text()
            if "<include" in xml:
                xml = _self_contained_xml(model, path)
        else:
            source = "<xml string>"
            try:
                model = mujoco.MjModel.from_xml_string(xml)
            except Exception as exc:
                raise RobotModelError(f"cannot parse MJCF {source}: {exc}") from exc
        self.xml = xml
        self.source = source
        self.model = model
        self.site_name = site
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        if self.site_id < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise RobotModelError(f"MJCF {source} has no site named {site!r} (sites: {names or 'none'})")
        self.joints = self._discover_joints()
        self.n = len(self.joints)
        self.qpos_idx = np.array([j.qpos_adr for j in self.joints])
        self.dof_idx = np.array([j.dof_adr for j in self.joints])
        self.act_idx = np.array([j.actuator_id for j in self.joints])
        self.gear = np.array([j.gear for j in self.joints])
        self.lower = np.array([j.lower for j in self.joints])
        self.upper = np.array([j.upper for j in self.joints])
        self.torque_limit = np.array([j.torque_limit for j in self.joints])
        self.damping = np.array([j.damping for j in self.joints])
        self.frictionloss = np.array([j.frictionloss for j in self.joints])
        self.timestep = float(model.opt.timestep)
        self.sha256 = hashlib.sha256(xml.encode()).hexdigest()
        self._scratch = mujoco.MjData(model)

    def __reduce__(self):
        """Pickle as the model text (workers rebuild the same model; MjModel/MjData stay local)."""
        return (Robot, (None, self.site_name, self.xml))

    # ------------------------------------------------------------------ discovery
    def _discover_joints(self) -> list[ArmJoint]:
        m = self.model
        motor_of_joint: dict[int, int] = {}
        for a in range(m.nu):
            if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
                continue
            # a motor: direct force, no activation dynamics, gain on ctrl only (gainprm[0], no bias)
            is_motor = (
                m.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_NONE
                and m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
                and m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
            )
            if is_motor:
                j = int(m.actuator_trnid[a, 0])
                if j in motor_of_joint:
                    raise RobotModelError(f"joint {m.joint(j).name!r} is driven by two motors")
                motor_of_joint[j] = a
        hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        arm: list[ArmJoint] = []
        for j in hinges:
            if j not in motor_of_joint:
                continue
            a = motor_of_joint[j]
            name = m.joint(j).name or f"joint#{j}"
            gear = float(m.actuator_gear[a, 0]) * float(m.actuator_gainprm[a, 0])
            if m.jnt_limited[j]:
                lo, hi = (float(v) for v in m.jnt_range[j])
            else:
                lo, hi = -np.pi, np.pi
            if m.actuator_ctrllimited[a]:
                c_lo, c_hi = (float(v) for v in m.actuator_ctrlrange[a])
                limit = min(abs(c_lo), abs(c_hi)) * abs(gear)
            else:
                limit = np.inf
            if m.actuator_forcelimited[a]:
                f_lo, f_hi = (float(v) for v in m.actuator_forcerange[a])
                limit = min(limit, min(abs(f_lo), abs(f_hi)) * abs(m.actuator_gear[a, 0]))
            arm.append(
                ArmJoint(
                    name=name,
                    joint_id=j,
                    qpos_adr=int(m.jnt_qposadr[j]),
                    dof_adr=int(m.jnt_dofadr[j]),
                    actuator_id=a,
                    gear=gear,
                    lower=lo,
                    upper=hi,
                    torque_limit=float(limit),
                    damping=float(m.dof_damping[m.jnt_dofadr[j]]),
                    frictionloss=float(m.dof_frictionloss[m.jnt_dofadr[j]]),
                )
            )
        if not arm:
            raise RobotModelError(f"MJCF {self.source} has no hinge joint driven by a motor actuator")
        # an unactuated hinge between actuated ones breaks the kinematic chain of the arm
        for j in hinges:
            if j in motor_of_joint:
                continue
            body = int(m.jnt_bodyid[j])
            if self._on_arm_chain(body):
                raise RobotModelError(
                    f"hinge {m.joint(j).name!r} on the arm's chain has no motor actuator "
                    "(every arm hinge must be driven by a motor)"
                )
        return arm

    def _on_arm_chain(self, body: int) -> bool:
        """True when ``body`` lies between the world and the end-effector site."""
        m = self.model
        b = int(m.site_bodyid[self.site_id])
        while b > 0:
            if b == body:
                return True
            b = int(m.body_parentid[b])
        return False

    # ------------------------------------------------------------------ kinematics
    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-effector position (3,) for joint angles ``q`` (n,)."""
        d = self._scratch
        d.qpos[:] = self.model.qpos0
        d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.site_id].copy()

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), positional Jacobian (3, n)) of the end-effector at ``q``."""
        d = self._scratch
        d.qpos[:] = self.model.qpos0
        d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        jacp = np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, d, jacp, None, self.site_id)
        return d.site_xpos[self.site_id].copy(), jacp[:, self.dof_idx]

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def clip_to_limits(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)

    def __repr__(self) -> str:
        names = ", ".join(j.name for j in self.joints)
        return f"Robot({self.source}, n={self.n}: [{names}], site={self.site_name!r})"
