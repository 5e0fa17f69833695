"""The episodes of a certificate: closed-loop rollouts of the policy on fresh episodes, and the
expert's action at one on-policy state of each.

The episodes are those of the evaluator (:func:`~mpc_clone.core.evaluation.rollout.run_batch`, the
same lockstep batches, success = final error below the tolerance) drawn from the certify stream
(:data:`~mpc_clone.core.episodes.CERTIFY_STREAM`), which no other command draws from: they are
fresh for any seed.

The action-error sample. Within an episode the states are correlated, so the bound takes **one
state per episode**: step ``t`` uniform over the decisions the policy made (its own stream,
:data:`~mpc_clone.core.episodes.CERTIFY_STATE_STREAM`), so the ``N`` samples are i.i.d. draws from
the on-policy state distribution (episode from the task, then a uniform step of it). The expert
labels that state as DAgger and the relabeller do (:func:`~mpc_clone.core.experts.episode.label_states`):
reset with the episode's target, then warm-started over the ``warm_start`` states the policy
visited just before ``t``, in order (``None``: the whole prefix, which for the expert itself
replays its own closed loop exactly). Cost: at most ``warm_start + 1`` expert solves per episode.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mpc_clone.core.episodes import CERTIFY_STATE_STREAM, CERTIFY_STREAM, EpisodeSpec, episode_rng
from mpc_clone.core.evaluation.config import EvalConfig, specs_for
from mpc_clone.core.evaluation.controllers import Controller, as_controller
from mpc_clone.core.evaluation.results import EpisodeResult
from mpc_clone.core.evaluation.rollout import ControllerFactory, chunks, run_batch
from mpc_clone.core.experts import ExpertProtocol, ExpertSpecProtocol
from mpc_clone.core.experts.episode import label_states
from mpc_clone.core.parallel import check_picklable, make_pool
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ArmSim

DEFAULT_WARM_START = 4  # states before the sampled one the expert labels first (its warm start)
_TRAJECTORY_FIELDS = (
    "states", "ee_pos", "actions", "torques", "saturated_steps", "q_target", "qpos", "reference_positions",
)  # fmt: skip


@dataclass
class ActionSample:
    """The expert's action beside the policy's at one on-policy state of an episode.

    ``step`` None: the episode made no decision (it failed before its first), an unbounded error."""

    index: int
    step: int | None
    abs_error: list[float]  # |u_pi - u_expert| per joint, in the dataset's action units
    torque_error: list[float]  # |dtau| / torque limit per joint (dtau = M(q) du for computed_torque)
    solved: bool  # the expert solved its problem at that state

    @property
    def max_error(self) -> float:
        return max(self.abs_error) if self.abs_error else float("inf")

    @property
    def max_torque_error(self) -> float:
        return max(self.torque_error) if self.torque_error else float("inf")


def certify_config(cfg: EvalConfig) -> EvalConfig:
    """``cfg`` on the certify stream, with the trajectories the labelling reads."""
    return replace(cfg, stream=CERTIFY_STREAM, record_trajectories=True, record_qpos=0)


def sample_step(seed: int, index: int, decisions: int) -> int:
    """The on-policy step labelled in episode ``index``: uniform over its ``decisions``."""
    return int(episode_rng(seed, index, CERTIFY_STATE_STREAM).integers(decisions))


def torque_units(sim: ArmSim, robot: Robot, du: np.ndarray) -> np.ndarray:
    """``|dtau| / torque limit`` per joint for an action difference ``du`` at the simulation's state:
    ``dtau = M(q) du`` under ``computed_torque`` (the torque the two actions ask for differs by it,
    before the actuators' clamp), ``du`` itself under ``bias``; NaN where a joint has no static limit."""
    dtau = sim.mass_matrix() @ du if sim.actuation == "computed_torque" else du
    limit = np.asarray(robot.torque_limit, dtype=float)
    ok = np.isfinite(limit) & (limit > 0)
    return np.where(ok, np.abs(dtau) / np.where(ok, limit, 1.0), np.nan)


def label_sample(
    robot: Robot,
    expert: ExpertProtocol,
    sim: ArmSim,
    spec: EpisodeSpec,
    result: EpisodeResult,
    seed: int,
    warm_start: int | None,
) -> ActionSample:
    """The action sample of one rolled-out episode (``result`` with its trajectories)."""
    decisions = int(np.count_nonzero(np.all(np.isfinite(result.actions), axis=1)))
    if decisions == 0:
        return ActionSample(spec.index, None, [], [], False)
    t = sample_step(seed, spec.index, decisions)
    first = 0 if warm_start is None else max(0, t - warm_start)
    labels, solved = label_states(expert, sim, spec.target, result.states[first : t + 1], first_step=first)
    du = result.actions[t] - labels[-1]  # sim is at states[t] now (label_states' last reset)
    return ActionSample(
        spec.index, t, np.abs(du).tolist(), torque_units(sim, robot, du).tolist(), bool(solved[-1])
    )


def certify_chunk(
    robot: Robot,
    controller: Controller,
    labeller: tuple[ExpertProtocol, ArmSim] | None,
    cfg: EvalConfig,
    indices: list[int],
    warm_start: int | None = DEFAULT_WARM_START,
) -> tuple[list[EpisodeResult], int, list[ActionSample]]:
    """Episodes ``indices`` of ``cfg`` (on the certify stream: see :func:`certify_config`), their
    action samples (none without a ``labeller``), and MuJoCo's warning count. The results come back
    without their trajectories."""
    specs, ik_time = specs_for(robot, cfg, indices)
    cost_model = cfg.expert.closed_loop_cost(robot)
    results: list[EpisodeResult] = []
    samples: list[ActionSample] = []
    warnings = 0
    for start in range(0, len(specs), cfg.batch_per_worker):
        part = specs[start : start + cfg.batch_per_worker]
        res, w = run_batch(robot, controller, part, cfg, ik_time, cost_model)
        warnings += w
        for spec, r in zip(part, res, strict=True):
            if labeller is not None:
                samples.append(label_sample(robot, *labeller, spec, r, cfg.seed, warm_start))
            results.append(replace(r, **dict.fromkeys(_TRAJECTORY_FIELDS)))
    return results, warnings, samples


_W: dict[str, Any] = {}


def make_tools(robot: Robot, factory: ControllerFactory, expert: ExpertSpecProtocol | None):
    """``(controller, labeller)`` built in this process (a worker builds its own)."""
    labeller = (expert.make_expert(robot), expert.make_sim(robot)) if expert is not None else None
    return as_controller(factory(robot), robot), labeller


def _init(robot: Robot, factory: ControllerFactory, expert: ExpertSpecProtocol | None) -> None:
    _W.update(robot=robot, tools=make_tools(robot, factory, expert))


def _run(job: tuple[EvalConfig, list[int], int | None]):
    cfg, indices, warm = job
    return certify_chunk(_W["robot"], *_W["tools"], cfg, indices, warm)


@dataclass
class CertifyRun:
    """What the episodes gave: per-episode results (by index), action samples, warnings, wall time."""

    results: list[EpisodeResult]
    samples: list[ActionSample]
    warnings: int
    wall_time_s: float


def run_certify(
    robot: Robot,
    factory: ControllerFactory,
    cfg: EvalConfig,
    label: bool = True,
    warm_start: int | None = DEFAULT_WARM_START,
    on_progress: Callable[[int, int], None] | None = None,
    mapper: Callable | None = None,
) -> CertifyRun:
    """Roll out ``factory(robot)`` on ``cfg.episodes`` certify episodes (``cfg.workers`` processes)
    and, with ``label``, take the action sample of each with the expert ``cfg.expert``.

    ``mapper(init, initargs, fn, jobs)`` runs the chunks elsewhere (a Ray pool) and yields their
    outputs in order; by default a local worker pool (or this process for one worker)."""
    t0 = time.perf_counter()
    cfg = certify_config(cfg)
    expert = cfg.expert if label else None
    jobs = [(cfg, part, warm_start) for part in chunks(list(range(cfg.episodes)), cfg.batch_per_worker)]
    results: list[EpisodeResult] = []
    samples: list[ActionSample] = []
    warnings = 0

    def consume(out) -> None:
        nonlocal warnings
        res, w, s = out
        results.extend(res)
        samples.extend(s)
        warnings += w
        if on_progress is not None:
            on_progress(len(results), cfg.episodes)

    if mapper is not None:
        for out in mapper(_init, (robot, factory, expert), _run, jobs):
            consume(out)
    elif cfg.workers <= 1:
        tools = make_tools(robot, factory, expert)
        for c, part, warm in jobs:
            consume(certify_chunk(robot, *tools, c, part, warm))
    else:
        check_picklable(factory, f"workers={cfg.workers}")
        with make_pool(cfg.workers, _init, (robot, factory, expert)) as pool:
            for out in pool.imap(_run, jobs):
                consume(out)
    results.sort(key=lambda r: r.index)
    samples.sort(key=lambda s: s.index)
    return CertifyRun(results, samples, warnings, time.perf_counter() - t0)
