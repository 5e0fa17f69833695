"""Rollouts in lockstep batches, spread over worker processes; the evaluator's entry point.

Episodes of a batch run in lockstep: one ``controller.act`` per control step for the whole
batch. Batches are cut the same way whatever the worker count, so a policy sees the same
batches (bit-identical float results) with any ``workers``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpc_clone.core.episodes import EpisodeSpec
from mpc_clone.core.evaluation.config import CHATTER_STEPS, EvalConfig, specs_for
from mpc_clone.core.evaluation.controllers import Controller, StepBatch, as_controller
from mpc_clone.core.evaluation.latency import measure_latency
from mpc_clone.core.evaluation.results import EpisodeResult, EvalResult, summarize
from mpc_clone.core.evaluation.tracking import episode_tracking
from mpc_clone.core.experts import ClosedLoopCost
from mpc_clone.core.parallel import check_picklable, make_pool
from mpc_clone.core.plant import make_plant
from mpc_clone.core.robot import Robot
from mpc_clone.core.stall import EpisodeMonitor, StopReason

ControllerFactory = Callable[[Robot], Any]


def run_batch(
    robot: Robot,
    controller: Controller,
    specs: list[EpisodeSpec],
    cfg: EvalConfig,
    ik_time: float,
    cost_model: ClosedLoopCost | None = None,
) -> tuple[list[EpisodeResult], int]:
    """Run the episodes of ``specs`` in lockstep; returns their results and MuJoCo's warning count.

    Each episode's cost is on the expert's own objective (``cfg.expert.closed_loop_cost``, built
    here unless given)."""
    n, steps, batch = robot.n, cfg.steps, len(specs)
    # the plant of each episode: the expert's nominal one, or its draw of cfg.perturbation
    sims = [make_plant(cfg.expert, robot, cfg.perturbation, s.seed, s.index, cfg.stream) for s in specs]
    for sim, spec in zip(sims, specs, strict=True):
        sim.reset(spec.q0, spec.qd0)
    targets = np.array([s.target.position for s in specs])
    # a moving task's reference per episode (None: reach, whose code path below is as it was)
    refs = [s.target.reference for s in specs]
    moving = [b for b, r in enumerate(refs) if r is not None]
    cost_model = cost_model if cost_model is not None else cfg.expert.closed_loop_cost(robot)
    controller.reset(specs)
    # why an episode stops short (stall diagnosis); rollouts run on, reasons go to the results.
    # A moving reference has no stall diagnosis: the diagnosis reads "no progress towards one joint
    # target", which a tracking episode does not have (its stop_reason stays '', unless it failed)
    monitors = [None if s.target.reference is not None else
                EpisodeMonitor(robot, s.target.ik.q, s.target.ik.converged, s.target.ik.residual,
                               substeps=sim.substeps) for s, sim in zip(specs, sims, strict=True)]  # fmt: skip
    sat_steps = np.zeros((batch, steps), dtype=np.int64)  # clamped substeps per control step (tracking metrics)
    errors = np.full((batch, steps + 1), np.nan)
    cost = np.zeros(batch)
    failed: list[str | None] = [None] * batch
    active = np.ones(batch, dtype=bool)
    saturated = np.zeros(batch, dtype=np.int64)
    bounds = getattr(controller, "action_bounds", None)  # a policy's output clamp: count where it binds
    bound_steps = np.zeros(batch, dtype=np.int64)
    last_commands = np.full((batch, CHATTER_STEPS, n), np.nan)  # a ring of each episode's last commands (chatter)
    record = [b for b, spec in enumerate(specs) if spec.index < cfg.record_qpos]
    qpos: dict[int, list[list[float]]] = {b: [] for b in record}
    traj = None
    if cfg.record_trajectories:
        traj = {
            "states": np.full((batch, steps + 1, 2 * n), np.nan),
            "ee_pos": np.full((batch, steps + 1, 3), np.nan),
            "actions": np.full((batch, steps, n), np.nan),
            "torques": np.full((batch, steps, n), np.nan),
            "saturated_steps": np.zeros((batch, steps), dtype=np.int32),
        }
    for t in range(steps + 1):
        states = np.array([sim.state() for sim in sims])
        ee = np.array([sim.ee_pos() for sim in sims])
        if moving:  # the error of step t is to the reference's point of step t
            for b in moving:
                targets[b] = refs[b].positions[refs[b].index(t)]
        errors[active, t] = np.linalg.norm(targets - ee, axis=1)[active]
        if traj is not None:
            traj["states"][active, t] = states[active]
            traj["ee_pos"][active, t] = ee[active]
        for b in record:
            if active[b]:
                qpos[b].append(sims[b].data.qpos.tolist())
        if t == steps or not active.any():
            for b in np.flatnonzero(active):
                cost[b] += cost_model.terminal(states[b], ee[b], _target(specs[b], refs[b], t))
            break
        seen = ee if cfg.perturbation.is_none else np.array([sim.observed_ee_pos() for sim in sims])
        actions = controller.act(StepBatch(states, seen, sims, active.copy()))
        if bounds is not None:
            with np.errstate(invalid="ignore"):
                bound_steps += active & np.any((actions <= bounds[0]) | (actions >= bounds[1]), axis=1)
        for b, sim in enumerate(sims):
            if not active[b]:
                continue
            if not np.all(np.isfinite(actions[b])):
                failed[b], active[b] = f"non-finite action at step {t}", False
                continue
            cost[b] += cost_model.stage(states[b], ee[b], actions[b], _target(specs[b], refs[b], t))
            last_commands[b, t % CHATTER_STEPS] = actions[b]
            info = sim.step(actions[b])
            saturated[b] += info.saturated
            sat_steps[b, t] = info.saturated
            if traj is not None:
                traj["actions"][b, t], traj["torques"][b, t] = actions[b], info.torque
                traj["saturated_steps"][b, t] = info.saturated
            if info.unstable:
                failed[b], active[b] = f"unstable simulation at step {t}", False
            elif monitors[b] is not None:
                monitors[b].update(t, errors[b, t], sim.data, info, sim.last_solved)
    warnings = sum(int(w.number) for sim in sims for w in sim.data.warning)
    fallbacks = getattr(controller, "fallback_steps", None)  # a guard's: steps its expert decided, per episode
    results = []
    for b, spec in enumerate(specs):
        e = errors[b]
        first = {}
        for tol in cfg.tolerances:
            inside = np.nonzero(e < tol)[0]
            first[str(tol)] = int(inside[0]) if len(inside) else None
        ok = failed[b] is None
        if monitors[b] is not None:
            why = monitors[b].result(float(e[-1]) if ok else math.inf, sims[b].data, failed[b])
        else:  # a moving reference: no stall diagnosis; a broken episode still says why
            why = StopReason("" if ok else "non_finite_action" if failed[b].startswith("non-finite") else "unstable",
                             failed[b] or "")  # fmt: skip
        track = {} if refs[b] is None else episode_tracking(e, sat_steps[b], refs[b], cfg.tolerances, not ok)
        results.append(
            EpisodeResult(
                index=spec.index,
                target=spec.target.position.tolist(),
                q0=spec.q0.tolist(),
                final_error=float(e[-1]) if ok else math.inf,
                errors=[float(v) for v in e],
                steps_to_first_entry=first,
                failed=failed[b],
                saturated=int(saturated[b]),
                action_bound_steps=int(bound_steps[b]),
                fallback_steps=int(fallbacks[b]) if fallbacks is not None else 0,
                ik_time_s=ik_time,
                cost=float(cost[b]) if ok else math.inf,
                chatter=_chatter(last_commands[b]) if ok else math.nan,
                stop_reason=why.reason,
                stop_detail=why.detail,
                stop_step=why.step,
                target_draws=spec.target.draws,
                target_rejected=dict(spec.target.rejected),
                target_rejected_pairs={k: dict(v) for k, v in spec.target.rejected_pairs.items()},
                qpos=qpos.get(b),
                q_target=spec.target.ik.q.copy() if traj is not None else None,
                reference_positions=(
                    refs[b].positions[refs[b].index(np.arange(steps + 1))] if traj is not None and refs[b] is not None
                    else None
                ),  # fmt: skip
                **track,
                **({k: v[b] for k, v in traj.items()} if traj is not None else {}),
            )
        )
    return results, warnings


def _chatter(last: np.ndarray) -> float:
    """The largest joint's standard deviation over the ring of last commands (NaN until it is full)."""
    return float(last.std(axis=0).max()) if np.all(np.isfinite(last)) else math.nan


