"""A runtime guard: a policy checked at every step, the expert taking over when a check fails.

:class:`GuardedController` is a controller like any other (the evaluator, ``certify``, the latency
replay): each step the policy proposes its actions for the whole batch, cheap checks (plain
Python floats per episode: at batch 1 a dozen NumPy calls would cost more than the checks) look
at them, and the episodes whose check fails get the expert's action instead, from then on to
the end of the episode (``latch``, the default: a policy that went wrong once is not trusted back)
or for that step only. The expert (any kind) is reset with every episode but decides only where it
is needed, so a guard that never fires costs the checks alone. ``fallback_steps`` counts, per
episode of the batch, the steps the expert decided (the evaluator records it per episode).

The checks (:data:`CHECKS`), each O(n) per episode and step:

* ``progress`` (a watchdog): outside ``tol`` of the target, neither the end-effector error nor the
  joint-space distance to the target's IK answer has improved on its best (by ``min_progress_m`` /
  ``min_progress_rad``) for ``window`` steps (the stall rule of :mod:`mpc_clone.core.stall`: an arm
  swinging round to its target makes joint-space progress while its Cartesian error grows), or,
  once it came within ``near`` of the target, the error has grown past ``diverge`` times its best
  plus ``tol``: the policy stalls, or leaves the target it had reached (an unseen target region, a
  payload it never saw);
* ``feasible``: the torque the proposed action asks for at this state (``M(q) u`` plus the bias
  under ``computed_torque``, ``u`` plus the bias under ``bias``) exceeds the actuators' limits by
  more than ``slack`` of them: a policy asking for what the arm cannot give;
* ``finite``: a non-finite action (always on: it would end the episode).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpc_clone.core.episodes import EpisodeSpec
from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation.controllers import Controller, StepBatch
from mpc_clone.core.stall import StallParams

CHECKS = ("progress", "feasible")
# measured on a joint-error MLP_Deep (200 DART episodes, 10 epochs), 60 episodes per case: progress
# handed no step to the expert on the nominal case, on random starts and on low targets (z 0-0.2 m),
# and in an unseen outer region (r 0.45-0.55 m) took the one episode the policy missed at 1 cm to
# the expert's 100 % (0.74 % of the steps); feasible (latched) handed 7 of 60 nominal episodes and 29
# of 60 random starts to the expert without one failure to catch: it is there to be chosen
DEFAULT_CHECKS = ("progress",)


@dataclass(frozen=True)
class GuardParams:
    """Args:
    checks: which checks run (``finite`` always does).
    window: ``progress``: steps without improvement before the expert takes over.
    tol: ``progress``: inside this end-effector error (m) the policy is where it should be.
    min_progress_m: ``progress``: an improvement of the best Cartesian error by this much counts.
    min_progress_rad: ``progress``: an improvement of the best joint-space distance (norm) counts.
    near: ``progress``: the runaway rule applies once the best error is below this (m).
    diverge: ``progress``: then an error above ``diverge`` times the best (plus ``tol``) is a runaway.
    slack: ``feasible``: torque above the limit by this fraction of it fails the check.
    latch: the expert keeps the episode once it took over (else: only the failing steps).
    """

    checks: tuple[str, ...] = DEFAULT_CHECKS
    # the progress rule's numbers are the stall diagnosis's (core/stall.py), stated there once
    window: int = StallParams.window
    tol: float = StallParams.tol
    min_progress_m: float = StallParams.min_progress_m
    min_progress_rad: float = StallParams.min_progress_rad
    near: float = 0.05
    diverge: float = 1.5
    slack: float = 0.05
    latch: bool = True

    def __post_init__(self) -> None:
        checks = tuple(self.checks)
        unknown = [c for c in checks if c not in CHECKS]
        if unknown:
            raise InputError(f"guard checks must be among {','.join(CHECKS)}; got {','.join(unknown)}")
        if self.window < 1 or not self.tol > 0 or not self.diverge > 1 or not self.slack >= 0:
            raise InputError(f"guard: window >= 1, tol > 0, diverge > 1, slack >= 0; got {self}")
        object.__setattr__(self, "checks", checks)


class GuardedController:
    """``policy`` checked each step, ``expert`` deciding where a check fails (see the module).

    Args:
        policy: the guarded controller (a :class:`~mpc_clone.core.evaluation.PolicyController`).
        expert: the fallback (an :class:`~mpc_clone.core.evaluation.ExpertController`).
        params: the checks and their thresholds.
    """

    def __init__(self, policy: Controller, expert: Controller, params: GuardParams | None = None):
        self.policy, self.expert = policy, expert
        self.params = params or GuardParams()
        self.observation = policy.observation
        self.name = f"guarded({policy.name})"
        self.action_bounds = getattr(policy, "action_bounds", None)
        self.fallback_steps = np.zeros(0, dtype=np.int64)

    def reset(self, episodes: Sequence[EpisodeSpec]) -> None:
        if any(s.target.reference is not None for s in episodes):
            raise InputError("the runtime guard checks progress to one target: a moving reference is not guarded")
        self.policy.reset(episodes)
        self.expert.reset(episodes)
        b = len(episodes)
        # per-episode state as Python lists: at batch 1 (a robot's loop) a dozen small NumPy calls
        # would cost more than the checks themselves
        self._targets = [s.target.position.tolist() for s in episodes]
        self._taken = [False] * b
        self._q_des = [s.target.ik.q.tolist() for s in episodes]
        self._best = [math.inf] * b
        self._best_q = [math.inf] * b
        self._since = [0] * b
        self.fallback_steps = np.zeros(b, dtype=np.int64)

    def check(self, step: StepBatch, actions: np.ndarray) -> list[bool]:
        """Per episode: whether its proposed action fails a check at this step (inactive: False)."""
        p = self.params
        progress, feasible = "progress" in p.checks, "feasible" in p.checks
        finite = np.isfinite(actions).all(axis=1).tolist()
        ee = step.ee_pos.tolist()
        states = step.states.tolist() if progress else None
        out = []
        for b, active in enumerate(step.active.tolist()):
            if not active:
                out.append(False)
                continue
            bad = not finite[b]
            if progress:
                err = math.dist(self._targets[b], ee[b])
                dq = math.dist(self._q_des[b], states[b][: len(self._q_des[b])])
                best = self._best[b]
                moved = False  # each best moves only by its threshold: slow, steady progress adds up
                if err < best - p.min_progress_m:
                    self._best[b], moved = err, True
                if dq < self._best_q[b] - p.min_progress_rad:
                    self._best_q[b], moved = dq, True
                self._since[b] = 0 if moved or err < p.tol else self._since[b] + 1
                away = best < p.near and err > p.diverge * best + p.tol
                bad |= err >= p.tol and (self._since[b] >= p.window or away)
            if feasible and not bad:
                bad = not self._feasible(step.sims[b], actions[b])
            out.append(bad)
        return out

    def _feasible(self, sim, u: np.ndarray) -> bool:
        tmap, lo, hi = sim.torque_bounds()
        tau = u if tmap is None else tmap @ u
        room = (hi - lo) / 2.0  # the usable half-range (limits less the margin the expert keeps)
        return bool(np.all(tau <= hi + self.params.slack * room) and np.all(tau >= lo - self.params.slack * room))

    def act(self, step: StepBatch) -> np.ndarray:
        actions = self.policy.act(step)
        fail = self.check(step, actions)
        if self.params.latch:
            self._taken = [t or f for t, f in zip(self._taken, fail, strict=True)]
            fail = self._taken
        if any(fail):
            use = np.array(fail) & step.active
            sub = StepBatch(step.states, step.ee_pos, step.sims, use.copy())
            actions = np.where(use[:, None], self.expert.act(sub), actions)
            self.fallback_steps += use
        return actions


def guarded_factory(make_policy, expert_spec, params: GuardParams | None, robot):
    """``robot -> GuardedController`` of ``make_policy(robot)`` and the expert of ``expert_spec``
    (use with ``functools.partial`` for a picklable factory)."""
    from mpc_clone.core.evaluation.controllers import ExpertController, as_controller

    return GuardedController(as_controller(make_policy(robot), robot), ExpertController(robot, expert_spec), params)
