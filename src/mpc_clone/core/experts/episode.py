"""The closed-loop episode of any expert, and the expert's labels at given states.

:func:`run_expert_episode` is what data generation (plain and DART) runs, for every kind of expert
(:mod:`.protocol`); :func:`label_states` labels states the expert did not visit (relabelled noise,
DART), :func:`label_trajectory` the states of a closed loop the expert did not run (DAgger).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_clone.core.experts.protocol import DECISION_EXTRAS, ExpertProtocol, Target, joint_goal
from mpc_clone.core.ik import IKResult, IKSolver
from mpc_clone.core.sim import ArmSim
from mpc_clone.core.stall import EpisodeMonitor, StallParams

DEFAULT_STALL = StallParams()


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
    # (T, n) the disturbance estimate each decision used (an expert with an observer); None otherwise
    disturbance: np.ndarray | None = None
    # (T, 2n) the state each decision's MPC started from (an observer assuming a delay); None otherwise
    predicted: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.states)


def keep_extras(extras: dict[str, np.ndarray], dec, t: int, steps: int) -> None:
    """Store decision ``t``'s optional records (:data:`DECISION_EXTRAS`, those it gives) in ``extras``
    (one ``(steps, k)`` array per record, made at its first value)."""
    for key in DECISION_EXTRAS:
        value = getattr(dec, key, None)
        if value is not None:
            extras.setdefault(key, np.zeros((steps, len(value))))[t] = value


def run_expert_episode(
    expert: ExpertProtocol,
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
    reference=None,
) -> Trajectory:
    """Run the expert from ``(q0, qd0)`` towards ``target``.

    Args:
        expert: the expert (reset here with the target and its IK answer).
        sim: the simulation (reset here).
        target: Cartesian target (3,).
        q0: initial joint angles.
        qd0: initial joint velocities (zero when ``None``).
        steps: control steps at most.
        stop_tol: stop at the first step whose end-effector error is below this (the paper's
            profile uses 0.02); run the full horizon when ``None``.
        reach_tol: tolerance of the ``reached`` flag.
        ik: an IK answer already computed for ``target`` (the samplers compute one); when
            ``None``, the expert's own IK solves it (the linear expert's ``ik``), else the default IK.
        executed_noise: ``(steps, n)`` added to the action the simulation executes (DART); the
            recorded action stays the expert's clean action at the visited state.
        stall: a stall (no progress for ``stall.window`` steps outside ``stall.tol``) with a
            diagnosed cause (contact, joint limit, torque saturation, IK, MPC) ends the episode
            with that reason; one without a cause (``no_progress``: e.g. DART noise holding the
            arm near its target) runs on to the horizon; ``None`` runs on whatever happens.
        reference: a moving task's :class:`~mpc_clone.core.task.Reference` (``target`` is then
            its first point): the expert tracks it, errors are to the reference point of each
            step, and the episode runs to the horizon (no early stop, no stall diagnosis).
    """
    n = expert.robot.n
    target = np.asarray(target, dtype=float)
    if ik is None:
        solver = getattr(expert, "ik", None)
        ik = (solver if isinstance(solver, IKSolver) else IKSolver(expert.robot)).solve(target)
    expert.reset(Target(position=target, ik=ik, reference=reference))
    sim.reset(q0, qd0)
    if reference is not None:
        stop_tol, stall = None, None
    goal = (lambda t: target) if reference is None else (lambda t: reference.positions[reference.index(t)])
    states = np.zeros((steps, 2 * n))
    actions = np.zeros((steps, n))
    torques = np.zeros((steps, n))
    ee = np.zeros((steps, 3))
    solved = np.zeros(steps, dtype=bool)
    solve_time = np.zeros(steps)
    saturated = np.zeros(steps, dtype=np.int32)
    extras: dict[str, np.ndarray] = {}  # a decision's optional records (DECISION_EXTRAS), when it gives them
    reached, unstable, stopped, t = False, False, False, 0
    monitor = EpisodeMonitor(expert.robot, ik.q, ik.converged, ik.residual, stall or StallParams(), sim.substeps)
    for t in range(steps):
        states[t] = sim.state()
        ee[t] = sim.ee_pos()
        err = float(np.linalg.norm(goal(t) - ee[t]))
        reached |= err < reach_tol
        if stop_tol is not None and err < stop_tol:
            stopped = True
            break
        dec = expert.act(sim)
        actions[t], solved[t], solve_time[t] = dec.u, dec.solved, dec.solve_time_s
        keep_extras(extras, dec, t, steps)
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
    final_error = float(np.linalg.norm(goal(t) - final))
    reached |= final_error < reach_tol
    why = monitor.result(0.0 if stopped else final_error, sim.data, "unstable simulation" if unstable else None)
    return Trajectory(
        states=states[:t],
        targets=np.tile(target, (t, 1)) if reference is None else reference.positions[reference.index(np.arange(t))],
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
        **{key: extras[key][:t] if key in extras else None for key in DECISION_EXTRAS},
    )


@dataclass
class Labels:
    """The expert's decisions at given states (:func:`label_trajectory`)."""

    actions: np.ndarray  # (T, n); 0 where unsolved
    solved: np.ndarray  # (T,) bool
    disturbance: np.ndarray | None = None  # (T, n) an observer's estimate each decision used; None without one
    predicted: np.ndarray | None = None  # (T, 2n) the state each decision's MPC started from (a delay assumed)


