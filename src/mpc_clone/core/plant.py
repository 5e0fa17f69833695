"""A perturbed plant: the simulation integrates a perturbed model, the controller sees the nominal one.

:func:`make_plant` is where every rollout gets its simulation: the expert spec's own
:class:`~mpc_clone.core.sim.ArmSim` when the perturbation is ``none`` (nothing drawn, the numbers
of before), else a :class:`PerturbedSim` of episode ``(seed, stream, index)``'s
:class:`~mpc_clone.core.perturbation.PlantDraw`.

What the controller sees of a :class:`PerturbedSim` is the nominal model at the *observed* state:
``state()`` (true state plus the measurement noise of this control step), ``bias()``,
``mass_matrix()``, ``torque_bounds()`` and ``torque_interval()`` (the expert's constraint) and
``observed_ee_pos()``. The actuation loop (computed torque and friction feed-forward, the actuator
law's inversion, the torque clamp) is the controller's low-level loop: it runs every substep with
the nominal model at the true state, as on a real arm whose servo loop knows the nominal
dynamics. The perturbed model (masses, payload, damping, friction, actuator gains) and the pushes
are what MuJoCo integrates; ``ee_pos()`` (what success is measured on) and ``data`` are the
true plant's.
"""

from __future__ import annotations

import math
from collections import deque

import mujoco
import numpy as np

from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.perturbation import PerturbationSpec, PlantDraw
from mpc_clone.core.robot import Robot
from mpc_clone.core.robot.actuators import affine_law
from mpc_clone.core.sim import HOLD_OMEGA, ArmSim, StepInfo, demanded_torque


def perturbed_model(robot: Robot, draw: PlantDraw) -> mujoco.MjModel:
    """A copy of ``robot.model`` with the draw's masses, payload, damping, friction and gains."""
    m = _copy(robot.model)
    for b in np.flatnonzero(draw.body_scale != 1.0):
        m.body_mass[b] *= draw.body_scale[b]
        m.body_inertia[b] *= draw.body_scale[b]
    if draw.payload_kg > 0:
        _add_point_mass(m, int(m.site_bodyid[robot.site_id]), np.array(m.site_pos[robot.site_id]), draw.payload_kg)
    m.dof_damping[robot.dof_idx] += draw.extra_damping
    m.dof_frictionloss[robot.dof_idx] += draw.extra_friction
    for k, a in enumerate(robot.act_idx):
        m.actuator_gainprm[a, :3] *= draw.gain_scale[k]
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def _copy(model: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.deepcopy(model)


def _add_point_mass(m: mujoco.MjModel, body: int, at: np.ndarray, mass: float) -> None:
    """Add ``mass`` kg at ``at`` (body frame) to ``body``: its mass, centre of mass and inertia
    (the combined inertia tensor about the new centre, diagonalised into MuJoCo's principal frame)."""
    m0, c0 = float(m.body_mass[body]), np.array(m.body_ipos[body])
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.body_iquat[body])
    rot = rot.reshape(3, 3)
    total = m0 + mass
    com = (m0 * c0 + mass * at) / total

    def shift(mass_: float, r: np.ndarray) -> np.ndarray:  # parallel-axis term of a point at r from com
        return mass_ * (float(r @ r) * np.eye(3) - np.outer(r, r))

    inertia = rot @ np.diag(m.body_inertia[body]) @ rot.T + shift(m0, c0 - com) + shift(mass, at - com)
    values, vectors = np.linalg.eigh(inertia)
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] *= -1.0
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, vectors.flatten())
    m.body_mass[body] = total
    m.body_ipos[body] = com
    m.body_iquat[body] = quat
    m.body_inertia[body] = np.maximum(values, 1e-12)


