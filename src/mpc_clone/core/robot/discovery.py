"""Which joints are the arm: the actuated hinges on the chain from the world to the end-effector site.

By default every hinge on that chain driven (joint transmission) by an affine actuator
(:mod:`.actuators`); ``joints=[...]`` names them instead. Other joints belong to the simulation:
free objects and unactuated props are left to physics; actuated joints off the arm (a gripper
finger, an unselected chain joint) are *held* at their initial position by their own actuator
(``non_arm="hold"``) or left to physics with zero actuator force (``non_arm="free"``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from mpc_clone.core.robot.actuators import AffineActuator, HeldActuator, affine_actuator
from mpc_clone.core.robot.common import RobotModelError


@dataclass(frozen=True)
class ArmJoint:
    """One actuated hinge of the arm."""

    name: str
    joint_id: int
    qpos_adr: int
    dof_adr: int
    actuator_id: int
    gear: float  # joint torque per unit control of a plain motor (gear * gain); see ``actuator``
    lower: float
    upper: float
    torque_limit: float  # static symmetric bound |tau| <= torque_limit in N*m at the joint (inf: state-dependent)
    damping: float  # passive viscous damping at the joint (joint's + actuator's gear^2 * damping)
    frictionloss: float
    actuator: AffineActuator | None = None


def chain_bodies(m: mujoco.MjModel, site_id: int) -> set[int]:
    """Bodies from the site's body up to (not including) the world."""
    chain = set()
    b = int(m.site_bodyid[site_id])
    while b > 0:
        chain.add(b)
        b = int(m.body_parentid[b])
    return chain


def discover_joints(
    m: mujoco.MjModel, site_id: int, site_name: str, selection: Sequence[str] | None, source: str
) -> list[ArmJoint]:
    """The arm's joints (model order): ``selection`` checked, or every actuated hinge on the chain."""
    chain = chain_bodies(m, site_id)
    actuators_of: dict[int, list[int]] = {}
    for a in range(m.nu):
        if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
            actuators_of.setdefault(int(m.actuator_trnid[a, 0]), []).append(a)
    hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    on_chain = [j for j in hinges if int(m.jnt_bodyid[j]) in chain]
    jname = lambda j: m.joint(j).name or f"joint#{j}"  # noqa: E731
    if selection is not None:
        ids = []
        for name in selection:
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                names = [jname(k) for k in hinges]
                raise RobotModelError(f"MJCF {source} has no joint named {name!r} (hinges: {names or 'none'})")
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise RobotModelError(f"joint {name!r} is not a hinge: the arm is made of hinges")
            if j not in on_chain:
                raise RobotModelError(f"joint {name!r} does not move the end-effector site {site_name!r}")
            if j not in actuators_of:
                raise RobotModelError(f"joint {name!r} has no actuator (joint transmission)")
            if j in ids:
                raise RobotModelError(f"joint {name!r} is named twice in the joint selection")
            ids.append(j)
        chosen = sorted(ids)  # model order: the same arm whatever order the names came in
    else:
        chosen = [j for j in on_chain if j in actuators_of]
    for j in on_chain:  # an unactuated hinge on the chain would flop: the arm cannot be controlled
        if j not in actuators_of:
            raise RobotModelError(
                f"hinge {jname(j)!r} on the arm's chain has no actuator (every arm hinge must be driven by an"
                " actuator with a joint transmission, e.g. a motor or a position servo)"
            )
    if not chosen:
        raise RobotModelError(
            f"MJCF {source} has no hinge joint driven by an actuator on the chain to site {site_name!r}"
        )
    return [_arm_joint(m, j, actuators_of[j], jname(j)) for j in chosen]


def _arm_joint(m: mujoco.MjModel, j: int, acts: list[int], jname: str) -> ArmJoint:
    if len(acts) > 1:
        names = [m.actuator(a).name or f"actuator#{a}" for a in acts]
        raise RobotModelError(f"joint {jname!r} is driven by {len(acts)} actuators {names}: use one")
    a = acts[0]
    act, why = affine_actuator(m, a)
    if act is None:
        aname = m.actuator(a).name or f"actuator#{a}"
        raise RobotModelError(
            f"actuator {aname!r} on joint {jname!r} cannot carry the expert's torque: {why} (supported:"
            " force affine in the control, e.g. motor, position, velocity, general with affine gain and"
            " bias, no activation dynamics)"
        )
    dof = int(m.jnt_dofadr[j])
    if m.jnt_limited[j]:
        lo, hi = (float(v) for v in m.jnt_range[j])
    else:
        lo, hi = -np.pi, np.pi
    limit = min(abs(act.force_range[0]), abs(act.force_range[1])) * abs(act.gear)
    if act.plain_motor:
        limit = min(limit, min(abs(act.ctrl_range[0]), abs(act.ctrl_range[1])) * abs(act.gain[0] * act.gear))
    if hasattr(m, "jnt_actfrclimited") and m.jnt_actfrclimited[j]:
        limit = min(limit, *(abs(float(v)) for v in m.jnt_actfrcrange[j]))
    damping = float(m.dof_damping[dof])
    if hasattr(m, "actuator_damping"):
        damping += float(m.actuator_damping[a]) * act.gear**2
    return ArmJoint(
        name=jname,
        joint_id=j,
        qpos_adr=int(m.jnt_qposadr[j]),
        dof_adr=dof,
        actuator_id=a,
        gear=act.gear * act.gain[0],
        lower=lo,
        upper=hi,
        torque_limit=float(limit),
        damping=damping,
        frictionloss=float(m.dof_frictionloss[dof]),
        actuator=act,
    )


def held_actuators(m: mujoco.MjModel, joints: Sequence[ArmJoint], site_id: int, non_arm: str) -> list[HeldActuator]:
    """Actuators that are not the arm's and that the simulation drives (hold or zero force)."""
    arm_acts = {j.actuator_id for j in joints}
    chain = chain_bodies(m, site_id)
    out = []
    for a in range(m.nu):
        if a in arm_acts:
            continue
        act, _ = affine_actuator(m, a)
        if act is None:
            continue  # not invertible: left at its control (0 or the home keyframe's)
        j = int(m.actuator_trnid[a, 0])
        if non_arm == "hold":
            # a servo off the chain (a finger) holds by itself; on the chain a servo's sag under the
            # arm's weight would move the end effector: hold exactly (gravity-compensated PD)
            mode = "servo" if act.servo and int(m.jnt_bodyid[j]) not in chain else "pd"
        else:
            mode = "free" if not act.plain_motor else "zero"
        if mode == "zero":
            continue  # a motor at ctrl 0 applies no force
        out.append(HeldActuator(act, j, int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), mode))
    return out


def arm_bodies(m: mujoco.MjModel, joints: Sequence[ArmJoint]) -> np.ndarray:
    """(nbody,) bool: bodies moved by the arm's joints (links, hand, fingers)."""
    moving = np.zeros(m.nbody, dtype=bool)
    arm_body = {int(m.jnt_bodyid[j.joint_id]) for j in joints}
    for b in range(1, m.nbody):
        c = b
        while c > 0:
            if c in arm_body:
                moving[b] = True
                break
            c = int(m.body_parentid[c])
    return moving
