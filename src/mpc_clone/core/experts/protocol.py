"""The expert protocol: what every expert and every expert *spec* offers the pipeline.

An **expert** is built for one arm by its spec and then, per episode,

* ``reset(target)``: a new episode aiming at ``target``, a
  :class:`~mpc_clone.core.targets.Target`: the Cartesian position and the sampler's IK answer
  (``target.ik.q``). The linear expert uses the IK joint goal, the NMPC the position; whatever an
  expert keeps between decisions (warm starts, integrators) starts afresh here, so an episode's
  decisions depend on the episode alone (any number of workers make the same data). A moving task
  (``--task``, :mod:`mpc_clone.core.task`) gives the whole reference in ``target.reference``
  (Cartesian points, IK joints, velocities and accelerations per control step); the simulation's
  ``sim.step_index`` says which step a decision is for. The linear expert tracks it over its
  horizon; the NMPC refuses it; a user's expert may read it or refuse it;
* ``act(sim) -> Decision``: the action at the simulation's current state, in the dataset's action
  units (the simulation's actuation mode: rad/s^2 for ``computed_torque``, N*m beyond
  ``qfrc_bias`` for ``bias``), whether it solved, and the time it took (its own timing).

A **spec** (:class:`ExpertSpecProtocol`) is a frozen, serialisable description of one expert and
the plant it was designed for: ``make_expert(robot)``, ``make_sim(robot)`` (actuation, control
period), ``to_dict``/``to_json`` (recorded in dataset headers, checkpoints, export manifests and
evaluation JSON), ``fingerprint()`` (part of every cache key), ``closed_loop_cost(robot)`` (the
expert's *own* objective, what the evaluator's cost ratio is measured on), ``ik`` (the IK settings
of the target sampler) and ``with_actuation(mode)``. The kinds are ``linear`` (IK + linear MPC,
:mod:`mpc_clone.core.expert`), ``nmpc`` (:mod:`mpc_clone.core.nmpc_expert`) and ``user`` (a
controller named by import path, :mod:`.user`); :mod:`.registry` rebuilds any of them from a
record.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mpc_clone.core.episodes import EpisodeSpec
from mpc_clone.core.errors import InputError
from mpc_clone.core.ik import IKParams, IKResult
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ArmSim
from mpc_clone.core.targets import Target

__all__ = [
    "ClosedLoopCost",
    "Decision",
    "ExpertError",
    "ExpertProtocol",
    "ExpertSpecProtocol",
    "Target",
    "check_action",
    "joint_goal",
    "preflight",
    "target_of",
]


class ExpertError(InputError):
    """An expert cannot be built, or decided something unusable; the message names the expert."""


@dataclass
class Decision:
    """One decision: the action ``u`` (n,) in the dataset's units, whether the expert solved its
    problem (an unsolved step is a label the data marks invalid) and its wall time in s; an
    expert with a disturbance observer (the offset-free linear expert) also gives the estimate
    ``disturbance`` (n,) this decision used (the data store it per step), others None; with an
    assumed actuation delay also ``predicted`` (2n,), the state its MPC started from (the measured
    one carried through the commands in flight)."""

    u: np.ndarray
    solved: bool
    solve_time_s: float
    disturbance: np.ndarray | None = None
    predicted: np.ndarray | None = None


# a Decision's optional records: kept per step by run_expert_episode (its Trajectory's fields of
# the same names) and stored by the data (OPTIONAL_STEP_FIELDS)
DECISION_EXTRAS = ("disturbance", "predicted")


@runtime_checkable
class ExpertProtocol(Protocol):
    robot: Robot

    def reset(self, target: Target) -> None: ...

    def act(self, sim: ArmSim) -> Decision: ...


class ClosedLoopCost(Protocol):
    """An expert's own objective applied to a closed-loop episode: ``sum_t stage(x_t, p_t, u_t)``
    over the steps plus ``terminal(x_T, p_T)``, with ``x = [q, qd]`` (2n,), ``p`` the end-effector
    position (3,) and ``u`` the applied action (n,)."""

    name: str

    def stage(self, x: np.ndarray, ee: np.ndarray, u: np.ndarray, target: Target) -> float: ...

    def terminal(self, x: np.ndarray, ee: np.ndarray, target: Target) -> float: ...


@runtime_checkable
class ExpertSpecProtocol(Protocol):
    kind: str  # "linear", "nmpc", "user"

    @property
    def actuation(self) -> str: ...

    @property
    def control_period(self) -> float: ...

    @property
    def ik(self) -> IKParams: ...

    @property
    def label(self) -> str: ...

    def make_expert(self, robot: Robot) -> ExpertProtocol: ...

    def make_sim(self, robot: Robot) -> ArmSim: ...

    def closed_loop_cost(self, robot: Robot) -> ClosedLoopCost: ...

    def with_actuation(self, actuation: str) -> ExpertSpecProtocol: ...

    def to_dict(self) -> dict[str, Any]: ...

    def to_json(self) -> str: ...

    def fingerprint(self) -> str: ...


def target_of(position: np.ndarray, q: np.ndarray, converged: bool = True, residual: float = 0.0) -> Target:
    """A target from a Cartesian position and its IK joint goal (a dataset episode's ``targets[0]``
    and ``q_target``)."""
    ik = IKResult(q=np.asarray(q, dtype=float), converged=bool(converged), residual=float(residual), iterations=0)
    return Target(position=np.asarray(position, dtype=float), ik=ik)


def joint_goal(robot: Robot, q: np.ndarray) -> Target:
    """The target whose IK answer is the joint goal ``q``: its position is ``fk(q)``."""
    q = np.asarray(q, dtype=float)
    return target_of(robot.fk(q), q)


def check_action(u: Any, n: int, who: str, where: str = "act") -> np.ndarray:
    """``u`` as a finite float array of shape ``(n,)``, or one :class:`ExpertError` naming ``who``."""
    try:
        arr = np.asarray(u, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ExpertError(f"expert {who}: {where} returned {type(u).__name__}, not {n} numbers ({exc})") from exc
    if arr.shape != (n,):
        raise ExpertError(
            f"expert {who}: {where} returned shape {arr.shape}, expected ({n},): one action per arm joint, in the"
            " dataset's action units"
        )
    if not np.all(np.isfinite(arr)):
        raise ExpertError(f"expert {who}: {where} returned a non-finite action {arr.tolist()}")
    return arr


def preflight(spec: ExpertSpecProtocol, robot: Robot, episode: EpisodeSpec, expert=None, sim=None) -> Decision:
    """Build the expert (unless given) and let it decide once at ``episode``'s start state, in this
    process, before any work: a wrong import path, a factory that raises or an action of the wrong
    shape or non-finite is one :class:`ExpertError` naming the expert. Returns the decision."""
    expert = expert if expert is not None else spec.make_expert(robot)
    sim = sim if sim is not None else spec.make_sim(robot)
    sim.reset(episode.q0, episode.qd0)
    expert.reset(episode.target)
    dec = expert.act(sim)
    u = getattr(dec, "u", None)
    if u is None:
        raise ExpertError(f"expert {spec.label}: act returned {type(dec).__name__}, not a Decision")
    check_action(u, robot.n, spec.label)
    return dec
