"""The IK + MPC expert: IK once per target, MPC every control step, run in closed loop.

The expert's action is the MPC output ``u`` (what a policy learns); the simulation turns it into
a joint torque according to its actuation mode. The MPC's torque constraint is set from the
current state every step, so the labels are feasible for the actuators.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError
from mpc_clone.core.ik import IKParams, IKResult, IKSolver
from mpc_clone.core.mpc import LinearMPC, MPCParams
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION, ArmSim
from mpc_clone.core.stall import EpisodeMonitor, StallParams

# fast: the condensed QP; reference: the paper's Opti formulation with our constraints, strict
# OSQP settings; paper: the paper's Opti formulation, constraint set and OSQP settings
MPC_KINDS = ("fast", "reference", "paper")
DEFAULT_STALL = StallParams()


@dataclass(frozen=True)
class ExpertSpec:
    """Everything an expert's decisions depend on, and the plant it was designed for.

    One object names the expert for the dataset header, the expert cache, the evaluator and every
    runner: :meth:`make_expert` and :meth:`make_sim` are the only places an expert or a simulation
    for a control period is built, and :meth:`fingerprint` is the one key for caches.

    Args:
        actuation: simulation actuation mode (``bias`` is the paper's, ``computed_torque`` ours).
        control_period: seconds a control is held; also the MPC's model step.
        ik: IK settings.
        mpc: MPC weights, horizon and solver settings (its ``dt`` is set to ``control_period``).
        friction_compensation: the simulation's dry-friction feed-forward (``computed_torque``).
        torque_margin: fraction of each torque limit the MPC leaves unused.
        torque_constraint: keep the applied torque inside the actuator limits in the MPC (ours);
            ``False`` is the paper's constraint set, ``|u| <= u_max`` only, whose labels may ask
            for more than the actuators give.
        mpc_impl: ``fast`` (condensed QP), ``reference`` (the paper's ``Opti("conic")``, our
            constraints, strict settings) or ``paper`` (``Opti`` as the paper ran it).
    """

    actuation: str = DEFAULT_ACTUATION
    control_period: float = 0.05
    ik: IKParams = field(default_factory=IKParams)
    mpc: MPCParams = field(default_factory=MPCParams)
    friction_compensation: bool = True
    torque_margin: float = 0.1
    torque_constraint: bool = True
    mpc_impl: str = "fast"

    def __post_init__(self) -> None:
        if self.actuation not in ACTUATION_MODES:
            raise InputError(f"actuation must be one of {ACTUATION_MODES}, got {self.actuation!r}")
        if self.mpc_impl not in MPC_KINDS:
            raise InputError(f"mpc must be one of {MPC_KINDS}, got {self.mpc_impl!r}")
        if not self.control_period > 0:
            raise InputError(f"control period must be > 0 s, got {self.control_period}")
        if self.mpc.dt != self.control_period:
            object.__setattr__(self, "mpc", replace(self.mpc, dt=float(self.control_period)))

    def make_sim(self, robot: Robot) -> ArmSim:
        return ArmSim(
            robot,
            self.actuation,
            self.control_period,
            friction_compensation=self.friction_compensation,
            torque_margin=self.torque_margin,
        )

    def make_expert(self, robot: Robot) -> Expert:
        mpc = None
        if self.mpc_impl != "fast":
            from mpc_clone.core.mpc_reference import ReferenceMPC

            mpc = ReferenceMPC(robot.n, self.mpc, settings="strict" if self.mpc_impl == "reference" else "paper")
        return Expert(robot, self.ik, self.mpc, mpc=mpc, torque_constraint=self.torque_constraint)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ExpertSpec:
        """Inverse of :meth:`to_dict`; keys a file written by an older version lacks take defaults."""
        d = dict(d)
        if "mpc_implementation" in d:  # schema-1 headers before the spec existed
            d["mpc_impl"] = d.pop("mpc_implementation")
        ik = IKParams(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.pop("ik", {}).items()})
        mpc = MPCParams(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.pop("mpc", {}).items()})
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(ik=ik, mpc=mpc, **known)

    @classmethod
    def from_header(cls, header: dict[str, Any]) -> ExpertSpec:
        """The expert a dataset (or a checkpoint's copy of its header) was made with."""
        params = json.loads(str(header.get("expert_params") or "{}"))
        params.update(actuation=str(header["actuation"]), control_period=float(header["control_period"]))
        return cls.from_dict(params)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def fingerprint(self) -> str:
        """Short hash of every parameter (the package version is added by callers that cache)."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]


@dataclass
class Decision:
    u: np.ndarray
    solved: bool
    solve_time_s: float


class Expert:
    """IK + MPC controller for one arm.

    Build it through :meth:`ExpertSpec.make_expert` (the spec names everything it depends on).

    Args:
        robot: the arm.
        ik_params: IK settings (paper values by default).
        mpc_params: MPC settings (paper values by default).
        mpc: an MPC object with the :class:`LinearMPC` ``solve``/``reset`` interface, e.g. the
            paper-style :class:`~mpc_clone.core.mpc_reference.ReferenceMPC`.
        torque_constraint: pass the simulation's torque bounds (``sim.torque_bounds()``) to the MPC
            so that labels are feasible for the actuators; ``False``: the paper's ``|u| <= u_max``.
    """

    def __init__(
        self,
        robot: Robot,
        ik_params: IKParams | None = None,
        mpc_params: MPCParams | None = None,
        mpc: object | None = None,
        torque_constraint: bool = True,
    ):
        self.robot = robot
        self.torque_constraint = torque_constraint
        self.ik = IKSolver(robot, ik_params)
        self.mpc_params = mpc_params or MPCParams()
        self.mpc = mpc if mpc is not None else LinearMPC(robot.n, self.mpc_params)
        self.q_des: np.ndarray | None = None

    def set_joint_target(self, q_des: np.ndarray) -> None:
        self.q_des = np.asarray(q_des, dtype=float)
        self.mpc.reset()

    def set_target(self, p_des: np.ndarray) -> IKResult:
        """IK for ``p_des`` from the canonical start; the caller must check ``converged``."""
        res = self.ik.solve(p_des)
        self.set_joint_target(res.q)
        return res

    def act(self, sim: ArmSim) -> Decision:
        """One MPC decision at the simulation's current state."""
        if self.q_des is None:
            raise RuntimeError("Expert.act called before set_target")
        x0 = sim.state()
        x_ref = np.concatenate([self.q_des, np.zeros(self.robot.n)])
        if self.torque_constraint:
            tmap, lo, hi = sim.torque_bounds()
            sol = self.mpc.solve(x0, x_ref, tmap, lo, hi)
        else:
            sol = self.mpc.solve(x0, x_ref)
        u = sol.u if sol.solved else np.zeros(self.robot.n)  # unsolved: hold (compensation only)
        sim.last_solved = bool(sol.solved)  # what a stall diagnosis reads (mpc_infeasible)
        return Decision(u=u, solved=sol.solved, solve_time_s=sol.solve_time_s)


@dataclass
class Trajectory:
    """One expert episode; arrays are per control step (T = steps run)."""

    states: np.ndarray  # (T, 2n) [q, qd] before the decision
    targets: np.ndarray  # (T, 3)
    actions: np.ndarray  # (T, n) MPC output u (zero where unsolved)
    torques: np.ndarray  # (T, n) mean applied joint torque over the period
    ee_pos: np.ndarray  # (T, 3) end-effector position before the decision
    solved: np.ndarray  # (T,) bool
    solve_time_s: np.ndarray  # (T,)
    saturated: np.ndarray  # (T,) clamped (joint, substep) pairs
    final_ee_pos: np.ndarray  # (3,) after the last step
    final_error: float  # |p_des - final_ee_pos|
    reached: bool  # ever inside the stop tolerance (2 cm by default)
    unstable: bool
    ik: IKResult
    # why the episode ended outside the stall tolerance (1 cm): '' when it did not (see core/stall.py)
    stop_reason: str = ""
    stop_detail: str = ""
    stop_step: int | None = None  # control step of the stall that ended the episode

    def __len__(self) -> int:
        return len(self.states)


def run_expert_episode(
    expert: Expert,
    sim: ArmSim,
    target: np.ndarray,
    q0: np.ndarray,
    qd0: np.ndarray | None = None,
    steps: int = 150,
    stop_tol: float | None = None,
    reach_tol: float = 0.02,
    ik: IKResult | None = None,
    executed_noise: np.ndarray | None = None,
    stall: StallParams | None = DEFAULT_STALL,
) -> Trajectory:
    """Run the expert from ``(q0, qd0)`` towards ``target``.

    Args:
        expert: the controller.
        sim: the simulation (reset here).
        target: Cartesian target (3,).
        q0: initial joint angles.
        qd0: initial joint velocities (zero when ``None``).
        steps: control steps at most.
        stop_tol: stop at the first step whose end-effector error is below this (the paper's
            profile uses 0.02); run the full horizon when ``None``.
        reach_tol: tolerance of the ``reached`` flag.
        ik: an IK answer already computed for ``target`` (the samplers compute one).
        executed_noise: ``(steps, n)`` added to the action the simulation executes (DART); the
            recorded action stays the expert's clean action at the visited state.
        stall: a stall (no progress for ``stall.window`` steps outside ``stall.tol``) with a
            diagnosed cause (contact, joint limit, torque saturation, IK, MPC) ends the episode
            with that reason; one without a cause (``no_progress``: e.g. DART noise holding the
            arm near its target) runs on to the horizon; ``None`` runs on whatever happens.
    """
    n = expert.robot.n
    target = np.asarray(target, dtype=float)
    if ik is None:
        ik = expert.set_target(target)
    else:
        expert.set_joint_target(ik.q)
    sim.reset(q0, qd0)
    states = np.zeros((steps, 2 * n))
    actions = np.zeros((steps, n))
    torques = np.zeros((steps, n))
    ee = np.zeros((steps, 3))
    solved = np.zeros(steps, dtype=bool)
    solve_time = np.zeros(steps)
    saturated = np.zeros(steps, dtype=np.int32)
    reached, unstable, stopped, t = False, False, False, 0
    monitor = EpisodeMonitor(expert.robot, ik.q, ik.converged, ik.residual, stall or StallParams(), sim.substeps)
    for t in range(steps):
        states[t] = sim.state()
        ee[t] = sim.ee_pos()
        err = float(np.linalg.norm(target - ee[t]))
        reached |= err < reach_tol
        if stop_tol is not None and err < stop_tol:
            stopped = True
            break
        dec = expert.act(sim)
        actions[t], solved[t], solve_time[t] = dec.u, dec.solved, dec.solve_time_s
        info = sim.step(dec.u if executed_noise is None else dec.u + executed_noise[t])
        torques[t], saturated[t] = info.torque, info.saturated
        if info.unstable:
            unstable = True
            t += 1
            break
        if monitor.update(t, err, sim.data, info, dec.solved) and stall is not None:
            if monitor.stall is not None and monitor.stall.reason != "no_progress":
                t += 1  # blocked for a reason (contact, a joint limit, saturation, IK, MPC): stop here
                break
            # no progress and no cause (e.g. DART noise keeping the arm near the target): the
            # episode goes on to the horizon, holding data is what it is for
    else:
        t = steps
    final = sim.ee_pos()
    final_error = float(np.linalg.norm(target - final))
    reached |= final_error < reach_tol
    why = monitor.result(0.0 if stopped else final_error, sim.data, "unstable simulation" if unstable else None)
    return Trajectory(
        states=states[:t],
        targets=np.tile(target, (t, 1)),
        actions=actions[:t],
        torques=torques[:t],
        ee_pos=ee[:t],
        solved=solved[:t],
        solve_time_s=solve_time[:t],
        saturated=saturated[:t],
        final_ee_pos=final,
        final_error=final_error,
        reached=reached,
        unstable=unstable,
        ik=ik,
        stop_reason=why.reason,
        stop_detail=why.detail,
        stop_step=why.step,
    )


def label_states(
    expert: Expert, sim: ArmSim, q_target: np.ndarray, states: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The expert's action at each of ``states (T, 2n)`` of one episode aiming at ``q_target``.

    Used wherever a state the expert did not visit needs a label: DAgger (states the policy
    visited), DART and relabelled noise (perturbed states). The MPC is reset once, then the
    states are labelled in order (warm starts from the previous state's plan change iterations,
    not the optimum), so the labels are a function of the episode alone.

    Returns:
        ``(actions (T, n), solved (T,) bool)``; an unsolved step has action 0 and ``solved=False``.
    """
    n = expert.robot.n
    expert.set_joint_target(q_target)
    actions = np.zeros((len(states), n))
    solved = np.zeros(len(states), dtype=bool)
    for t, x in enumerate(np.asarray(states, dtype=float)):
        sim.reset(x[:n], x[n:])
        dec = expert.act(sim)
        actions[t], solved[t] = dec.u, dec.solved
    return actions, solved
