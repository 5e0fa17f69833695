"""The expert's evaluation, computed once per (robot, episodes, expert) and cached on disk."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from mpc_clone.core.episodes import EVAL_STREAM
from mpc_clone.core.evaluation.config import EvalConfig, default_cache_dir
from mpc_clone.core.evaluation.controllers import ExpertController, expert_factory
from mpc_clone.core.evaluation.latency import LATENCY_KEYS, WARMUP_DECISIONS, expert_states, measure_latency
from mpc_clone.core.evaluation.rollout import evaluate
from mpc_clone.core.robot import Robot

# bumped whenever what a cached result holds changes within one package version
# (a moving task's results carry tracking metrics: their keys are new, so reach's format stays 3)
CACHE_FORMAT = 4  # 2: per-episode costs, stop reasons and target rejections; 3: paper_success_rate;
# 4: chatter


def expert_cache_key(robot: Robot, cfg: EvalConfig) -> str:
    """Everything the expert's result depends on: episodes, robot, the expert's spec, version."""
    from mpc_clone import __version__

    key = {k: v for k, v in asdict(cfg).items() if k not in ("workers", "batch_per_worker", "record_qpos", "expert")}
    key.pop("record_trajectories", None)
    if cfg.stream == EVAL_STREAM:  # the evaluation stream's keys stay what they were before streams were chosen
        key.pop("stream")
    key.pop("perturbation", None)
    if not cfg.perturbation.is_none:  # a perturbed plant; the nominal key stays as it was
        key["perturbation"] = cfg.perturbation.to_dict()
    key.pop("task", None)
    if not cfg.task.is_reach:  # a moving task; reach keys stay what they were before tasks existed
        key["task"] = cfg.task.fingerprint()
    key.update(robot=robot.sha256, expert=cfg.expert.to_dict(), version=__version__, format=CACHE_FORMAT)
    if cfg.expert.kind != "linear":  # the NMPC's also names the CasADi build; the linear key stays as it was
        key["expert_fingerprint"] = cfg.expert.fingerprint()
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def evaluate_expert_cached(
    robot: Robot,
    cfg: EvalConfig,
    cache_dir: str | Path | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """The expert's evaluation JSON (with ``per_episode``) for these episodes, computed once
    (``on_progress(episodes done, total)`` while it is computed; not called on a cache hit)."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / f"expert-{expert_cache_key(robot, cfg)}.json"
    cached = _read(path)
    if cached is not None:
        return cached
    cache.mkdir(parents=True, exist_ok=True)
    # one process computes, the others wait for its file (the demo computes the expert while it
    # trains; parallel study trials ask for the same episodes)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cached = _read(path)  # computed while this process waited
        if cached is not None:
            return cached
        cfg = replace(cfg, record_qpos=0, record_trajectories=False)
        result = evaluate(
            robot, expert_factory(cfg.expert), cfg, name="expert", latency_decisions=0, on_progress=on_progress
        )
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(result.to_json(with_episodes=True))
        tmp.replace(path)
    return json.loads(path.read_text())


class ExpertAhead:
    """The expert's cached evaluation computed ahead, in one background process, while the caller
    does other work (the demo trains; the callback with ``expert_ahead`` too); the caller's later
    :func:`evaluate_expert_cached` on the same episodes reads its file, waiting on the cache lock
    while it is written. With ``latency_decisions`` the states the latencies replay are made first
    (:func:`~mpc_clone.core.evaluation.latency.expert_states`, cached). :meth:`close` ends the
    process (done by then, or no longer needed). A context manager."""

    def __init__(self, robot: Robot, cfg: EvalConfig, latency_decisions: int = 0):
        from mpc_clone.core.parallel import make_pool

        self._pool = make_pool(1)
        self._pool.apply_async(_compute_ahead, (robot, replace(cfg, workers=1, record_qpos=0), latency_decisions))

    def close(self) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.terminate()
            pool.join()

    def __enter__(self) -> ExpertAhead:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _compute_ahead(robot: Robot, cfg: EvalConfig, latency_decisions: int) -> None:
    if latency_decisions > 0:
        expert_states(robot, cfg, latency_decisions + WARMUP_DECISIONS)
    evaluate_expert_cached(robot, cfg)


def _read(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        path.unlink(missing_ok=True)  # a torn write: recompute
        return None


def expert_reference(
    robot: Robot,
    cfg: EvalConfig,
    latency_decisions: int = 2000,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """The expert on the same episodes (cached), with its latency measured now, in this process, so
    that policy and expert latencies always come from one process and one machine state."""
    expert = evaluate_expert_cached(robot, cfg, on_progress=on_progress)
    if latency_decisions > 0:
        lat = measure_latency(robot, ExpertController(robot, cfg.expert), cfg, latency_decisions)
        expert["latency_us"] = {k: lat[k] for k in LATENCY_KEYS}
        expert["cpu_percent"] = lat["cpu_percent"]
    return expert
