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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from mpc_clone.core.robot import Robot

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


class ArmSim:
    """One MuJoCo simulation of ``robot``.

    Args:
        robot: the arm.
        actuation: ``"bias"`` or ``"computed_torque"``.
        control_period: seconds a control is held (0.05 s = 50 substeps of 1 ms on the paper's arm).
        friction_compensation: add the smooth dry-friction feed-forward in ``computed_torque`` mode.
        friction_eps: torque scale (N*m) of the tanh that smooths the friction feed-forward.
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
        self._inv_friction_eps = 1.0 / friction_eps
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

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qidx] = q
        self.data.qvel[self._didx] = 0.0 if qd is None else qd
        mujoco.mj_step1(self.model, self.data)
        self._step1_done = True

    def state(self) -> np.ndarray:
        """``[q, qd]`` (2n,) of the arm joints."""
        return np.concatenate([self.data.qpos[self._qidx], self.data.qvel[self._didx]])

    def ee_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.robot.site_id].copy()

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
        # the friction feed-forward may take up to f; the margin absorbs drift within the period
        room = self._limit * (1.0 - self.torque_margin) - self._friction
        return tmap, -room - offset, room - offset

    # ------------------------------------------------------------------ stepping
    def step(self, u: np.ndarray) -> StepInfo:
        """Hold ``u`` for one control period. A non-finite ``u`` is not applied: unstable.

        The substep loop is the cost of data generation once the MPC is fast. Its per-joint
        arithmetic runs on Python floats: for a handful of joints that is about twice as fast as
        a dozen small NumPy calls per substep (measured: 270 vs 520 us per 50-substep period).
        """
        if not np.all(np.isfinite(u)):
            return StepInfo(torque=np.full(self.n, np.nan), saturated=0, unstable=True)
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
        tanh = math.tanh
        step1, step2, mul_m = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_mulM
        torque_sum = [0.0] * self.n
        ctrl_out = [0.0] * self.n
        saturated = 0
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
                    mu = mu_all[j]
                    tau = mu + b[j] + damping[k] * v[j]
                    if friction[k]:
                        tau += friction[k] * tanh(mu * inv_eps)
                else:
                    tau = u_list[k] + b[j]
                lim = limits[k]
                if tau > lim:
                    tau, saturated = lim, saturated + 1
                elif tau < -lim:
                    tau, saturated = -lim, saturated + 1
                torque_sum[k] += tau
                ctrl_out[k] = tau * inv_gear[k]
            ctrl[av] = ctrl_out
            step2(m, d)
        step1(m, d)  # M and bias of the new state, ready for the next decision
        self._step1_done = True
        unstable = bool(
            d.warning[self._bad_qacc].number > warn0
            or not np.all(np.isfinite(d.qpos[self._qidx]))
            or not np.all(np.isfinite(d.qvel[self._didx]))
        )
        torque = np.array(torque_sum) / self.substeps
        return StepInfo(torque=torque, saturated=saturated, unstable=unstable)
