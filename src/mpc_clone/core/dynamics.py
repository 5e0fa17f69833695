"""The arm's rigid-body dynamics in CasADi symbols, built from the MuJoCo model.

Why this route: the pip wheel of Pinocchio (``pin``) ships only its default bindings, without
``pinocchio.casadi``, so Pinocchio cannot hand CasADi a symbolic model. A recursive Newton-Euler
(RNEA) written here in CasADi ``SX`` from the MjModel's own bodies, joints and inertias installs
wherever CasADi and MuJoCo do, and it is tested against MuJoCo itself (``mj_inverse``,
``mj_forward``, ``mj_fullM``, ``qfrc_bias``) to 1e-6.

What is modelled, for the robot's arm joints ``robot.joints`` (hinges, ``q`` in that order):

* kinematics exactly as ``mj_kinematics`` does them: each body at ``body_pos``/``body_quat`` in its
  parent, each hinge a rotation by ``q - qpos0`` about ``jnt_axis`` through ``jnt_pos``;
* every body the arm moves, with its mass, centre of mass (``body_ipos``) and rotational inertia
  (``body_inertia`` in the frame ``body_iquat``); bodies welded to the chain and joints that are
  not the arm's but are held by their actuators (``Robot.held``, e.g. the 7-DOF arm's finger
  servos) count as rigid mass of their parent, frozen at the ``home`` pose (MuJoCo's ``qpos0``
  without a ``home`` keyframe);
* gravity (``opt.gravity``), joint armature (added to the mass matrix's diagonal), viscous joint
  damping (the joint's plus the actuator's ``gear^2 * damping``, :attr:`Robot.damping`) and
  linear joint stiffness (``jnt_stiffness`` about ``qpos_spring``) as passive forces.

Left out, and why: ``frictionloss`` (MuJoCo makes dry friction a constraint force of its solver,
not a smooth function of the state), joint-limit and contact forces (also constraint forces),
free bodies (the cube on the table is no part of the arm), and everything MuJoCo's passive
force has beyond linear springs and dampers: gravity compensation, fluid forces, polynomial
damping/stiffness, spring yield and tendon passive forces. A model that uses one of these on a
body the arm moves is refused with :class:`RobotModelError` (the model would be wrong), as is a
joint that moves with the arm but is neither an arm joint nor held (``non_arm="free"``, an
unactuated hinge hanging from the hand, a ball joint).

The algorithm works with spatial vectors in world coordinates at the world origin (Featherstone's
"ground coordinates"): a hinge with world axis ``a`` through the point ``r`` has the motion
subspace ``S = [a; r x a]``; body velocities and accelerations add up along the chain with no
coordinate transforms, gravity enters as the base acceleration ``[0; -g]``, and each joint's
torque is ``S . F`` with ``F`` the net spatial force of the subtree it carries.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import mujoco
import numpy as np

from mpc_clone.core.robot import Robot, RobotModelError

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)


@dataclass(frozen=True)
class _Joint:
    kind: int  # mjJNT_HINGE or mjJNT_SLIDE
    axis: np.ndarray  # (3,) in the body frame
    pos: np.ndarray  # (3,) in the body frame
    arm_index: int  # index into q, or -1 for a held joint
    held_offset: float  # held joints: qpos(home) - qpos0


@dataclass(frozen=True)
class _Body:
    body_id: int
    parent: int  # index into the body list, or -1: the parent is fixed (numeric pose in base_*)
    pos: np.ndarray  # body_pos
    rot: np.ndarray  # (3, 3) of body_quat
    joints: tuple[_Joint, ...]
    mass: float
    com: np.ndarray  # body_ipos
    inertia: np.ndarray  # (3, 3) about the centre of mass, in the body frame
    base_rot: np.ndarray | None  # world pose of a fixed parent
    base_pos: np.ndarray | None


def _quat_mat(quat: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=float))
    return out.reshape(3, 3)


def _axis_rotation(axis: np.ndarray, angle) -> ca.SX:
    """Rotation matrix by ``angle`` about the unit ``axis`` (Rodrigues), numeric axis."""
    k = np.asarray(axis, dtype=float)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return ca.DM(np.eye(3)) + ca.sin(angle) * ca.DM(kx) + (1.0 - ca.cos(angle)) * ca.DM(kx @ kx)


def _unsupported(m: mujoco.MjModel, robot: Robot, bodies: np.ndarray) -> str | None:
    """Why the rigid-body model would be wrong for this model (None: it is right)."""
    if m.opt.density != 0.0 or m.opt.viscosity != 0.0:
        return "the model has fluid forces (opt.density/viscosity)"
    ids = np.nonzero(bodies)[0]
    if np.any(m.body_gravcomp[ids] != 0.0):
        return "a body the arm moves has gravity compensation (gravcomp)"
    dofs = [j.dof_adr for j in robot.joints]
    for name in ("dof_dampingpoly",):
        if hasattr(m, name) and np.any(getattr(m, name)[dofs] != 0.0):
            return f"an arm joint has polynomial damping ({name})"
    jids = [j.joint_id for j in robot.joints]
    for name in ("jnt_stiffnesspoly", "jnt_springyield"):
        if hasattr(m, name) and np.any(getattr(m, name)[jids] != 0.0):
            return f"an arm joint uses {name}"
    acts = [j.actuator_id for j in robot.joints]
    for name in ("actuator_armature", "actuator_dampingpoly"):
        if hasattr(m, name) and np.any(getattr(m, name)[acts] != 0.0):
            return f"an arm actuator uses {name}"
    if m.ntendon and (np.any(m.tendon_stiffness != 0.0) or np.any(m.tendon_damping != 0.0)):
        return "the model has tendon springs or dampers"
    return None


class ArmDynamics:
    """Symbolic kinematics and dynamics of ``robot``'s arm joints (see the module docstring).

    Every attribute below is a CasADi ``Function`` of ``q``, ``qd`` (n,) and friends, callable
    with numbers (returns ``DM``) or with symbols (inlines the expression):

    * ``fk(q) -> p`` (3,): the end-effector site's world position;
    * ``rnea(q, qd, qdd) -> tau``: rigid-body inverse dynamics with armature and gravity,
      ``M(q) qdd + c(q, qd)`` (no passive forces);
    * ``mass_matrix(q) -> M`` (n, n), armature included (``mj_fullM``'s arm block);
    * ``mass_times(q, qdd) -> M(q) qdd`` by the RNEA without gravity and velocity (cheaper than
      forming ``M``: what an implicit integrator needs);
    * ``bias(q, qd) -> c``: gravity, Coriolis and centrifugal torques (``qfrc_bias``);
    * ``passive(q, qd)``: damping and spring torques (``qfrc_passive``, negative when braking);
    * ``inverse(q, qd, qdd) = rnea - passive``: the torque that gives ``qdd`` (``qfrc_inverse``);
    * ``forward(q, qd, tau) = M^-1 (tau - bias + passive)``: ``qdd`` (``qacc`` without constraints).

    Args:
        robot: the arm.
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.n = n = robot.n
        m = robot.model
        self._bodies = self._chain(robot)
        why = _unsupported(m, robot, np.array([b in self._body_ids for b in range(m.nbody)]))
        if why:
            raise RobotModelError(f"{robot.source}: {why}; the CasADi rigid-body model does not cover it")
        self.gravity = np.array(m.opt.gravity, dtype=float)
        if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
            self.gravity = np.zeros(3)
        dofs = robot.dof_idx
        self.armature = np.array(m.dof_armature[dofs], dtype=float)
        self.damping = np.array(robot.damping, dtype=float)
        jids = [j.joint_id for j in robot.joints]
        self.stiffness = np.array(m.jnt_stiffness[jids], dtype=float)
        self.spring_ref = np.array(m.qpos_spring[robot.qpos_idx], dtype=float)
        if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_DAMPER):
            self.damping = np.zeros(n)
        if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_SPRING):
            self.stiffness = np.zeros(n)
        self.site_body = int(m.site_bodyid[robot.site_id])
        self.site_pos = np.array(m.site_pos[robot.site_id], dtype=float)

        q, qd, qdd, tau = (ca.SX.sym(s, n) for s in ("q", "qd", "qdd", "tau"))
        poses, axes = self._kinematics(q)
        p = self._site(poses)
        rnea = self.rnea_expr(q, qd, qdd, poses, axes)
        zero = ca.SX.zeros(n)
        mass = ca.jacobian(self.rnea_expr(q, zero, qdd, poses, axes, gravity=False), qdd)
        mass = ca.substitute(mass, qdd, zero)  # exact: the expression is linear in qdd
        bias = self.rnea_expr(q, qd, zero, poses, axes)
        passive = self.passive_expr(q, qd)
        self.fk = ca.Function("fk", [q], [p], ["q"], ["p"])
        self.rnea = ca.Function("rnea", [q, qd, qdd], [rnea], ["q", "qd", "qdd"], ["tau"])
        self.mass_matrix = ca.Function("mass_matrix", [q], [mass], ["q"], ["M"])
        inertial = self.rnea_expr(q, zero, qdd, poses, axes, gravity=False)  # M(q) qdd without forming M
        self.mass_times = ca.Function("mass_times", [q, qdd], [inertial], ["q", "qdd"], ["tau"])
        self.bias = ca.Function("bias", [q, qd], [bias], ["q", "qd"], ["bias"])
        self.passive = ca.Function("passive", [q, qd], [passive], ["q", "qd"], ["passive"])
        self.inverse = ca.Function("inverse", [q, qd, qdd], [rnea - passive], ["q", "qd", "qdd"], ["tau"])
        qdd_fd = spd_solve(mass, tau - bias + passive)
        self.forward = ca.Function("forward", [q, qd, tau], [qdd_fd], ["q", "qd", "tau"], ["qdd"])

    # ------------------------------------------------------------------ model
    def _chain(self, robot: Robot) -> list[_Body]:
        """The bodies the arm moves, parents first, with their joints and inertias."""
        m = robot.model
        moving = robot.arm_bodies
        arm_of = {j.joint_id: k for k, j in enumerate(robot.joints)}
        held = {h.joint_id for h in robot.held if h.mode in ("servo", "pd")}
        home = robot.qpos_home
        d = mujoco.MjData(m)
        d.qpos[:] = home
        mujoco.mj_kinematics(m, d)
        index: dict[int, int] = {}
        out: list[_Body] = []
        for b in range(1, m.nbody):
            if not moving[b]:
                continue
            joints = []
            for j in range(int(m.body_jntadr[b]), int(m.body_jntadr[b]) + int(m.body_jntnum[b])):
                jtype = int(m.jnt_type[j])
                name = m.joint(j).name or f"joint#{j}"
                if j in arm_of:
                    kind, arm_index, offset = _HINGE, arm_of[j], 0.0
                elif j in held and jtype in (_HINGE, _SLIDE):
                    adr = int(m.jnt_qposadr[j])
                    kind, arm_index, offset = jtype, -1, float(home[adr] - m.qpos0[adr])
                else:
                    raise RobotModelError(
                        f"{robot.source}: joint {name!r} moves with the arm but is neither an arm joint nor held by"
                        " its actuator (non_arm='free', unactuated, or a ball joint): the rigid-body model cannot"
                        " freeze it"
                    )
                joints.append(_Joint(kind, np.array(m.jnt_axis[j], float), np.array(m.jnt_pos[j], float),
                                     arm_index, offset))  # fmt: skip
            parent = int(m.body_parentid[b])
            fixed = parent not in index
            if fixed:  # the arm's base must stand still: nothing above it moves
                self._check_base(robot, parent, held)
            irot = _quat_mat(m.body_iquat[b])
            out.append(
                _Body(
                    body_id=b,
                    parent=-1 if fixed else index[parent],
                    pos=np.array(m.body_pos[b], float),
                    rot=_quat_mat(m.body_quat[b]),
                    joints=tuple(joints),
                    mass=float(m.body_mass[b]),
                    com=np.array(m.body_ipos[b], float),
                    inertia=irot @ np.diag(m.body_inertia[b]) @ irot.T,
                    base_rot=np.array(d.xmat[parent], float).reshape(3, 3) if fixed else None,
                    base_pos=np.array(d.xpos[parent], float) if fixed else None,
                )
            )
            index[b] = len(out) - 1
        self._body_ids = set(index)
        self._index = index
        return out

    @staticmethod
    def _check_base(robot: Robot, body: int, held: set[int]) -> None:
        m = robot.model
        while body > 0:
            for j in range(int(m.body_jntadr[body]), int(m.body_jntadr[body]) + int(m.body_jntnum[body])):
                if j not in held or int(m.jnt_type[j]) not in (_HINGE, _SLIDE):
                    name = m.joint(j).name or f"joint#{j}"
                    raise RobotModelError(
                        f"{robot.source}: joint {name!r} moves the arm's base but is not held: the rigid-body"
                        " model needs a base that stands still"
                    )
            body = int(m.body_parentid[body])

    def _kinematics(self, q: ca.SX) -> tuple[list[tuple[ca.SX, ca.SX]], list[list[tuple[int, ca.SX, ca.SX]]]]:
        """World (R, p) of every body and, per body, its arm joints' (index, axis, anchor) in world."""
        poses: list[tuple[ca.SX, ca.SX]] = []
        axes: list[list[tuple[int, ca.SX, ca.SX]]] = []
        for body in self._bodies:
            if body.parent < 0:
                r_par, p_par = ca.DM(body.base_rot), ca.DM(body.base_pos)
            else:
                r_par, p_par = poses[body.parent]
            pos = p_par + ca.mtimes(r_par, ca.DM(body.pos))
            rot = ca.mtimes(r_par, ca.DM(body.rot))
            mine = []
            for jnt in body.joints:
                anchor = pos + ca.mtimes(rot, ca.DM(jnt.pos))
                axis = ca.mtimes(rot, ca.DM(jnt.axis))
                if jnt.kind == _SLIDE:
                    pos = pos + axis * jnt.held_offset
                    continue
                angle = q[jnt.arm_index] if jnt.arm_index >= 0 else jnt.held_offset
                rot = ca.mtimes(rot, _axis_rotation(jnt.axis, angle))
                pos = anchor - ca.mtimes(rot, ca.DM(jnt.pos))
                if jnt.arm_index >= 0:
                    mine.append((jnt.arm_index, axis, anchor))
            poses.append((rot, pos))
            axes.append(mine)
        return poses, axes

    def _site(self, poses: list[tuple[ca.SX, ca.SX]]) -> ca.SX:
        rot, pos = poses[self._index[self.site_body]]
        return pos + ca.mtimes(rot, ca.DM(self.site_pos))

    # ------------------------------------------------------------------ dynamics
    def rnea_expr(
        self,
        q: ca.SX,
        qd: ca.SX,
        qdd: ca.SX,
        poses: list | None = None,
        axes: list | None = None,
        gravity: bool = True,
    ) -> ca.SX:
        """``M(q) qdd + c(q, qd)`` as an expression (armature included; ``gravity=False`` drops g)."""
        if poses is None or axes is None:
            poses, axes = self._kinematics(q)
        g = ca.DM(self.gravity if gravity else np.zeros(3))
        zero3 = ca.DM.zeros(3)
        vel: list[tuple[ca.SX, ca.SX]] = []
        acc: list[tuple[ca.SX, ca.SX]] = []
        subs: list[list[tuple[int, ca.SX, ca.SX]]] = []  # per body: (q index, S_ang, S_lin)
        for b, body in enumerate(self._bodies):
            if body.parent < 0:
                w, v, dw, dv = zero3, zero3, zero3, -g  # gravity as the base's acceleration
            else:
                (w, v), (dw, dv) = vel[body.parent], acc[body.parent]
            mine = []
            for k, axis, anchor in axes[b]:
                s_ang, s_lin = axis, ca.cross(anchor, axis)
                # d/dt S = V x S for the frame S is fixed in (the part before this joint)
                dw = dw + s_ang * qdd[k] + ca.cross(w, s_ang) * qd[k]
                dv = dv + s_lin * qdd[k] + (ca.cross(w, s_lin) + ca.cross(v, s_ang)) * qd[k]
                w, v = w + s_ang * qd[k], v + s_lin * qd[k]
                mine.append((k, s_ang, s_lin))
            vel.append((w, v))
            acc.append((dw, dv))
            subs.append(mine)
        forces: list[list] = [[zero3, zero3] for _ in self._bodies]  # (moment about origin, force)
        for b, body in enumerate(self._bodies):
            rot, pos = poses[b]
            c = pos + ca.mtimes(rot, ca.DM(body.com))
            inertia = ca.mtimes([rot, ca.DM(body.inertia), rot.T])
            (w, v), (dw, dv) = vel[b], acc[b]
            # I_O [a; b] = [I_c a + c x m (b + a x c); m (b + a x c)]
            lin_a = body.mass * (dv + ca.cross(dw, c))
            ang_a = ca.mtimes(inertia, dw) + ca.cross(c, lin_a)
            lin_m = body.mass * (v + ca.cross(w, c))
            ang_m = ca.mtimes(inertia, w) + ca.cross(c, lin_m)
            # f = I A + V x* (I V),  V x* [n; f] = [w x n + v x f; w x f]
            forces[b][0] = forces[b][0] + ang_a + ca.cross(w, ang_m) + ca.cross(v, lin_m)
            forces[b][1] = forces[b][1] + lin_a + ca.cross(w, lin_m)
        tau = [ca.SX(0.0)] * self.n
        for b in range(len(self._bodies) - 1, -1, -1):
            n_b, f_b = forces[b]
            for k, s_ang, s_lin in subs[b]:
                tau[k] = ca.dot(s_ang, n_b) + ca.dot(s_lin, f_b)
            parent = self._bodies[b].parent
            if parent >= 0:
                forces[parent][0] = forces[parent][0] + n_b
                forces[parent][1] = forces[parent][1] + f_b
        return ca.vertcat(*tau) + ca.DM(self.armature) * qdd

    def passive_expr(self, q: ca.SX, qd: ca.SX) -> ca.SX:
        """Damping and spring torques ``-D qd - K (q - q_spring)``."""
        out = -ca.DM(self.damping) * qd
        if np.any(self.stiffness):
            out = out - ca.DM(self.stiffness) * (q - ca.DM(self.spring_ref))
        return out


def spd_solve(a: ca.SX, b: ca.SX) -> ca.SX:
    """``a^-1 b`` for a symmetric positive definite ``a`` by an unrolled Cholesky factorisation
    (n^3/6 operations in the expression; CasADi's generic symbolic solve is far larger)."""
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = ca.sqrt(s) if i == j else s / low[j][j]
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - low[i][k] * y[k]
        y[i] = s / low[i][i]
    x = [None] * n
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s = s - low[k][i] * x[k]
        x[i] = s / low[i][i]
    return ca.vertcat(*x)