def label_states(
    expert: ExpertProtocol, sim: ArmSim, target: Target | np.ndarray, states: np.ndarray, first_step: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The expert's action at each of ``states (T, 2n)`` of one episode aiming at ``target`` (a
    :class:`~mpc_clone.core.targets.Target`, or an IK joint goal ``(n,)``, whose position is its FK).

    Used wherever a state the expert did not visit needs a label: relabelled noise and DART
    (perturbed states). The expert is reset once, with the target, then the states are labelled in
    order (an MPC's warm starts from the previous state's plan change iterations, not the optimum),
    so the labels are a function of the episode alone; an observer's estimate is held (no period
    elapses between the states). State ``t`` is at control step ``first_step + t`` of the episode
    (where a moving reference is): a window of an episode that does not start at its first step
    says where it starts.

    Returns:
        ``(actions (T, n), solved (T,) bool)``; an unsolved step has action 0 and ``solved=False``.
    """
    labels = label_trajectory(expert, sim, target, states, first_step=first_step)
    return labels.actions, labels.solved


def label_trajectory(
    expert: ExpertProtocol,
    sim: ArmSim,
    target: Target | np.ndarray,
    states: np.ndarray,
    executed: np.ndarray | None = None,
    first_step: int = 0,
) -> Labels:
    """:func:`label_states`, and with ``executed`` (``(T, n)``, the command sent at each state) the
    states are one closed loop: before state ``t`` the simulation reports ``executed[t - 1]`` as
    its last command, so an expert's observer follows the loop that visited the states (DAgger:
    the mixture's commands), as it would have running it, and as a policy's observer does in
    closed loop. The records each decision gives (the estimate, the MPC's start state) are kept.
    """
    n = expert.robot.n
    states = np.asarray(states, dtype=float)
    if executed is not None and np.shape(executed) != (len(states), n):
        raise ValueError(f"executed commands of shape {np.shape(executed)}, expected {(len(states), n)}")
    expert.reset(target if isinstance(target, Target) else joint_goal(expert.robot, target))
    actions = np.zeros((len(states), n))
    solved = np.zeros(len(states), dtype=bool)
    extras: dict[str, np.ndarray] = {}
    for t, x in enumerate(states):
        sim.reset(x[:n], x[n:])
        sim.step_index = first_step + t  # the control step of the state (where a moving reference is)
        if executed is not None and t > 0:
            sim.last_command = np.array(executed[t - 1], dtype=float)  # the period that led here
        dec = expert.act(sim)
        actions[t], solved[t] = dec.u, dec.solved
        keep_extras(extras, dec, t, len(states))
    return Labels(actions, solved, **{key: extras.get(key) for key in DECISION_EXTRAS})
