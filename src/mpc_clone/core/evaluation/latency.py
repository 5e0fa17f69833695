"""Per-decision latency at batch 1 on one thread, the same way for every controller.

The states come from expert rollouts of the evaluation episodes (the same states for every
controller; computed once and kept in the cache directory, :func:`expert_states`). Each decision is
``controller.act`` on one replayed state, timed with ``perf_counter``: for a policy that is
building its observation and the forward pass, for the expert its whole decision (the linear
expert's: the torque bounds and the MPC solve). Episodes are replayed in order, so stateful policies
(a GRU's hidden state, a window's history) see the sequence they would see in closed loop.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time

import numpy as np

from mpc_clone.core.evaluation.config import EvalConfig, default_cache_dir, specs_for
from mpc_clone.core.evaluation.controllers import Controller, StepBatch
from mpc_clone.core.robot import Robot

# the latency figures of every summary, benchmark and report, in microseconds
LATENCY_KEYS = ("p50", "p95", "p99", "mean")


def percentiles(times_s: np.ndarray | list[float]) -> dict[str, float]:
    """``{"p50", "p95", "p99", "mean"}`` in microseconds of decision times given in seconds (NumPy's
    default linear interpolation between samples)."""
    us = np.asarray(times_s, dtype=float) * 1e6
    if us.size == 0:
        raise ValueError("no decision times to take percentiles of")
    p50, p95, p99 = (float(v) for v in np.percentile(us, [50, 95, 99]))
    return {"p50": p50, "p95": p95, "p99": p99, "mean": float(us.mean())}


def expert_states(robot: Robot, cfg: EvalConfig, decisions: int) -> list[tuple[object, np.ndarray, np.ndarray]]:
    """``(spec, states (T, 2n), ee (T, 3))`` of enough expert episodes for ``decisions`` states.

    Episode ``i`` depends on the episode alone (the expert is reset per episode), so the rollouts
    are kept in the cache directory, keyed by everything they depend on, and only missing episodes
    are run: seconds per episode for the NMPC; for the linear expert the 1-2 s that a policy's and
    its expert's latencies would each spend on them (the demo's expert process makes them ahead,
    :class:`~mpc_clone.core.evaluation.cache.ExpertAhead`)."""
    episodes = math.ceil(decisions / cfg.steps)
    specs, _ = specs_for(robot, cfg, range(episodes))
    path = default_cache_dir() / f"states-{_states_key(robot, cfg)}.npz"
    have_x, have_p = _read_states(path)
    done = min(len(have_x), episodes)
    xs, ps = list(have_x[:done]), list(have_p[:done])
    if done < episodes:
        expert, sim = cfg.expert.make_expert(robot), cfg.expert.make_sim(robot)
        for spec in specs[done:]:
            expert.reset(spec.target)
            sim.reset(spec.q0, spec.qd0)
            states, ee = [], []
            for _ in range(cfg.steps):
                states.append(sim.state())
                ee.append(sim.ee_pos())
                sim.step(expert.act(sim).u)
            xs.append(np.array(states))
            ps.append(np.array(ee))
        if len(xs) > len(have_x):
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez(tmp, states=np.array(xs), ee=np.array(ps))
            tmp.replace(path)
    return [(spec, x, p) for spec, x, p in zip(specs, xs, ps, strict=True)]


def _states_key(robot: Robot, cfg: EvalConfig) -> str:
    from mpc_clone import __version__

    key = {"robot": robot.sha256, "expert": cfg.expert.to_dict(), "fingerprint": cfg.expert.fingerprint()}
    key.update(seed=cfg.seed, protocol=cfg.protocol, steps=cfg.steps, sampler=cfg.sampler, version=__version__)
    if not cfg.task.is_reach:  # reach keys stay what they were before tasks existed
        key["task"] = cfg.task.fingerprint()
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def _read_states(path) -> tuple[np.ndarray, np.ndarray]:
    empty = np.zeros((0, 0, 0))
    if not path.is_file():
        return empty, empty
    try:
        with np.load(path) as f:
            return f["states"], f["ee"]
    except (OSError, ValueError, KeyError):  # a torn or foreign file: recompute
        return empty, empty


def expert_observations(
    episodes: list[tuple[object, np.ndarray, np.ndarray]], observation: str, window: int = 1
) -> list[np.ndarray]:
    """The float32 observations (one ``[T, d]`` array per episode) of :func:`expert_states`'
    episodes in a policy's mode, as its runners build them."""
    from mpc_clone.core.observation import build_observations

    return [
        build_observations(
            observation, xs, np.tile(spec.target.position, (len(xs), 1)), ee, spec.target.ik.q, window
        ).astype(np.float32)
        for spec, xs, ee in episodes
    ]


# decisions replayed before the timed ones (caches and branch predictors warm)
WARMUP_DECISIONS = 200


def measure_latency(
    robot: Robot, controller: Controller, cfg: EvalConfig, decisions: int = 2000, warmup: int = WARMUP_DECISIONS
) -> dict[str, float]:
    """p50/p95/p99/mean in microseconds, the decision count, and the CPU share of the timed section."""
    try:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        torch, threads = None, None
    try:
        replay = cfg.expert.make_sim(robot)
        active = np.ones(1, dtype=bool)
        times: list[float] = []
        cpu = wall = 0.0
        for spec, states, ee in expert_states(robot, cfg, decisions + warmup):
            controller.reset([spec])
            for t, (x, p) in enumerate(zip(states, ee, strict=True)):
                replay.reset(x[: robot.n], x[robot.n :])
                replay.step_index = t  # where a moving reference is (reach: not read)
                step = StepBatch(x[None], p[None], [replay], active)
                c0, w0 = time.process_time(), time.perf_counter()
                controller.act(step)
                w1 = time.perf_counter()
                cpu += time.process_time() - c0
                wall += w1 - w0
                times.append(w1 - w0)
        t = np.array(times[warmup : warmup + decisions])
        return {
            **percentiles(t),
            "decisions": int(len(t)),
            "cpu_percent": float(100.0 * cpu / wall) if wall > 0 else 0.0,
        }
    finally:
        if torch is not None and threads is not None:
            torch.set_num_threads(threads)
