"""The nonlinear-MPC expert (kind ``nmpc``): a Cartesian target per episode, one NMPC solve per step.

It speaks the expert protocol of :mod:`mpc_clone.core.experts` (``reset(target)`` per episode
aims at the target's Cartesian position, ``act(sim) -> Decision``), so every runner of the
pipeline runs it unchanged, and :class:`NMPCExpertSpec` is a spec of that protocol
(``make_sim``, ``make_expert``, ``to_dict`` / ``from_dict``, ``fingerprint``,
``closed_loop_cost``: the NMPC's own stage and terminal costs). No IK runs at decision time: the
NMPC's cost is the end-effector's Cartesian error through the forward kinematics in CasADi.

The plant is :class:`~mpc_clone.core.sim.ArmSim` in the NMPC's actuation mode; the action ``u``
(what a dataset stores and a policy clones) is, in the default ``bias`` mode, the joint torque
beyond ``qfrc_bias`` that the simulation adds at every physics substep.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from mpc_clone.core.episodes import EpisodeSpec
from mpc_clone.core.errors import InputError
from mpc_clone.core.experts.episode import Trajectory, run_expert_episode
from mpc_clone.core.experts.protocol import Decision, Target
from mpc_clone.core.ik import IKParams, IKSolver
from mpc_clone.core.nmpc import NMPC, NMPC_ACTUATIONS, NMPCParams, NMPCSolution
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ArmSim
from mpc_clone.core.stall import StallParams

EXPERT_KIND = "nmpc"


@dataclass(frozen=True)
class NMPCExpertSpec:
    """Everything the NMPC expert's decisions depend on, and the plant it was designed for.

    Args:
        nmpc: model, weights, limits and solver (its ``dt`` is set to ``control_period``).
        control_period: seconds a control is held; also the NMPC's period.
        friction_compensation: the simulation's dry-friction feed-forward (``computed_torque``
            only; the ``bias`` plant has none).
    """

    nmpc: NMPCParams = field(default_factory=NMPCParams)
    control_period: float = 0.05
    friction_compensation: bool = True

    kind: ClassVar[str] = EXPERT_KIND

    def __post_init__(self) -> None:
        if not self.control_period > 0:
            raise InputError(f"control period must be > 0 s, got {self.control_period}")
        if self.nmpc.dt != self.control_period:
            object.__setattr__(self, "nmpc", replace(self.nmpc, dt=float(self.control_period)))

    @property
    def actuation(self) -> str:
        return self.nmpc.actuation

    @property
    def ik(self) -> IKParams:
        """The target sampler's IK (the NMPC itself runs none: its cost is Cartesian)."""
        return IKParams()

    @property
    def label(self) -> str:
        return f"NMPC ({self.nmpc.solver}, {self.nmpc.hessian} Hessian, {self.actuation})"

    def with_actuation(self, actuation: str) -> NMPCExpertSpec:
        if actuation not in NMPC_ACTUATIONS:
            raise InputError(f"the NMPC models the actuation modes {NMPC_ACTUATIONS}, not {actuation!r}")
        return replace(self, nmpc=replace(self.nmpc, actuation=actuation))

    def closed_loop_cost(self, robot: Robot) -> NMPCCost:
        return NMPCCost(robot, self.nmpc)

    def make_sim(self, robot: Robot) -> ArmSim:
        """The plant the NMPC's model describes."""
        return ArmSim(
            robot,
            self.actuation,
            self.control_period,
            friction_compensation=self.friction_compensation,
            torque_margin=self.nmpc.torque_margin,
        )

    def make_expert(self, robot: Robot) -> NMPCExpert:
        return NMPCExpert(robot, self)

    def to_dict(self) -> dict[str, Any]:
        d = {"kind": EXPERT_KIND, **asdict(self)}
        if not self.nmpc.goal_posture_weight:  # records (and fingerprints) from before the term
            del d["nmpc"]["goal_posture_weight"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NMPCExpertSpec:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        kind = d.pop("kind", EXPERT_KIND)
        if kind != EXPERT_KIND:
            raise InputError(f"not an NMPC expert (kind {kind!r})")
        nmpc_d = dict(d.pop("nmpc", {}))
        nmpc_d.setdefault("goal_posture_weight", 0.0)  # a record from before the term had none
        nmpc = NMPCParams(**nmpc_d)
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(nmpc=nmpc, **known)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def fingerprint(self) -> str:
        """Short hash of every parameter and of the CasADi build that solves the problem (its IPOPT
        and MUMPS decide the iterates; the package version is added by callers that cache)."""
        text = self.to_json() + "\0casadi " + ca.__version__
        return hashlib.sha256(text.encode()).hexdigest()[:16]


class NMPCCost:
    """The NMPC's own objective on a closed-loop episode (:func:`mpc_clone.core.nmpc_ocp.transcribe`'s
    ``stage_cost`` and ``terminal_cost``, in NumPy with the measured end-effector position):
    ``w_p |p - p_des|^2 + w_v |qd|^2 + w_post |q - q_home|^2 + w_goal |q - q_goal|^2 + w_u |u|^2``
    per step and ``w_pN |p - p_des|^2 + w_vN |qd|^2`` at the end, ``p_des`` the target's position
    and ``q_goal`` its IK answer."""

    name = (
        "NMPC: Cartesian w_p |p - p_des|^2 + w_v |qd|^2 + w_post |q - q_home|^2 + w_goal |q - q_goal|^2"
        " + w_u |u|^2, terminal w_pN, w_vN"
    )

    def __init__(self, robot: Robot, params: NMPCParams):
        self.n, self.home, self.p = robot.n, robot.home.copy(), params

    def stage(self, x: np.ndarray, ee: np.ndarray, u: np.ndarray, target: Target) -> float:
        p, n = self.p, self.n
        e = ee - target.position
        value = p.position_weight * float(e @ e) + p.velocity_weight * float(x[n:] @ x[n:])
        if p.posture_weight:
            value += p.posture_weight * float(np.sum((x[:n] - self.home) ** 2))
        if p.goal_posture_weight:
            value += p.goal_posture_weight * float(np.sum((x[:n] - target.ik.q) ** 2))
        return value + p.effort_weight * float(u @ u)

    def terminal(self, x: np.ndarray, ee: np.ndarray, target: Target) -> float:
        e, qd = ee - target.position, x[self.n :]
        return self.p.terminal_position_weight * float(e @ e) + self.p.terminal_velocity_weight * float(qd @ qd)


class NMPCExpert:
    """The NMPC controller of one arm; build it through :meth:`NMPCExpertSpec.make_expert`.

    Args:
        robot: the arm.
        spec: the expert (default parameters when ``None``).
    """

    def __init__(self, robot: Robot, spec: NMPCExpertSpec | None = None):
        self.robot = robot
        self.spec = spec or NMPCExpertSpec()
        self.mpc = NMPC(robot, self.spec.nmpc)
        self.p_des: np.ndarray | None = None
        self.q_goal: np.ndarray | None = None  # the goal's joint configuration (goal_posture_weight)
        self.last: NMPCSolution | None = None  # the last solve (plan, predicted states, status)

    def reset(self, target: Target) -> None:
        """A new episode aiming at the target's Cartesian position (the next solve starts cold)."""
        if target.reference is not None:
            raise InputError(
                "the NMPC expert holds one Cartesian target; a moving reference (--task) needs the linear expert"
            )
        self.set_target(target.position, target.ik.q)

    def set_target(self, p_des: np.ndarray, q_goal: np.ndarray | None = None) -> None:
        """Aim at the Cartesian point ``p_des`` (3,); a new episode (the next solve starts cold).

        ``q_goal`` is the goal's joint configuration the ``goal_posture_weight`` term pulls
        towards (the pipeline passes the target sampler's IK answer); without it, and with that
        weight on, the expert's own IK finds one."""
        p_des = np.asarray(p_des, dtype=float)
        if p_des.shape != (3,) or not np.all(np.isfinite(p_des)):
            raise InputError(f"an NMPC target is a finite 3-vector, got {p_des!r}")
        if q_goal is None and self.spec.nmpc.goal_posture_weight:
            res = IKSolver(self.robot, self.spec.ik).solve(p_des)
            if not res.converged:
                where = f"{p_des.tolist()} (residual {res.residual:.3g} m)"
                raise InputError(f"no IK solution for the NMPC's target {where}")
            q_goal = res.q
        self.p_des = p_des
        self.q_goal = None if q_goal is None else np.asarray(q_goal, dtype=float).copy()
        self.mpc.reset()

    def set_joint_target(self, q_des: np.ndarray) -> None:
        """A joint goal, as the pipeline passes the sampler's IK answer: aim at its end-effector
        position ``fk(q_des)``, on ``q_des``'s branch when ``goal_posture_weight`` is on."""
        q_des = np.asarray(q_des, dtype=float)
        self.set_target(self.robot.fk(q_des), q_des)

    def torque_bounds(self, sim: ArmSim) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the applied joint torque the NMPC may plan with, from the actuators' interval
        at the simulation's current state (margin and frictionloss taken off)."""
        lo, hi = sim.torque_interval()
        return self.mpc.torque_interval(lo, hi, self.robot.frictionloss)

    def act(self, sim: ArmSim) -> Decision:
        """One NMPC decision at the simulation's current state (zero when the solve failed)."""
        if self.p_des is None:
            raise RuntimeError("NMPCExpert.act called before reset")
        if sim.actuation != self.spec.actuation:
            raise InputError(
                f"the NMPC models the {self.spec.actuation!r} plant but the simulation runs {sim.actuation!r}"
            )
        lo, hi = self.torque_bounds(sim)
        sol = self.mpc.solve(sim.state(), self.p_des, lo, hi, q_goal=self.q_goal)
        self.last = sol
        u = sol.u if sol.solved else np.zeros(self.robot.n)
        sim.last_solved = bool(sol.solved)
        return Decision(u=u, solved=bool(sol.solved), solve_time_s=sol.solve_time_s)


def run_nmpc_episode(
    expert: NMPCExpert,
    sim: ArmSim,
    spec: EpisodeSpec,
    steps: int = 150,
    stop_tol: float | None = None,
    executed_noise: np.ndarray | None = None,
    stall: StallParams | None = None,
) -> Trajectory:
    """One closed-loop episode of the NMPC expert on ``spec`` (the same runner as the linear
    expert's; the sampler's IK answer is what the stall diagnosis compares joint errors with, and
    the NMPC aims at the target's Cartesian position).

    Args:
        expert: the NMPC expert.
        sim: its plant (:meth:`NMPCExpertSpec.make_sim`).
        spec: the episode (target, start).
        steps: control steps.
        stop_tol: stop at the first entry into this tolerance (the paper's data profile), or run on.
        executed_noise: DART noise ``(steps, n)`` on the executed action.
        stall: stall diagnosis (``None``: run the full horizon whatever happens).
    """
    return run_expert_episode(
        expert,
        sim,
        spec.target.position,
        spec.q0,
        spec.qd0,
        steps=steps,
        stop_tol=stop_tol,
        ik=spec.target.ik,
        executed_noise=executed_noise,
        stall=stall,
    )