def _target(spec: EpisodeSpec, ref, t: int):
    """What the cost model reads at step ``t``: the fixed target, or the reference's point of step ``t``."""
    return spec.target if ref is None else ref.target_at(t)


def rollout(robot: Robot, controller: Controller, cfg: EvalConfig, indices: Sequence[int]):
    """Results of episodes ``indices`` (run in batches of ``cfg.batch_per_worker``)."""
    specs, ik_time = specs_for(robot, cfg, indices)
    results, warnings = [], 0
    cost_model = cfg.expert.closed_loop_cost(robot)
    for start in range(0, len(specs), cfg.batch_per_worker):
        res, w = run_batch(robot, controller, specs[start : start + cfg.batch_per_worker], cfg, ik_time, cost_model)
        results += res
        warnings += w
    return results, warnings


_WORKER: dict[str, Any] = {}


def _worker_init(robot: Robot, factory: ControllerFactory) -> None:
    _WORKER.update(robot=robot, controller=as_controller(factory(robot), robot))


def _worker_run(args: tuple[EvalConfig, list[int]]) -> tuple[list[EpisodeResult], int]:
    cfg, indices = args
    return rollout(_WORKER["robot"], _WORKER["controller"], cfg, indices)


def chunks(indices: list[int], batch: int) -> list[list[int]]:
    """Chunks of ``batch`` episodes; the size does not depend on the worker count."""
    size = max(1, batch)
    return [indices[i : i + size] for i in range(0, len(indices), size)]