class PerturbedSim(ArmSim):
    """``nominal``'s plant perturbed by ``draw`` (see the module's docstring).

    Args:
        nominal: the simulation the expert spec builds (its settings: actuation, control period,
            friction feed-forward, torque margin); it becomes the controller's nominal view.
        draw: the episode's plant.
    """

    def __init__(self, nominal: ArmSim, draw: PlantDraw):
        self.__dict__.update(nominal.__dict__)  # the feed-forward's settings, on nominal values
        self._nominal = nominal
        self.draw = draw
        self.model = perturbed_model(nominal.robot, draw)
        self.data = mujoco.MjData(self.model)
        self._vec = np.zeros(self.model.nv)
        self._res = np.zeros(self.model.nv)
        self._full_m = np.zeros((self.model.nv, self.model.nv))
        self._step1_done = False
        self._push_body = int(self.model.site_bodyid[self.robot.site_id])
        self._fifo: deque[np.ndarray] = deque()
        self._t = 0
        self._rng = np.random.default_rng(draw.noise_seed)
        self._obs = np.zeros(2 * self.n)
        self._noisy = draw.q_noise > 0 or draw.qd_noise > 0

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        super().reset(q, qd)
        self._fifo = deque(np.zeros(self.n) for _ in range(self.draw.delay_steps))
        self._t = 0
        self._rng = np.random.default_rng(self.draw.noise_seed)
        self._observe()

    def _observe(self) -> None:
        """This control step's measurement, and the nominal model set to it (what the controller reads)."""
        d, nd = self.data, self._nominal.data
        x = super().state()
        if self._noisy:
            n = self.n
            x[:n] += self._rng.normal(0.0, self.draw.q_noise, n)
            x[n:] += self._rng.normal(0.0, self.draw.qd_noise, n)
        self._obs = x
        nd.qpos[:] = d.qpos
        nd.qvel[:] = d.qvel
        nd.qpos[self._qidx] = x[: self.n]
        nd.qvel[self._didx] = x[self.n :]
        mujoco.mj_step1(self._nominal.model, nd)
        self._nominal._step1_done = True

    def state(self) -> np.ndarray:
        """``[q, qd]`` as measured at this control step (the true state plus noise)."""
        return self._obs.copy()

    def true_state(self) -> np.ndarray:
        return super().state()

    def observed_ee_pos(self) -> np.ndarray:
        """The end-effector position the nominal model puts at the measured joint angles."""
        return self._nominal.data.site_xpos[self.robot.site_id].copy()

    def bias(self) -> np.ndarray:
        return self._nominal.bias()

    def mass_matrix(self) -> np.ndarray:
        return self._nominal.mass_matrix()

    def torque_bounds(self):
        return self._nominal.torque_bounds()

    def torque_interval(self) -> tuple[np.ndarray, np.ndarray]:
        return self._nominal.torque_interval()

    # ------------------------------------------------------------------ stepping
    def step(self, u: np.ndarray) -> StepInfo:
        """Execute the command of ``delay_steps`` periods ago (``u`` joins the FIFO), under this
        step's pushes; then measure."""
        if not np.all(np.isfinite(u)):
            return StepInfo(torque=np.full(self.n, np.nan), saturated=0, unstable=True)
        self.last_command = np.array(u, dtype=float)  # what the controller sent (it does not see the delay)
        self.step_index += 1
        self._fifo.append(np.array(u, dtype=float))
        command = self._fifo.popleft()
        force = np.zeros(3)
        for start, steps, f in self.draw.pushes:
            if start <= self._t < start + steps:
                force += f
        self.data.xfrc_applied[self._push_body, :3] = force
        info = self._substeps(command)
        self._t += 1
        self._observe()
        return info

    def _substeps(self, u: np.ndarray) -> StepInfo:
        """The actuation loop of :class:`ArmSim` (plain motors and affine actuators, held non-arm
        actuators), its feed-forward on the nominal model at the true state; the torque reported is
        what the actuators applied (``qfrc_actuator``)."""
        m, d = self.model, self.data
        nm, nd = self._nominal.model, self._nominal.data
        computed = self.actuation == "computed_torque"
        dofs, acts = self._dof_list, [int(a) for a in self._aidx]
        laws, jfrc, affine = self._act_laws, self._jnt_frc, self._affine
        limits, inv_gear = self._limit_list, self._inv_gear_list
        damping, friction, inv_eps = self._damping_list, self._friction_list, self._inv_friction_eps
        held, hold_q0 = self._held_loop, self._hold_q0
        w, w2 = HOLD_OMEGA, HOLD_OMEGA * HOLD_OMEGA
        u_list = [float(v) for v in u]
        vec, res = self._nominal._vec, self._nominal._res
        if computed:
            vec[:] = 0.0
            vec[self._didx] = u
        inf = math.inf
        torque_sum = [0.0] * self.n
        sat = [0] * self.n
        warn0 = d.warning[self._bad_qacc].number
        for _ in range(self.substeps):
            if not self._step1_done:
                mujoco.mj_step1(m, d)
            self._step1_done = False
            nd.qpos[:] = d.qpos
            nd.qvel[:] = d.qvel
            mujoco.mj_step1(nm, nd)
            b = nd.qfrc_bias.tolist()
            v = d.qvel.tolist()
            lengths, velocities = d.actuator_length.tolist(), d.actuator_velocity.tolist()
            if computed:
                mujoco.mj_mulM(nm, nd, res, vec)
                mu_all = res.tolist()
            for k in range(self.n):
                j = dofs[k]
                if computed:
                    tau = demanded_torque(mu_all[j], b[j], damping[k], v[j], friction[k], inv_eps[k])
                else:
                    tau = u_list[k] + b[j]
                a = acts[k]
                if affine:
                    gain, off, t1, t2 = affine_law(laws[k], lengths[a], velocities[a])
                    j_lo, j_hi = jfrc[k]
                    if j_lo > -inf or j_hi < inf:
                        t1, t2 = max(t1, j_lo), min(t2, j_hi)
                else:
                    t1, t2 = -limits[k], limits[k]
                if tau > t2:
                    tau = t2
                    sat[k] += 1
                elif tau < t1:
                    tau = t1
                    sat[k] += 1
                if affine:
                    d.ctrl[a] = (tau / laws[k][6] - off) / gain if gain else 0.0
                else:
                    d.ctrl[a] = tau * inv_gear[k]
            for i, (a, law, adr, dof, mode, m0, damp) in enumerate(held):
                gain, off, _, _ = affine_law(law, lengths[a], velocities[a])
                gear, c_lo, c_hi, f_lo, f_hi = law[6:]
                if mode == "free":
                    force = 0.0
                else:
                    qd = v[dof]
                    force = (b[dof] + damp * qd + m0 * (w2 * (hold_q0[i] - d.qpos[adr]) - 2.0 * w * qd)) / gear
                    force = min(max(force, f_lo), f_hi)
                c = (force - off) / gain if gain else 0.0
                d.ctrl[a] = min(max(c, c_lo), c_hi)
            mujoco.mj_step2(m, d)
            applied = d.qfrc_actuator
            for k in range(self.n):
                torque_sum[k] += float(applied[dofs[k]])
        return self._finish(torque_sum, sat, warn0)


def make_plant(
    expert: ExpertSpecProtocol, robot: Robot, perturbation: PerturbationSpec | None, seed: int, index: int, stream: int
) -> ArmSim:
    """The simulation of episode ``index`` (``stream``: the episode stream of generation or
    evaluation): the expert spec's own when ``perturbation`` is none, else the perturbed plant."""
    sim = expert.make_sim(robot)
    if perturbation is None or perturbation.is_none:
        return sim
    return PerturbedSim(sim, perturbation.draw(robot, seed, index, stream))
