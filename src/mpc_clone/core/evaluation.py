"""The closed-loop evaluator: one harness for the expert, checkpoints and exported policies.

A *policy* is anything with ``observation`` (mode, see :mod:`mpc_clone.core.observation`),
``window`` (stacked states, 1 for none) and ``__call__(obs [B, d]) -> actions [B, n]`` on float
arrays in SI units; ``reset(batch_size)`` is called at the start of every batch of episodes (the
GRU clears its hidden state there). The expert is the :class:`ExpertController`.

Episodes run in lockstep: one batched policy call per control step for all the episodes of a
worker, episodes spread over worker processes. Episode ``i`` of a seed has the same target and
start for every controller (evaluation stream of :mod:`mpc_clone.core.episodes`).

Protocols: ``paper`` (start at q = 0, 150 steps) and ``random-start`` (random in-limit start).
Success at eps = end-effector error after the last step below eps; first passage = ever below.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mpc_clone.core.episodes import EVAL_STREAM, EpisodeSpec, make_episode
from mpc_clone.core.expert import Expert
from mpc_clone.core.mpc import MPCParams
from mpc_clone.core.observation import build_observations, goal_features, obs_dim
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import DEFAULT_ACTUATION, ArmSim
from mpc_clone.core.targets import make_sampler

TOLERANCES = (0.01, 0.02, 0.03, 0.05)
PROTOCOLS = {"paper": "zero", "random-start": "random"}
SETTLE_STEPS = 10  # "settled at eps": inside eps for the last SETTLE_STEPS steps


@runtime_checkable
class Policy(Protocol):
    observation: str
    window: int

    def __call__(self, obs: np.ndarray) -> np.ndarray: ...


class ExpertController:
    """The IK + MPC expert as an evaluator controller (acts on the simulations directly)."""

    observation = None
    window = 1
    name = "expert"

    def __init__(self, robot: Robot):
        self.robot = robot
        self._experts: list[Expert] = []

    def start(self, targets: Sequence[np.ndarray], q_targets: Sequence[np.ndarray], dt: float = 0.05) -> None:
        """New batch of episodes: one expert (MPC with its warm start) per episode, IK done.

        Args:
            targets: Cartesian targets.
            q_targets: their IK joint targets.
            dt: control period, which is also the MPC's model step.
        """
        if self._experts and self._experts[0].mpc_params.dt != dt:
            self._experts.clear()
        while len(self._experts) < len(targets):
            self._experts.append(Expert(self.robot, mpc_params=MPCParams(dt=dt)))
        for expert, q_des in zip(self._experts, q_targets, strict=False):
            expert.set_joint_target(q_des)

    def act_on(self, sims: Sequence[ArmSim], active: np.ndarray) -> np.ndarray:
        out = np.zeros((len(sims), self.robot.n))
        for b, sim in enumerate(sims):
            if active[b]:
                out[b] = self._experts[b].act(sim).u
        return out


@dataclass
class EvalConfig:
    """What to evaluate on.

    Args:
        episodes: number of episodes (indices 0..episodes-1 of the evaluation stream of ``seed``).
        steps: control steps per episode.
        seed: target/start seed.
        protocol: ``paper`` or ``random-start``.
        actuation: simulation actuation mode (must match the data the policy learned from).
        control_period: seconds per control step.
        tolerances: success tolerances in m.
        sampler: target sampler (``auto``: the paper's region on the paper's arm).
        workers: worker processes (1: in this process).
        batch_per_worker: episodes run in lockstep per batch inside a worker.
        record_qpos: keep the full ``qpos`` per step of the first this-many episodes (for videos).
    """

    episodes: int = 1000
    steps: int = 150
    seed: int = 0
    protocol: str = "paper"
    actuation: str = DEFAULT_ACTUATION
    control_period: float = 0.05
    tolerances: tuple[float, ...] = TOLERANCES
    sampler: str = "auto"
    workers: int = 1
    batch_per_worker: int = 100
    record_qpos: int = 0

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {tuple(PROTOCOLS)}, got {self.protocol!r}")
        self.tolerances = tuple(float(t) for t in self.tolerances)


@dataclass
class EpisodeResult:
    index: int
    target: list[float]
    q0: list[float]
    final_error: float
    errors: list[float]  # error before each step and after the last (steps + 1 values)
    steps_to_first_entry: dict[str, int | None]  # per tolerance: first step inside, None if never
    failed: str | None  # reason when the episode broke (non-finite action, unstable simulation)
    saturated: int
    ik_time_s: float
    qpos: list[list[float]] | None = None  # (steps + 1, nq) when recorded


@dataclass
class EvalResult:
    summary: dict[str, Any]
    episodes: list[EpisodeResult] = field(repr=False)

    def to_json(self, path: str | Path | None = None, with_episodes: bool = True) -> str:
        """Strict JSON: non-finite numbers (a failed episode's final error) become ``null``."""
        payload = dict(self.summary)
        if with_episodes:
            payload["per_episode"] = [{k: v for k, v in asdict(e).items() if k != "qpos"} for e in self.episodes]
        text = json.dumps(finite_or_null(payload), indent=2, allow_nan=False)
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(text)
        return text


def finite_or_null(obj: Any) -> Any:
    """Replace NaN/inf floats by None, recursively (RFC 8259 JSON has no NaN or Infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    return obj


# ---------------------------------------------------------------------- episodes
def episode_specs(robot: Robot, cfg: EvalConfig, indices: Sequence[int]) -> tuple[list[EpisodeSpec], float]:
    """Specs of the given episodes and the IK time per target (s), once per target."""
    from mpc_clone.core.ik import IKSolver

    sampler = make_sampler(cfg.sampler, IKSolver(robot))
    t0 = time.perf_counter()
    specs = [make_episode(robot, sampler, cfg.seed, i, PROTOCOLS[cfg.protocol], stream=EVAL_STREAM) for i in indices]
    ik_time = (time.perf_counter() - t0) / max(len(indices), 1)
    return specs, ik_time


def _run_batch(
    robot: Robot, controller: Policy | ExpertController, specs: list[EpisodeSpec], cfg: EvalConfig, ik_time: float
) -> tuple[list[EpisodeResult], int]:
    n, steps, batch = robot.n, cfg.steps, len(specs)
    sims = [ArmSim(robot, cfg.actuation, cfg.control_period) for _ in specs]
    for sim, spec in zip(sims, specs, strict=True):
        sim.reset(spec.q0, spec.qd0)
    targets = np.array([s.target.position for s in specs])
    q_targets = np.array([s.target.ik.q for s in specs])
    is_expert = isinstance(controller, ExpertController)
    if is_expert:
        controller.start(list(targets), list(q_targets), cfg.control_period)
    elif hasattr(controller, "reset"):
        controller.reset(batch)
    window = int(getattr(controller, "window", 1) or 1)
    mode = getattr(controller, "observation", None)
    history = None
    errors = np.full((batch, steps + 1), np.nan)
    failed: list[str | None] = [None] * batch
    active = np.ones(batch, dtype=bool)
    saturated = np.zeros(batch, dtype=np.int64)
    record = [b for b, spec in enumerate(specs) if spec.index < cfg.record_qpos]
    qpos: dict[int, list[list[float]]] = {b: [] for b in record}
    for t in range(steps + 1):
        states = np.array([sim.state() for sim in sims])
        ee = np.array([sim.ee_pos() for sim in sims])
        err = np.linalg.norm(targets - ee, axis=1)
        errors[active, t] = err[active]
        for b in record:
            if active[b]:
                qpos[b].append(sims[b].data.qpos.tolist())
        if t == steps or not active.any():
            break
        if is_expert:
            actions = controller.act_on(sims, active)
        else:
            if window > 1:
                history = np.repeat(states[:, None], window, 1) if history is None else history
                history = np.concatenate([history[:, 1:], states[:, None]], axis=1)
                state_part = history.reshape(batch, -1)
            else:
                state_part = states
            obs = np.concatenate([state_part, goal_features(mode, states, targets, ee, q_targets)], axis=1)
            with np.errstate(all="ignore"):
                actions = np.asarray(controller(obs), dtype=float).reshape(batch, n)
        for b, sim in enumerate(sims):
            if not active[b]:
                continue
            if not np.all(np.isfinite(actions[b])):
                failed[b], active[b] = f"non-finite action at step {t}", False
                continue
            info = sim.step(actions[b])
            saturated[b] += info.saturated
            if info.unstable:
                failed[b], active[b] = f"unstable simulation at step {t}", False
    warnings = sum(int(w.number) for sim in sims for w in sim.data.warning)
    results = []
    for b, spec in enumerate(specs):
        e = errors[b]
        final = float(e[-1]) if failed[b] is None else math.inf
        first = {}
        for tol in cfg.tolerances:
            inside = np.nonzero(e < tol)[0]
            first[str(tol)] = int(inside[0]) if len(inside) else None
        results.append(
            EpisodeResult(
                index=spec.index,
                target=spec.target.position.tolist(),
                q0=spec.q0.tolist(),
                final_error=final,
                errors=[float(v) for v in e],
                steps_to_first_entry=first,
                failed=failed[b],
                saturated=int(saturated[b]),
                ik_time_s=ik_time,
                qpos=qpos.get(b),
            )
        )
    return results, warnings


def _rollout(robot: Robot, controller, cfg: EvalConfig, indices: Sequence[int]) -> tuple[list[EpisodeResult], int]:
    specs, ik_time = episode_specs(robot, cfg, indices)
    results, warnings = [], 0
    for start in range(0, len(specs), cfg.batch_per_worker):
        res, w = _run_batch(robot, controller, specs[start : start + cfg.batch_per_worker], cfg, ik_time)
        results += res
        warnings += w
    return results, warnings


_W: dict[str, Any] = {}


def worker_context() -> mp.context.BaseContext:
    """``forkserver`` where available, else ``spawn``: never a plain ``fork`` of a process that may
    hold torch, MLflow or Lightning threads (a forked child can deadlock on their locks). The
    factory given to :func:`evaluate` must therefore be picklable (a module-level function or a
    ``functools.partial`` of one)."""
    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


def _worker_init(robot_xml: str, site: str, factory: Callable[[Robot], Any]) -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency, but the core does not need it
        pass
    robot = Robot(xml=robot_xml, site=site)
    _W.update(robot=robot, controller=factory(robot))


def _worker_run(args: tuple[EvalConfig, list[int]]) -> tuple[list[EpisodeResult], int]:
    cfg, indices = args
    return _rollout(_W["robot"], _W["controller"], cfg, indices)


# ---------------------------------------------------------------------- latency
def measure_latency(
    robot: Robot,
    controller: Policy | ExpertController,
    cfg: EvalConfig,
    decisions: int = 2000,
    warmup: int = 200,
) -> dict[str, float]:
    """Per-decision latency at batch 1 on one thread, on states of real expert episodes.

    The states come from expert rollouts of the evaluation episodes (the same states for every
    controller). Each decision is timed with ``perf_counter``: for a policy, the forward pass on
    a prebuilt observation; for the expert, torque bounds + MPC solve. Returns p50/p95/p99/mean
    in microseconds and the CPU share of the timed section.
    """
    try:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        torch, threads = None, None
    try:
        episodes = math.ceil((decisions + warmup) / cfg.steps)
        specs, _ = episode_specs(robot, cfg, range(episodes))
        expert = Expert(robot, mpc_params=MPCParams(dt=cfg.control_period))
        sim = ArmSim(robot, cfg.actuation, cfg.control_period)
        is_expert = isinstance(controller, ExpertController)
        times: list[float] = []
        cpu = wall = 0.0
        window = int(getattr(controller, "window", 1) or 1)
        for spec in specs:
            expert.set_joint_target(spec.target.ik.q)
            sim.reset(spec.q0, spec.qd0)
            states, ee = [], []
            for _ in range(cfg.steps):
                states.append(sim.state())
                ee.append(sim.ee_pos())
                sim.step(expert.act(sim).u)
            states_a, ee_a = np.array(states), np.array(ee)
            if is_expert:
                probe = Expert(robot, mpc_params=MPCParams(dt=cfg.control_period))
                probe.set_joint_target(spec.target.ik.q)
                replay = ArmSim(robot, cfg.actuation, cfg.control_period)
                for x in states_a:
                    replay.reset(x[: robot.n], x[robot.n :])
                    c0, w0 = time.process_time(), time.perf_counter()
                    probe.act(replay)
                    w1 = time.perf_counter()
                    cpu += time.process_time() - c0
                    wall += w1 - w0
                    times.append(w1 - w0)
            else:
                targets = np.tile(spec.target.position, (len(states_a), 1))
                obs = build_observations(controller.observation, states_a, targets, ee_a, spec.target.ik.q, window)
                obs = obs.astype(np.float32)
                if hasattr(controller, "reset"):
                    controller.reset(1)
                for row in obs:
                    x = row[None]
                    c0, w0 = time.process_time(), time.perf_counter()
                    controller(x)
                    w1 = time.perf_counter()
                    cpu += time.process_time() - c0
                    wall += w1 - w0
                    times.append(w1 - w0)
            if len(times) >= decisions + warmup:
                break
        t = np.array(times[warmup : warmup + decisions])
        return {
            "p50": float(np.percentile(t, 50) * 1e6),
            "p95": float(np.percentile(t, 95) * 1e6),
            "p99": float(np.percentile(t, 99) * 1e6),
            "mean": float(t.mean() * 1e6),
            "decisions": int(len(t)),
            "cpu_percent": float(100.0 * cpu / wall) if wall > 0 else 0.0,
        }
    finally:
        if torch is not None and threads is not None:
            torch.set_num_threads(threads)


# ---------------------------------------------------------------------- summary and entry point
def summarize(
    name: str,
    observation: str | None,
    robot: Robot,
    cfg: EvalConfig,
    results: list[EpisodeResult],
    warnings: int,
    latency: dict[str, float] | None,
    wall_time_s: float,
) -> dict[str, Any]:
    finals = np.array([r.final_error for r in results])
    errors = [np.array(r.errors) for r in results]
    tracking = np.array([np.nanmean(e) for e in errors])
    ok = np.isfinite(finals)
    tol_keys = [str(t) for t in cfg.tolerances]

    def settled(e: np.ndarray, tol: float) -> bool:
        tail = e[-SETTLE_STEPS:]
        return bool(np.all(np.isfinite(tail)) and np.all(tail < tol))

    first_steps = {
        k: [r.steps_to_first_entry[k] for r in results if r.steps_to_first_entry[k] is not None] for k in tol_keys
    }
    reasons: dict[str, int] = {}
    for r in results:
        if r.failed:
            key = r.failed.split(" at step")[0]
            reasons[key] = reasons.get(key, 0) + 1
    return {
        "controller": name,
        "observation": observation,
        "protocol": cfg.protocol,
        "actuation": cfg.actuation,
        "episodes": len(results),
        "steps": cfg.steps,
        "seed": cfg.seed,
        "robot_sha256": robot.sha256,
        "success_rate": {k: float(np.mean(finals < float(k))) for k in tol_keys},
        "first_passage_rate": {
            k: float(np.mean([r.steps_to_first_entry[k] is not None for r in results])) for k in tol_keys
        },
        "settled_rate": {k: float(np.mean([settled(e, float(k)) for e in errors])) for k in tol_keys},
        "mean_steps_to_first_entry": {k: (float(np.mean(v)) if v else None) for k, v in first_steps.items()},
        "mean_final_error_m": float(finals[ok].mean()) if ok.any() else math.inf,
        "mean_tracking_error_m": float(np.nanmean(tracking)),
        "failed_episodes": int((~ok).sum()),
        "failure_reasons": reasons,
        "mujoco_warnings": int(warnings),
        "saturated_substeps": int(sum(r.saturated for r in results)),
        "ik_time_us_per_target": float(results[0].ik_time_s * 1e6) if results else 0.0,
        "latency_us": {k: latency[k] for k in ("p50", "p95", "p99", "mean")} if latency else None,
        "latency_decisions": latency.get("decisions") if latency else None,
        "cpu_percent": latency.get("cpu_percent") if latency else None,
        "wall_time_s": wall_time_s,
    }


def evaluate(
    robot: Robot,
    make_controller: Callable[[Robot], Policy | ExpertController],
    cfg: EvalConfig,
    name: str = "policy",
    latency_decisions: int = 2000,
    on_progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Evaluate the controller ``make_controller(robot)`` (a factory, so workers can build their own).

    Args:
        robot: the arm.
        make_controller: picklable factory ``robot -> controller`` (``functools.partial`` of a
            module-level function for ``workers > 1``).
        cfg: episodes, protocol, workers.
        name: controller name in the summary.
        latency_decisions: batch-1 decisions timed for the latency figures (0 to skip).
        on_progress: ``(episodes done, total)`` after every finished chunk.
    """
    t0 = time.perf_counter()
    indices = list(range(cfg.episodes))
    chunks = _chunks(indices, cfg.batch_per_worker)
    results: list[EpisodeResult] = []
    warnings = 0
    controller = make_controller(robot)
    check_policy_dims(controller, robot)
    if cfg.workers <= 1:
        for chunk in chunks:
            res, w = _rollout(robot, controller, cfg, chunk)
            results += res
            warnings += w
            if on_progress:
                on_progress(len(results), len(indices))
    else:
        try:
            pickle.dumps(make_controller)
        except Exception as exc:
            raise ValueError(
                f"workers={cfg.workers} needs a picklable controller factory (a module-level function or a"
                f" functools.partial of one), got {make_controller!r}: {exc}"
            ) from exc
        with worker_context().Pool(cfg.workers, _worker_init, (robot.xml, robot.site_name, make_controller)) as pool:
            for res, w in pool.imap(_worker_run, [(cfg, c) for c in chunks]):
                results += res
                warnings += w
                if on_progress:
                    on_progress(len(results), len(indices))
    results.sort(key=lambda r: r.index)
    wall = time.perf_counter() - t0
    latency = measure_latency(robot, controller, cfg, latency_decisions) if latency_decisions > 0 else None
    observation = getattr(controller, "observation", None)
    return EvalResult(summarize(name, observation, robot, cfg, results, warnings, latency, wall), results)


def _chunks(indices: list[int], batch: int) -> list[list[int]]:
    """Chunks of ``batch`` episodes. The size does not depend on the worker count, so a policy sees
    the same batches (bit-identical float results) with any ``workers``."""
    size = max(1, batch)
    return [indices[i : i + size] for i in range(0, len(indices), size)]


# ---------------------------------------------------------------------- expert cache
def expert_cache_key(robot: Robot, cfg: EvalConfig) -> str:
    """Everything the expert's result depends on: episodes, robot, the expert's parameters, version."""
    from mpc_clone import __version__
    from mpc_clone.core.ik import IKParams

    key = {k: v for k, v in asdict(cfg).items() if k not in ("workers", "batch_per_worker", "record_qpos")}
    key["robot"] = robot.sha256
    sim = ArmSim(robot, cfg.actuation, cfg.control_period)
    key["expert"] = {
        "ik": IKParams().to_dict(),
        "mpc": MPCParams(dt=cfg.control_period).to_dict(),
        "friction_compensation": sim.friction_compensation,
        "torque_margin": sim.torque_margin,
        "version": __version__,
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def default_cache_dir() -> Path:
    return Path(os.environ.get("MPC_CLONE_CACHE", Path.home() / ".cache" / "mpc-clone"))


def evaluate_expert_cached(
    robot: Robot, cfg: EvalConfig, cache_dir: str | Path | None = None, latency_decisions: int = 2000
) -> dict[str, Any]:
    """The expert's summary for (robot, protocol, seed, episodes, ...), computed once and cached."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache / f"expert-{expert_cache_key(robot, cfg)}.json"
    if path.is_file():
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            path.unlink()  # a torn write: recompute
    result = evaluate(robot, ExpertController, cfg, name="expert", latency_decisions=latency_decisions)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(result.to_json(with_episodes=True))
    tmp.replace(path)
    return json.loads(path.read_text())


def expert_reference(robot: Robot, cfg: EvalConfig, latency_decisions: int = 2000) -> dict[str, Any]:
    """The expert on the same episodes (cached), with its latency measured now, in this process, so
    that policy and expert latencies always come from one process and one machine state."""
    expert = evaluate_expert_cached(robot, cfg, latency_decisions=0)
    if latency_decisions > 0:
        lat = measure_latency(robot, ExpertController(robot), cfg, latency_decisions)
        expert["latency_us"] = {k: lat[k] for k in ("p50", "p95", "p99", "mean")}
        expert["cpu_percent"] = lat["cpu_percent"]
    return expert


def check_policy_dims(controller: Any, robot: Robot) -> None:
    """Raise a clear error when a policy's declared input size does not fit this robot."""
    expected = getattr(controller, "input_dim", None)
    mode = getattr(controller, "observation", None)
    if expected is None or mode is None:
        return
    d = obs_dim(mode, robot.n, int(getattr(controller, "window", 1) or 1))
    if int(expected) != d:
        raise ValueError(
            f"the policy takes {expected} inputs but a {robot.n}-joint arm in {mode!r} mode gives {d}:"
            " is --robot the arm the policy was trained on?"
        )
