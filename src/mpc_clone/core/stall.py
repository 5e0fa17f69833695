"""Why an arm stopped short of its target: stall detection and diagnosis.

A rollout has *stalled* at step t when the end-effector is outside ``tol`` and, over the last
``window`` control steps, neither the Cartesian error nor the joint-space error to the IK target
improved on its best value before the window (by ``min_progress_m`` / ``min_progress_rad``).
The diagnosis names the first cause that holds, in this order:

* ``ik_unreachable`` - the IK did not reach the target (residual given);
* ``mpc_infeasible`` - most MPC solves of the window failed (the expert held);
* ``contact`` - a body the arm moves touches something (the two geoms and bodies are named);
* ``joint_limit`` - a joint sits at a limit that its target is at or beyond (the joint named);
* ``torque_saturated`` - joints at their torque limit in most steps of the window, or unable to
  hold the arm's weight where it is (the joints named);
* ``no_progress`` - none of the above.

An episode that ends outside ``tol`` without a stall is ``timeout`` (still moving when the
steps ran out) unless the diagnosis at its last state finds a cause; a broken one is
``unstable`` or ``non_finite_action``. Episodes that end inside ``tol`` have no reason ('').
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import StepInfo

STOP_REASONS = (
    "contact",
    "joint_limit",
    "torque_saturated",
    "ik_unreachable",
    "mpc_infeasible",
    "no_progress",
    "timeout",
    "unstable",
    "non_finite_action",
)


@dataclass(frozen=True)
class StallParams:
    """When a rollout counts as stalled and how causes are recognised.

    Args:
        window: K, control steps without progress (1 s at the paper's 20 Hz).
        tol: end-effector error (m) inside which the arm is where it should be (no stall).
        min_progress_m: Cartesian improvement (m) over the window that counts as progress.
        min_progress_rad: joint-space improvement (rad, norm) over the window that counts.
        unsolved_fraction: failed MPC solves in the window above which the MPC is the cause.
        saturated_fraction: share of saturated steps (worst joint) above which torque is the cause.
        contact_distance: contacts closer than this (m) count as touching.
        limit_margin: a joint this close (rad) to a limit is at it.
        torque_bound: a mean applied torque at this fraction of the joint's limit is saturated.
    """

    window: int = 20
    tol: float = 0.01
    min_progress_m: float = 1e-3
    min_progress_rad: float = 5e-3
    unsolved_fraction: float = 0.5
    saturated_fraction: float = 0.5
    contact_distance: float = 1e-3
    limit_margin: float = 0.01
    torque_bound: float = 0.85


@dataclass
class StopReason:
    reason: str  # one of STOP_REASONS, '' when the episode ended inside the tolerance
    detail: str = ""
    step: int | None = None  # control step of the stall (None: at the end, or no stall)


class StallDetector:
    """The stall test of one episode, fed once per control step (cheap: it runs on every step of
    data generation; the per-joint bookkeeping is only read when a stall is diagnosed)."""

    def __init__(self, params: StallParams | None = None):
        self.params = params or StallParams()
        self.errors: list[float] = []
        self.joint_errors: list[float] = []
        self.steps: list[tuple[tuple[int, ...], np.ndarray]] = []  # (clamped substeps per joint, mean torque)
        self.solved: list[bool | None] = []
        self._best_before = (math.inf, math.inf)  # best (Cartesian, joint) error before the window

    def update(
        self, error: float, q: Sequence[float], q_des: Sequence[float], saturated: tuple[int, ...],
        torque: np.ndarray, solved: bool | None,
    ) -> bool:  # fmt: skip
        """Record one step (error before it, the state after it, its saturation, MPC status); stalled now?"""
        p = self.params
        errors, joint_errors = self.errors, self.joint_errors
        errors.append(float(error))
        joint_errors.append(math.sqrt(sum((a - b) * (a - b) for a, b in zip(q, q_des, strict=True))))
        self.steps.append((saturated, torque))
        self.solved.append(solved)
        k = p.window
        if len(errors) <= k:
            return False
        m, j = self._best_before
        self._best_before = (min(m, errors[-k - 1]), min(j, joint_errors[-k - 1]))
        if not error >= p.tol:
            return False
        progress_m = self._best_before[0] - min(errors[-k:])
        progress_q = self._best_before[1] - min(joint_errors[-k:])
        return progress_m < p.min_progress_m and progress_q < p.min_progress_rad

    def recent(self, torque_limit: np.ndarray, substeps: int) -> tuple[float, np.ndarray]:
        """(share of failed MPC solves, saturated share per joint) over the last window.

        A joint counts as saturated in a step by the share of substeps its torque was clamped, or
        fully when its mean applied torque was at ``torque_bound`` of its limit (the MPC keeps its
        labels a margin inside the limits, so an arm too weak for its load is held back by the
        MPC's constraint rather than clamped by the simulation).
        """
        k = self.params.window
        solved = [s for s in self.solved[-k:] if s is not None]
        unsolved = (len(solved) - sum(solved)) / len(solved) if solved else 0.0
        shares = []
        for clamped, torque in self.steps[-k:]:
            share = np.zeros(len(torque_limit))
            if len(clamped) == len(share):
                share = np.asarray(clamped, dtype=float) / max(substeps, 1)
            if torque is not None and np.all(np.isfinite(torque)):
                share = np.where(np.abs(torque) >= self.params.torque_bound * torque_limit, 1.0, share)
            shares.append(share)
        return unsolved, (np.mean(shares, axis=0) if shares else np.zeros(len(torque_limit)))


def diagnose(robot: Robot, data: mujoco.MjData, q_des: np.ndarray, ik_converged: bool, ik_residual: float,
             detector: StallDetector, substeps: int = 1) -> tuple[str, str]:  # fmt: skip
    """(reason, detail) of the arm's state in ``data`` (after collision detection, e.g. ``mj_step1``)."""
    p = detector.params
    if not ik_converged:
        return "ik_unreachable", f"IK residual {ik_residual * 100:.1f} cm"
    unsolved, sat = detector.recent(robot.torque_limit, substeps)
    if unsolved >= p.unsolved_fraction:
        return "mpc_infeasible", f"{unsolved:.0%} of the last {p.window} MPC solves failed"
    contacts = robot.arm_contacts(data, limit=p.contact_distance)
    if contacts:
        g1, g2, dist = contacts[0]
        return "contact", f"{robot.contact_name(g1, g2)}, distance {dist * 1000:.1f} mm"
    q = data.qpos[robot.qpos_idx]
    for k, j in enumerate(robot.joints):
        lo, hi, m = j.lower, j.upper, p.limit_margin
        if q[k] <= lo + m and q_des[k] <= lo + m:
            return "joint_limit", f"{j.name} at its lower limit ({lo:.3g} rad)"
        if q[k] >= hi - m and q_des[k] >= hi - m:
            return "joint_limit", f"{j.name} at its upper limit ({hi:.3g} rad)"
    if sat.size and float(sat.max()) >= p.saturated_fraction:
        names = [robot.joints[k].name for k in np.nonzero(sat >= p.saturated_fraction)[0] if k < robot.n]
        return "torque_saturated", f"{', '.join(names)} at the torque limit in {float(sat.max()):.0%} of the last steps"
    hold = np.abs(data.qfrc_bias[robot.dof_idx])  # gravity (and Coriolis) the actuators must hold
    weak = np.nonzero(hold >= p.torque_bound * robot.torque_limit)[0]
    if len(weak):
        k = int(weak[np.argmax(hold[weak] / robot.torque_limit[weak])])
        return "torque_saturated", (
            f"{robot.joints[k].name} needs {hold[k]:.3g} N*m to hold against gravity, its limit is"
            f" {robot.torque_limit[k]:.3g} N*m"
        )
    return "no_progress", ""


class EpisodeMonitor:
    """Stall detection and the stop reason of one episode.

    Args:
        robot: the arm.
        q_des: the episode's joint target.
        ik_converged: the IK reached the Cartesian target.
        ik_residual: the IK's residual (m).
        params: stall settings.
        substeps: physics substeps per control step (for the clamped share).
    """

    def __init__(self, robot: Robot, q_des: np.ndarray, ik_converged: bool, ik_residual: float,
                 params: StallParams | None = None, substeps: int = 1):  # fmt: skip
        self.robot, self.q_des = robot, np.asarray(q_des, dtype=float)
        self._q_des = self.q_des.tolist()
        self.ik_converged, self.ik_residual = bool(ik_converged), float(ik_residual)
        self.detector = StallDetector(params or StallParams())
        self.substeps = substeps
        self.stall: StopReason | None = None

    def update(self, step: int, error: float, data: mujoco.MjData, info: StepInfo, solved: bool | None) -> bool:
        """Record a step (error before it, its :class:`StepInfo`, the state after it in ``data``);
        True at the first stall, and at a later stall with a cause after a causeless one.

        A stall with a cause is final. A stall without one (``no_progress``) is not: detection goes
        on (the rollout runs on), and a later stall that finds a cause (a contact, a joint limit,
        saturation) replaces it, so the episode's reason is what blocked it in the end.
        """
        if self.stall is not None and self.stall.reason != "no_progress":
            return False
        q = data.qpos[self.robot.qpos_idx].tolist()
        if self.detector.update(error, q, self._q_des, info.saturated_joints, info.torque, solved):
            reason, detail = self._diagnose(data)
            if self.stall is None or reason != "no_progress":
                self.stall = StopReason(reason, detail, step)
                return True
        return False

    def _diagnose(self, data: mujoco.MjData) -> tuple[str, str]:
        return diagnose(self.robot, data, self.q_des, self.ik_converged, self.ik_residual, self.detector, self.substeps)

    def result(self, final_error: float, data: mujoco.MjData, failed: str | None = None) -> StopReason:
        """The episode's stop reason ('' when it ended inside the tolerance)."""
        if failed:
            reason = "non_finite_action" if failed.startswith("non-finite") else "unstable"
            return StopReason(reason, failed)
        if final_error < self.detector.params.tol:
            return StopReason("")  # a controller may recover from a stall it kept running through
        if self.stall is not None:
            return self.stall
        reason, detail = self._diagnose(data)
        return StopReason("timeout" if reason == "no_progress" else reason, detail)


def count_reasons(reasons: Sequence[str]) -> dict[str, int]:
    """Counts by reason of the episodes that have one (sorted by name)."""
    out: dict[str, int] = {}
    for r in reasons:
        if r:
            out[r] = out.get(r, 0) + 1
    return dict(sorted(out.items()))
