"""Closed-loop MuJoCo simulation of an arm with a zero-order-hold control period.

A control ``u`` (n,) is held for ``substeps`` physics steps. The joint torque is recomputed at
every physics substep from the current state (``mj_step1`` computes M(q) and ``qfrc_bias`` before
the control is set; ``mj_step2`` integrates):

* ``bias`` (the paper): ``tau = u + qfrc_bias``; u is a torque beyond gravity/Coriolis.
* ``computed_torque``: ``tau = M(q) u + qfrc_bias + D qd (+ f tanh(M(q) u / eps))`` with D the
  passive joint damping and f the joint's ``frictionloss``; u is a joint acceleration, so the plant
  matches the MPC's double integrator. The smooth dry-friction feed-forward (on by default,
  ``friction_compensation``) removes the steady-state offset that static friction leaves.

Torques are clamped to the actuator limits; every clamped (joint, substep) is counted.

The wanted joint torque reaches the model through each arm actuator's own law. A plain motor
(``force = gain * ctrl``) takes ``ctrl = tau / (gear * gain)`` (the fast loop, the paper's arm).
Any other affine actuator (``position``, ``velocity``, affine ``general``: ``force = gain(l, v) *
ctrl + bias(l, v)``) is inverted at every substep from the actuator's current length and velocity:
``ctrl = (tau / gear - bias) / gain``, with the torque first clamped to what ``ctrlrange`` and
``forcerange`` allow at this state (:meth:`ArmSim.torque_interval`, also what the MPC's torque
bounds are built from). Actuators that are not the arm's are held (a servo at its initial length;
other affine actuators by a gravity-compensated PD through their own law) or set to zero force,
as the robot's ``non_arm`` says. A keyframe named ``home`` sets the pose of everything at reset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from mpc_clone.core.robot import Robot
from mpc_clone.core.robot.actuators import affine_law

ACTUATION_MODES = ("bias", "computed_torque")
# measured (mpc-clone benchmark expert): computed_torque + friction feed-forward reaches 1 cm in
# every paper-protocol episode on the paper arm and works on arms whose inertia is far from unit
DEFAULT_ACTUATION = "computed_torque"


def _as_view(index: np.ndarray) -> slice | np.ndarray:
    """A slice when the indices are contiguous and increasing (a view, no copy), else the array."""
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return index


@dataclass
class StepInfo:
    torque: np.ndarray  # mean applied joint torque over the period (n,)
    saturated: int  # clamped (joint, substep) pairs in this period
    unstable: bool  # non-finite state or MuJoCo's divergence warning
    saturated_joints: tuple[int, ...] = ()  # clamped substeps per joint (n,) in this period



def demanded_torque(mu: float, bias: float, damping: float, qvel: float, friction: float, inv_eps: float) -> float:
    """One joint's torque under ``computed_torque`` (the one statement of the law every substep loop
    uses): ``M(q) u`` (``mu``) + ``qfrc_bias`` + ``D qd``, plus the friction feed-forward
    ``f tanh(M(q) u / eps)``. Python floats: it runs per joint per physics substep."""
    tau = mu + bias + damping * qvel
    if friction:
        tau += friction * math.tanh(mu * inv_eps)
    return tau

# acceleration (rad/s^2) at which the friction feed-forward's tanh reaches 76 % on light joints
FRICTION_EPS_ACC = 0.1
# angular frequency (rad/s) of the PD that holds actuated non-arm joints that have no position feedback
HOLD_OMEGA = 20.0


class ArmSim:
    """One MuJoCo simulation of ``robot``.

    Args:
        robot: the arm.
        actuation: ``"bias"`` or ``"computed_torque"``.
        control_period: seconds a control is held (0.05 s = 50 substeps of 1 ms on the paper's arm).
        friction_compensation: add the smooth dry-friction feed-forward in ``computed_torque`` mode.
        friction_eps: torque scale (N*m) of the tanh that smooths the friction feed-forward; a
            joint lighter than ``friction_eps / FRICTION_EPS_ACC`` (0.5 kg*m^2) gets the smaller
            scale ``FRICTION_EPS_ACC * M0`` (M0 its inertia at ``qpos0``), so that the smoothing acts
            at the same acceleration on light arms (a hobby-servo arm's 0.03 kg*m^2 joints would
            otherwise keep most of their dry friction uncompensated near the target).
        torque_margin: fraction of each torque limit the MPC leaves unused, for the change of
            M(q), bias and damping torque within a held period (measured on the paper's arm: 0.1
            cuts clamped substeps from 2.3 % to well under 1 % at unchanged success).
    """

    def __init__(
        self,
        robot: Robot,
        actuation: str = DEFAULT_ACTUATION,
        control_period: float = 0.05,
        friction_compensation: bool = True,
        friction_eps: float = 0.05,
        torque_margin: float = 0.1,
    ):
        if actuation not in ACTUATION_MODES:
            raise ValueError(f"actuation must be one of {ACTUATION_MODES}, got {actuation!r}")
        self.robot = robot
        self.model = robot.model
        self.data = mujoco.MjData(self.model)
        self.actuation = actuation
        self.control_period = control_period
        self.substeps = max(1, int(round(control_period / robot.timestep)))
        self.n = robot.n
        self._qidx, self._didx, self._aidx = robot.qpos_idx, robot.dof_idx, robot.act_idx
        self._limit = robot.torque_limit
        self._gear = robot.gear
        self._damping = robot.damping
        self.friction_compensation = friction_compensation and actuation == "computed_torque"
        self._friction = robot.frictionloss if self.friction_compensation else np.zeros(self.n)
        m0 = robot.model.dof_M0[self._didx]
        self._inv_friction_eps = [1.0 / min(friction_eps, FRICTION_EPS_ACC * float(v)) for v in m0]
        self._act_view = _as_view(self._aidx)
        # plain-float copies for the substep loop
        self._dof_list = [int(j) for j in self._didx]
        self._limit_list = [float(v) for v in self._limit]
        self._inv_gear_list = [1.0 / float(v) for v in self._gear]
        self._damping_list = [float(v) for v in self._damping]
        self._friction_list = [float(v) for v in self._friction]
        self.torque_margin = torque_margin
        self._vec = np.zeros(self.model.nv)
        self._res = np.zeros(self.model.nv)
        self._full_m = np.zeros((self.model.nv, self.model.nv))
        self._step1_done = False
        self._bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        # the MPC solve status of the last decision taken on this simulation (None: no MPC acted)
        self.last_solved: bool | None = None
        # the command the last step executed (a DART step's includes its noise); None after a reset
        self.last_command: np.ndarray | None = None
        self.step_index = 0
        # affine actuators (anything but plain motors, or held non-arm actuators): the general loop
        self._affine = not robot.plain_motors or any(h.mode != "servo" for h in robot.held)
        self._act_laws = [a.law for a in robot.actuators]
        m = self.model
        self._jnt_frc = []
        for j in robot.joints:
            if hasattr(m, "jnt_actfrclimited") and m.jnt_actfrclimited[j.joint_id]:
                lo, hi = (float(v) for v in m.jnt_actfrcrange[j.joint_id])
            else:
                lo, hi = -math.inf, math.inf
            self._jnt_frc.append((lo, hi))
        self._held_loop = [
            (h.actuator.actuator_id, h.actuator.law, h.qpos_adr, h.dof_adr, h.mode,
             float(m.dof_M0[h.dof_adr]), float(m.dof_damping[h.dof_adr]))
            for h in robot.held
            if h.mode != "servo"
        ]  # fmt: skip
        self._hold_q0: list[float] = [0.0] * len(self._held_loop)

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        """Everything at home (the ``home`` keyframe, else ``qpos0``), the arm at ``(q, qd)``."""
        m, d = self.model, self.data
        if self.robot.home_key >= 0:
            mujoco.mj_resetDataKeyframe(m, d, self.robot.home_key)
        else:
            mujoco.mj_resetData(m, d)
        d.qpos[self._qidx] = q
        d.qvel[self._didx] = 0.0 if qd is None else qd
        mujoco.mj_step1(m, d)
        self._step1_done = True
        self.last_solved = None
        self.last_command = None
        self.step_index = 0  # control steps since the reset: where a moving reference is (core/task.py)
        for h in self.robot.held:  # a servo holds its initial length: force 0 there
            a = h.actuator
            if h.mode == "servo":
                length = float(d.actuator_length[a.actuator_id])
                c = -(a.bias[0] + a.bias[1] * length) / a.gain[0]
                d.ctrl[a.actuator_id] = min(max(c, a.ctrl_range[0]), a.ctrl_range[1])
        self._hold_q0 = [float(d.qpos[adr]) for _, _, adr, *_ in self._held_loop]

    def state(self) -> np.ndarray:
        """``[q, qd]`` (2n,) of the arm joints."""
        return np.concatenate([self.data.qpos[self._qidx], self.data.qvel[self._didx]])

    def ee_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.robot.site_id].copy()

    def observed_ee_pos(self) -> np.ndarray:
        """The end-effector position the controller sees (a perturbed plant's measured one differs,
        :mod:`mpc_clone.core.plant`)."""
        return self.ee_pos()

    def _ensure_step1(self) -> None:
        if not self._step1_done:
            mujoco.mj_step1(self.model, self.data)
            self._step1_done = True

    def bias(self) -> np.ndarray:
        """``qfrc_bias`` (gravity + Coriolis) on the arm joints at the current state."""
        self._ensure_step1()
        return self.data.qfrc_bias[self._didx].copy()

    def mass_matrix(self) -> np.ndarray:
        """Joint-space inertia (armature included) of the arm joints, n x n."""
        self._ensure_step1()
        mujoco.mj_fullM(self.model, self.data, self._full_m)
        return self._full_m[np.ix_(self._didx, self._didx)].copy()

    def torque_bounds(self) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """(T, lo, hi) so that ``lo <= T u <= hi`` keeps the applied torque inside the limits now
        (T = None stands for the identity).

        Used by the expert to make its labels feasible for the actuators.
        """
        bias = self.bias()
        if self.actuation == "bias":
            offset = bias
            tmap = None  # identity: T u = u
        else:
            offset = bias + self._damping * self.data.qvel[self._didx]
            tmap = self.mass_matrix()
        if not self._affine:
            # the friction feed-forward may take up to f; the margin absorbs drift within the period
            room = self._limit * (1.0 - self.torque_margin) - self._friction
            return tmap, -room - offset, room - offset
        t_lo, t_hi = self.torque_interval()
        both = np.isfinite(t_lo) & np.isfinite(t_hi)
        mid = np.where(both, 0.5 * (t_lo + t_hi), 0.0)
        half = np.where(both, 0.5 * (t_hi - t_lo), np.inf)
        room = half * (1.0 - self.torque_margin) - self._friction
        lo = np.where(both, mid - room, t_lo + self._friction)
        hi = np.where(both, mid + room, t_hi - self._friction)
        return tmap, lo - offset, hi - offset

    def torque_interval(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (n,): the joint torques each arm actuator can apply at the current state."""
        self._ensure_step1()
        d = self.data
        lo, hi = np.empty(self.n), np.empty(self.n)
        for k, act in enumerate(self.robot.actuators):
            a = act.actuator_id
            lo[k], hi[k] = act.torque_interval(float(d.actuator_length[a]), float(d.actuator_velocity[a]))
            j_lo, j_hi = self._jnt_frc[k]
            lo[k], hi[k] = max(lo[k], j_lo), min(hi[k], j_hi)
        return lo, hi

    # ------------------------------------------------------------------ stepping
    def step(self, u: np.ndarray) -> StepInfo:
        """Hold ``u`` for one control period. A non-finite ``u`` is not applied: unstable.

        The substep loop is the cost of data generation once the MPC is fast. Its per-joint
        arithmetic runs on Python floats: for a handful of joints that is about twice as fast as
        a dozen small NumPy calls per substep (measured: 270 vs 520 us per 50-substep period).
        """
        if not np.all(np.isfinite(u)):
            return StepInfo(torque=np.full(self.n, np.nan), saturated=0, unstable=True)
        self.last_command = np.array(u, dtype=float)
        self.step_index += 1
        if self._affine:
            return self._step_affine(u)
        m, d = self.model, self.data
        bias, qvel, ctrl = d.qfrc_bias, d.qvel, d.ctrl
        computed = self.actuation == "computed_torque"
        dofs, av = self._dof_list, self._act_view
        limits, inv_gear = self._limit_list, self._inv_gear_list
        damping, friction, inv_eps = self._damping_list, self._friction_list, self._inv_friction_eps
        joints = range(self.n)
        u_list = [float(v) for v in u]
        vec, res = self._vec, self._res
        if computed:
            vec[:] = 0.0
            vec[self._didx] = u
        step1, step2, mul_m = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_mulM
        torque_sum = [0.0] * self.n
        ctrl_out = [0.0] * self.n
        sat = [0] * self.n
        warn0 = d.warning[self._bad_qacc].number
        for _ in range(self.substeps):
            if not self._step1_done:
                step1(m, d)
            self._step1_done = False
            b = bias.tolist()
            if computed:
                mul_m(m, d, res, vec)
                mu_all, v = res.tolist(), qvel.tolist()
            for k in joints:
                j = dofs[k]
                if computed:
                    tau = demanded_torque(mu_all[j], b[j], damping[k], v[j], friction[k], inv_eps[k])
                else:
                    tau = u_list[k] + b[j]
                lim = limits[k]
                if tau > lim:
                    tau = lim
                    sat[k] += 1
                elif tau < -lim:
                    tau = -lim
                    sat[k] += 1
                torque_sum[k] += tau
                ctrl_out[k] = tau * inv_gear[k]
            ctrl[av] = ctrl_out
            step2(m, d)
        return self._finish(torque_sum, sat, warn0)

    def _finish(self, torque_sum: list[float], sat: list[int], warn0: int) -> StepInfo:
        m, d = self.model, self.data
        mujoco.mj_step1(m, d)  # M and bias of the new state, ready for the next decision
        self._step1_done = True
        unstable = bool(
            d.warning[self._bad_qacc].number > warn0
            or not np.all(np.isfinite(d.qpos[self._qidx]))
            or not np.all(np.isfinite(d.qvel[self._didx]))
        )
        torque = np.array(torque_sum) / self.substeps
        return StepInfo(torque=torque, saturated=sum(sat), unstable=unstable, saturated_joints=tuple(sat))

    def _step_affine(self, u: np.ndarray) -> StepInfo:
        """The substep loop for affine actuators: each one's own law (:func:`affine_law`, the one
        statement of it) inverted at every substep. On a plain motor it gives the motor loop's
        trajectory (tests/test_sim.py holds the two to 1e-12)."""
        m, d = self.model, self.data
        bias, qvel, qpos, ctrl = d.qfrc_bias, d.qvel, d.qpos, d.ctrl
        act_len, act_vel = d.actuator_length, d.actuator_velocity
        computed = self.actuation == "computed_torque"
        dofs, acts = self._dof_list, [int(a) for a in self._aidx]
        laws, jfrc = self._act_laws, self._jnt_frc
        gears = [law[6] for law in laws]
        damping, friction, inv_eps = self._damping_list, self._friction_list, self._inv_friction_eps
        held, hold_q0 = self._held_loop, self._hold_q0
        w, w2 = HOLD_OMEGA, HOLD_OMEGA * HOLD_OMEGA
        joints = range(self.n)
        u_list = [float(v) for v in u]
        vec, res = self._vec, self._res
        if computed:
            vec[:] = 0.0
            vec[self._didx] = u
        inf, law_at = math.inf, affine_law
        step1, step2, mul_m = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_mulM
        torque_sum = [0.0] * self.n
        sat = [0] * self.n
        warn0 = d.warning[self._bad_qacc].number
        for _ in range(self.substeps):
            if not self._step1_done:
                step1(m, d)
            self._step1_done = False
            b = bias.tolist()
            lengths, velocities = act_len.tolist(), act_vel.tolist()
            if computed:
                mul_m(m, d, res, vec)
                mu_all, v = res.tolist(), qvel.tolist()
            for k in joints:
                j = dofs[k]
                if computed:
                    tau = demanded_torque(mu_all[j], b[j], damping[k], v[j], friction[k], inv_eps[k])
                else:
                    tau = u_list[k] + b[j]
                a = acts[k]
                gain, off, t1, t2 = law_at(laws[k], lengths[a], velocities[a])
                gear = gears[k]
                j_lo, j_hi = jfrc[k]
                if j_lo > -inf or j_hi < inf:
                    t1, t2 = max(t1, j_lo), min(t2, j_hi)
                if tau > t2:
                    tau = t2
                    sat[k] += 1
                elif tau < t1:
                    tau = t1
                    sat[k] += 1
                torque_sum[k] += tau
                ctrl[a] = (tau / gear - off) / gain if gain else 0.0
            for i, (a, law, adr, dof, mode, m0, damp) in enumerate(held):
                gain, off, _, _ = law_at(law, lengths[a], velocities[a])
                gear, c_lo, c_hi, f_lo, f_hi = law[6:]
                if mode == "free":
                    force = 0.0
                else:  # hold: gravity-compensated PD through the actuator's own law
                    qd = qvel[dof]
                    force = (b[dof] + damp * qd + m0 * (w2 * (hold_q0[i] - qpos[adr]) - 2.0 * w * qd)) / gear
                    force = min(max(force, f_lo), f_hi)
                c = (force - off) / gain if gain else 0.0
                ctrl[a] = min(max(c, c_lo), c_hi)
            step2(m, d)
        return self._finish(torque_sum, sat, warn0)
