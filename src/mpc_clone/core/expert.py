"""The IK + MPC expert (kind ``linear``): IK once per target, a linear MPC every control step.

The expert's action is the MPC output ``u`` (what a policy learns); the simulation turns it into
a joint torque according to its actuation mode. The MPC's torque constraint is set from the
current state every step, so the labels are feasible for the actuators. It speaks the expert
protocol of :mod:`mpc_clone.core.experts` (``reset(target)`` uses the target's IK answer); the
episode runner and the labeller every kind shares are re-exported here, where they were first.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from mpc_clone.core.errors import InputError
from mpc_clone.core.experts.episode import DEFAULT_STALL, Trajectory, label_states, run_expert_episode
from mpc_clone.core.experts.protocol import Decision, Target
from mpc_clone.core.ik import IKParams, IKResult, IKSolver
from mpc_clone.core.mpc import LinearMPC, MPCParams, cost_weights
from mpc_clone.core.observer import DisturbanceObserver, ObserverParams
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION, ArmSim

__all__ = [
    "DEFAULT_STALL",
    "MPC_KINDS",
    "Decision",
    "DisturbanceObserver",
    "Expert",
    "ExpertSpec",
    "JointSpaceCost",
    "Trajectory",
    "label_states",
    "run_expert_episode",
]

# fast: the condensed QP; reference: the paper's Opti formulation with our constraints, strict
# OSQP settings; paper: the paper's Opti formulation, constraint set and OSQP settings
MPC_KINDS = ("fast", "reference", "paper")


@dataclass(frozen=True)
class ExpertSpec:
    """Everything an expert's decisions depend on, and the plant it was designed for.

    One object names the expert for the dataset header, the expert cache, the evaluator and every
    runner: :meth:`make_expert` and :meth:`make_sim` are the only places an expert or a simulation
    for a control period is built, and :meth:`fingerprint` is the one key for caches. Its
    :meth:`to_dict` carries no ``kind`` key: records without one are this kind (every file written
    before there were other kinds), and the fingerprint stays what it was.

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
        offset_free: offset-free MPC (fast MPC only): one integrating acceleration disturbance
            per joint, ``qdd = u + d``, estimated by a Luenberger observer
            (:class:`DisturbanceObserver`) and fed into the MPC's prediction as the steady-state
            control ``u_s = -d`` (Pannocchia & Rawlings 2003); removes the constant offset that
            unmodelled friction and model error leave. Recorded only when on, so the plain
            expert's record and fingerprint are what they were.
        observer_gain: the observer's gain per control step, in (0, 1] (1: the last step's
            acceleration residual; smaller: a slower, less noisy estimate). 0.2 with
            ``assumed_delay`` 1: the pair measured to hold 0, 1 and 2 periods of actual delay
            without a limit cycle (0.3 chatters at 0 and 2; README "When the model is wrong",
            ``tools/observer_settings.py``); records written before it state their 0.5.
        assumed_delay: control periods of actuation delay the offset-free expert compensates: its
            observer compares against the command executed that long ago and the MPC starts from
            the state predicted through the commands still in flight (a Smith predictor). 1 (the
            default): the middle of 0 to 2 periods, which it then holds; 0: none, and a record
            without the key (every file written before this default) means 0. Offset-free only.
    """

    actuation: str = DEFAULT_ACTUATION
    control_period: float = 0.05
    ik: IKParams = field(default_factory=IKParams)
    mpc: MPCParams = field(default_factory=MPCParams)
    friction_compensation: bool = True
    torque_margin: float = 0.1
    torque_constraint: bool = True
    mpc_impl: str = "fast"
    offset_free: bool = False
    observer_gain: float = 0.2
    assumed_delay: int = 1

    kind: ClassVar[str] = "linear"

    def __post_init__(self) -> None:
        if self.actuation not in ACTUATION_MODES:
            raise InputError(f"actuation must be one of {ACTUATION_MODES}, got {self.actuation!r}")
        if self.mpc_impl not in MPC_KINDS:
            raise InputError(f"mpc must be one of {MPC_KINDS}, got {self.mpc_impl!r}")
        if not self.control_period > 0:
            raise InputError(f"control period must be > 0 s, got {self.control_period}")
        if not isinstance(self.offset_free, bool):
            raise InputError(f"offset_free must be true or false, got {self.offset_free!r}")
        if self.offset_free and self.mpc_impl != "fast":
            raise InputError(f"offset_free needs the fast MPC, not mpc {self.mpc_impl!r}")
        if not 0 < self.observer_gain <= 1:
            raise InputError(f"observer_gain must be in (0, 1], got {self.observer_gain}")
        delay = self.assumed_delay
        if isinstance(delay, bool) or not isinstance(delay, (int, float)) or delay != int(delay) or delay < 0:
            raise InputError(f"assumed_delay must be whole control periods >= 0, got {self.assumed_delay!r}")
        object.__setattr__(self, "assumed_delay", int(self.assumed_delay))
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

    @property
    def label(self) -> str:
        return f"linear MPC ({self.mpc_impl}{', offset-free' if self.offset_free else ''})"

    def with_actuation(self, actuation: str) -> ExpertSpec:
        return replace(self, actuation=actuation)

    def closed_loop_cost(self, robot: Robot) -> JointSpaceCost:
        return JointSpaceCost(robot.n, self.mpc)

    def make_expert(self, robot: Robot) -> Expert:
        mpc = None
        if self.mpc_impl != "fast":
            from mpc_clone.core.mpc_reference import ReferenceMPC

            mpc = ReferenceMPC(robot.n, self.mpc, settings="strict" if self.mpc_impl == "reference" else "paper")
        params = self.observer_params()
        observer = None if params is None else params.make(robot.n)
        return Expert(robot, self.ik, self.mpc, mpc=mpc, torque_constraint=self.torque_constraint, observer=observer)

    def observer_params(self) -> ObserverParams | None:
        """The offset-free expert's observer (gain, assumed delay, control period); None for the
        plain expert. A policy in the ``joint_error_observer`` mode runs the same one."""
        if not self.offset_free:
            return None
        return ObserverParams(gain=self.observer_gain, delay=self.assumed_delay, dt=self.control_period)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["mpc"] = self.mpc.to_dict()  # the default Euler model unrecorded: fingerprints as before
        if not self.offset_free:  # the plain expert's record (and fingerprint) as before the option
            for key in ("offset_free", "observer_gain", "assumed_delay"):
                d.pop(key)
        elif not self.assumed_delay:  # no delay assumed: the record as before the option
            d.pop("assumed_delay")
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ExpertSpec:
        """Inverse of :meth:`to_dict`; keys a file written by an older version lacks take defaults."""
        d = dict(d)
        kind = d.pop("kind", cls.kind)
        if kind != cls.kind:
            raise InputError(f"not a linear expert (kind {kind!r})")
        if "mpc_implementation" in d:  # schema-1 headers before the spec existed
            d["mpc_impl"] = d.pop("mpc_implementation")
        ik = IKParams(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.pop("ik", {}).items()})
        mpc = MPCParams(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.pop("mpc", {}).items()})
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if known.get("offset_free"):  # an offset-free record without the key assumed no delay
            known.setdefault("assumed_delay", 0)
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


class JointSpaceCost:
    """The linear MPC's objective on a closed-loop episode: ``|x - x_ref|_Q^2 + |u|_R^2`` per step
    and ``|x_T - x_ref|_QN^2`` at the end, ``x_ref = [q_des, 0]`` with ``q_des`` the target's IK
    answer (Q, R, Q_N of the MPC's parameters)."""

    name = "linear MPC: joint-space |x - [q_des, 0]|_Q^2 + |u|_R^2, terminal Q_N"

    def __init__(self, n: int, params: MPCParams):
        self.n = n
        self.w_q, self.w_r, self.w_qn = (np.diag(m) for m in cost_weights(n, params))

    def _dx(self, x: np.ndarray, target: Target) -> np.ndarray:
        ref = target.reference  # a moving task's target at its step: the reference's joint velocity too
        qd = np.zeros(self.n) if ref is None else ref.velocities[target.step]
        return x - np.concatenate([target.ik.q, qd])

    def stage(self, x: np.ndarray, ee: np.ndarray, u: np.ndarray, target: Target) -> float:
        return float(self._dx(x, target) ** 2 @ self.w_q + u**2 @ self.w_r)

    def terminal(self, x: np.ndarray, ee: np.ndarray, target: Target) -> float:
        return float(self._dx(x, target) ** 2 @ self.w_qn)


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
        observer: a :class:`DisturbanceObserver` (offset-free MPC), reset with every target.
    """

    def __init__(
        self,
        robot: Robot,
        ik_params: IKParams | None = None,
        mpc_params: MPCParams | None = None,
        mpc: object | None = None,
        torque_constraint: bool = True,
        observer: DisturbanceObserver | None = None,
    ):
        self.robot = robot
        self.observer = observer
        self.torque_constraint = torque_constraint
        self.ik = IKSolver(robot, ik_params)
        self.mpc_params = mpc_params or MPCParams()
        self.mpc = mpc if mpc is not None else LinearMPC(robot.n, self.mpc_params)
        self.q_des: np.ndarray | None = None
        self.reference = None  # a moving task's Reference (core/task.py): tracked with preview

    def reset(self, target: Target) -> None:
        """A new episode: aim at the target's IK answer (the MPC starts cold); a moving task's
        target carries its whole reference, which the MPC then tracks over its horizon."""
        if target.reference is not None and not isinstance(self.mpc, LinearMPC):
            raise InputError("a moving reference (--task) needs the fast MPC (mpc: fast), not the paper-style Opti MPC")
        self.set_joint_target(target.ik.q)
        self.reference = target.reference

    def set_joint_target(self, q_des: np.ndarray) -> None:
        self.q_des = np.asarray(q_des, dtype=float)
        self.reference = None
        self.mpc.reset()
        if self.observer is not None:
            self.observer.reset()

    def set_target(self, p_des: np.ndarray) -> IKResult:
        """IK for ``p_des`` from the canonical start; the caller must check ``converged``."""
        res = self.ik.solve(p_des)
        self.set_joint_target(res.q)
        return res

    def act(self, sim: ArmSim) -> Decision:
        """One MPC decision at the simulation's current state."""
        if self.q_des is None:
            raise RuntimeError("Expert.act called before reset")
        x0 = sim.state()
        # the MPC plans from the state the commands in flight lead to: D periods ahead with an
        # assumed delay of D, so a moving reference is read from that step on as well
        ahead = sim.step_index + (self.observer.delay if self.observer is not None else 0)
        if self.reference is None:
            x_ref = np.concatenate([self.q_des, np.zeros(self.robot.n)])
        else:  # the reference over the horizon, from the control step the plan starts at
            x_ref = self.reference.joint_window(ahead, self.mpc_params.horizon + 1)
        shift, x_start = {}, x0
        if self.reference is not None:
            shift["u_ref"] = self.reference.accel_window(ahead, self.mpc_params.horizon)
        if self.observer is not None:
            shift["u_shift"] = -self.observer.update(x0, sim.last_command)
            x_start = self.observer.predict(x0)  # x0 itself unless a delay is assumed
        if self.torque_constraint:
            tmap, lo, hi = sim.torque_bounds()
            sol = self.mpc.solve(x_start, x_ref, tmap, lo, hi, **shift)
        else:
            sol = self.mpc.solve(x_start, x_ref, **shift)
        u = sol.u if sol.solved else np.zeros(self.robot.n)  # unsolved: hold (compensation only)
        disturbance = predicted = None
        if self.observer is not None:
            disturbance = self.observer.d.copy()  # the estimate this decision used (the data record it)
            predicted = np.array(x_start, dtype=float) if self.observer.delay else None  # the MPC's start
            self.observer.record(x0, u)
        sim.last_solved = bool(sol.solved)  # what a stall diagnosis reads (mpc_infeasible)
        return Decision(u=u, solved=sol.solved, solve_time_s=sol.solve_time_s, disturbance=disturbance,
                        predicted=predicted)  # fmt: skip