def evaluate(
    robot: Robot,
    make_controller: ControllerFactory,
    cfg: EvalConfig,
    name: str = "policy",
    latency_decisions: int = 2000,
    on_progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Evaluate the controller ``make_controller(robot)`` (a factory, so workers build their own).

    Args:
        robot: the arm.
        make_controller: picklable factory ``robot -> controller or policy`` (``functools.partial``
            of a module-level function for ``workers > 1``); see :func:`as_controller`.
        cfg: episodes, protocol, plant and expert, workers.
        name: controller name in the summary.
        latency_decisions: batch-1 decisions timed for the latency figures (0 to skip).
        on_progress: ``(episodes done, total)`` after every finished chunk.
    """
    t0 = time.perf_counter()
    indices = list(range(cfg.episodes))
    parts = chunks(indices, cfg.batch_per_worker)
    results: list[EpisodeResult] = []
    warnings = 0
    controller = as_controller(make_controller(robot), robot)
    if cfg.workers <= 1:
        outputs = (rollout(robot, controller, cfg, part) for part in parts)
        for res, w in outputs:
            results += res
            warnings += w
            if on_progress:
                on_progress(len(results), len(indices))
    else:
        check_picklable(make_controller, f"workers={cfg.workers}")
        with make_pool(cfg.workers, _worker_init, (robot, make_controller)) as pool:
            for res, w in pool.imap(_worker_run, [(cfg, part) for part in parts]):
                results += res
                warnings += w
                if on_progress:
                    on_progress(len(results), len(indices))
    results.sort(key=lambda r: r.index)
    wall = time.perf_counter() - t0
    latency = measure_latency(robot, controller, cfg, latency_decisions) if latency_decisions > 0 else None
    objective = cfg.expert.closed_loop_cost(robot).name
    summary = summarize(name, controller.observation, robot, cfg, results, warnings, latency, wall, objective)
    return EvalResult(summary, results)
