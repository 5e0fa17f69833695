"""Per-episode results, the summary JSON (SPEC section 6 and beyond), and comparisons."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core.evaluation.config import CHATTER_STEPS, PAPER_STOP_M, PAPER_TIERS, SETTLE_STEPS, EvalConfig
from mpc_clone.core.evaluation.latency import LATENCY_KEYS
from mpc_clone.core.evaluation.tracking import EPISODE_FIELDS, summarize_tracking
from mpc_clone.core.robot import Robot
from mpc_clone.core.stall import count_reasons
from mpc_clone.core.targets import rejection_summary

# one-sided 95 % normal quantile for the Wilson lower confidence bound
Z_95_ONE_SIDED = 1.6448536269514722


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
    action_bound_steps: int = 0  # steps at which the policy's output clamp bound (any joint)
    fallback_steps: int = 0  # a guarded controller's: steps at which its expert decided (core/evaluation/guard.py)
    # closed-loop cost on the expert's own objective (its spec's closed_loop_cost; the linear
    # MPC's: sum of |x - x_ref|_Q^2 + |u|_R^2 over the steps plus |x_T - x_ref|_QN^2, x_ref =
    # [q_des, 0]; the NMPC's: its Cartesian stage and terminal costs), u the applied action; inf when failed
    cost: float = math.nan
    # the largest joint's standard deviation of the command over the last CHATTER_STEPS steps (the
    # command's unit: rad/s^2 for an acceleration policy); NaN when the episode failed or was shorter
    chatter: float = math.nan
    qpos: list[list[float]] | None = None  # (steps + 1, nq) when recorded
    # why the episode ended 1 cm or more from its target ('' otherwise; see core/stall.py), the
    # control step of its stall, and the target draws its sampler rejected (by reason)
    stop_reason: str = ""
    stop_detail: str = ""
    stop_step: int | None = None
    target_draws: int = 1
    target_rejected: dict[str, int] = field(default_factory=dict)
    target_rejected_pairs: dict[str, dict[str, int]] = field(default_factory=dict)  # reason -> {body/body: n}
    # trajectories (``record_trajectories``): NaN after a failure
    states: np.ndarray | None = field(default=None, repr=False)  # (steps + 1, 2n)
    ee_pos: np.ndarray | None = field(default=None, repr=False)  # (steps + 1, 3)
    actions: np.ndarray | None = field(default=None, repr=False)  # (steps, n) applied
    torques: np.ndarray | None = field(default=None, repr=False)  # (steps, n) mean applied joint torque
    saturated_steps: np.ndarray | None = field(default=None, repr=False)  # (steps,) clamped substeps
    q_target: np.ndarray | None = field(default=None, repr=False)  # (n,)
    reference_positions: np.ndarray | None = field(default=None, repr=False)  # (steps + 1, 3) a moving task's
    # tracking metrics of a moving task (core/evaluation/tracking.py); None for reach
    transient_steps: int | None = None  # steps left out at the start (the reference's lead-in)
    tracking_rmse_m: float | None = None  # after the transient; inf when failed
    tracking_max_error_m: float | None = None
    time_within: dict[str, float] | None = None  # per tolerance: fraction of steps after the transient
    torque_limit_steps: int | None = None  # control steps after the transient with the actuators clamped
    segment_starts: list[int] | None = None  # jump/waypoints: the held segments' first steps
    settling_steps: dict[str, list[int | None]] | None = None  # per tolerance, per segment: steps to settle


_NOT_IN_JSON = ("qpos", "states", "ee_pos", "actions", "torques", "saturated_steps", "q_target", "reference_positions")
# a reach episode's JSON keeps the keys it had before tasks existed
_TRACKING_ONLY = ("reference_positions", *EPISODE_FIELDS)


@dataclass
class EvalResult:
    summary: dict[str, Any]
    episodes: list[EpisodeResult] = field(repr=False)

    def to_json(self, path: str | Path | None = None, with_episodes: bool = True) -> str:
        """Strict JSON: non-finite numbers (a failed episode's final error) become ``null``."""
        payload = dict(self.summary)
        if with_episodes:
            payload["per_episode"] = [
                {k: v for k, v in asdict(e).items() if k not in _NOT_IN_JSON
                 and not (k in _TRACKING_ONLY and e.transient_steps is None)} for e in self.episodes
            ]  # fmt: skip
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
    if isinstance(obj, np.generic):
        return finite_or_null(obj.item())
    return obj


def wilson_lower(successes: int, n: int, z: float = Z_95_ONE_SIDED) -> float:
    """One-sided lower confidence bound (Wilson score) of a success rate; 95 % by default."""
    if n <= 0:
        return 0.0
    p = successes / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, (centre - half) / (1 + z * z / n))


def paper_success_rate(results: list[EpisodeResult]) -> dict[str, float]:
    """Success under the paper's definition (SPEC section 5.9), per tier of :data:`PAPER_TIERS`: an
    episode counts at every tier once it entered :data:`PAPER_STOP_M` (the paper stopped it there),
    otherwise when its final error is below the tier (a failed episode's is infinite)."""
    entered = [bool(np.any(np.asarray(r.errors, dtype=float) < PAPER_STOP_M)) for r in results]
    finals = [r.final_error if r.final_error is not None else math.inf for r in results]
    n = max(1, len(results))
    return {t: sum(e or f < float(t) for e, f in zip(entered, finals, strict=True)) / n for t in PAPER_TIERS}


def summarize(
    name: str,
    observation: str | None,
    robot: Robot,
    cfg: EvalConfig,
    results: list[EpisodeResult],
    warnings: int,
    latency: dict[str, float] | None,
    wall_time_s: float,
    cost_objective: str = "",
) -> dict[str, Any]:
    finals = np.array([r.final_error for r in results])
    errors = [np.array(r.errors) for r in results]
    tracking = np.array([np.nanmean(e) for e in errors])
    ok = np.isfinite(finals)
    n = len(results)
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
    successes = {k: int(np.sum(finals < float(k))) for k in tol_keys}
    costs = np.array([r.cost for r in results])
    summary = {
        "controller": name,
        "observation": observation,
        "protocol": cfg.protocol,
        "actuation": cfg.actuation,
        "episodes": n,
        "steps": cfg.steps,
        "seed": cfg.seed,
        "robot_sha256": robot.sha256,
        "expert_fingerprint": cfg.expert.fingerprint(),
        # the expert the plant and the cost are its own of (kind, label, record)
        "expert_kind": cfg.expert.kind,
        "expert": {"label": cfg.expert.label, **cfg.expert.to_dict()},
        "cost_objective": cost_objective,
        # the plant's perturbation (core/perturbation.py), drawn per episode; none: the nominal plant
        "perturbation": cfg.perturbation.to_dict(),
        "perturbation_fingerprint": None if cfg.perturbation.is_none else cfg.perturbation.fingerprint(),
        # success at eps: the end-effector error after the last step is below eps
        "success_rate": {k: successes[k] / n for k in tol_keys},
        "success_lower95": {k: wilson_lower(successes[k], n) for k in tol_keys},
        # first passage at eps: the error was below eps at some step (the paper's 2 cm "success")
        "first_passage_rate": {
            k: float(np.mean([r.steps_to_first_entry[k] is not None for r in results])) for k in tol_keys
        },
        # the paper's success (2 cm: first passage with early stop; 3/5 cm: the error at that stop)
        "paper_success_rate": paper_success_rate(results),
        "settled_rate": {k: float(np.mean([settled(e, float(k)) for e in errors])) for k in tol_keys},
        "mean_steps_to_first_entry": {k: (float(np.mean(v)) if v else None) for k, v in first_steps.items()},
        # over the episodes that did not fail; failed_episodes says how many are left out
        "mean_final_error_m": float(finals[ok].mean()) if ok.any() else math.inf,
        "median_final_error_m": float(np.median(finals[ok])) if ok.any() else math.inf,
        "mean_tracking_error_m": float(np.nanmean(tracking)),
        "failed_episodes": int((~ok).sum()),
        "failure_reasons": reasons,
        # episodes ending 1 cm or more from their target, by reason (core/stall.py)
        "stop_reasons": count_reasons([r.stop_reason for r in results]),
        "target_rejection": rejection_summary(
            (r.target_draws, r.target_rejected, r.target_rejected_pairs) for r in results
        ),
        "median_cost": float(np.median(costs)) if n else math.nan,
        # the command's spread over each episode's last CHATTER_STEPS steps (largest joint's standard
        # deviation): a limit cycle at rest, which success tiers do not show; None when not measured
        "chatter": chatter_summary(results),
        "mujoco_warnings": int(warnings),
        "saturated_substeps": int(sum(r.saturated for r in results)),
        # control steps at which a policy's output clamp (the training labels' range) bound
        "action_bound_steps": int(sum(r.action_bound_steps for r in results)),
        # a guarded controller's: control steps its expert decided, and the episodes where it did
        "fallback_steps": int(sum(r.fallback_steps for r in results)),
        "fallback_episodes": int(sum(r.fallback_steps > 0 for r in results)),
        "ik_time_us_per_target": float(results[0].ik_time_s * 1e6) if results else 0.0,
        "latency_us": {k: latency[k] for k in LATENCY_KEYS} if latency else None,
        "latency_decisions": latency.get("decisions") if latency else None,
        # process CPU time over wall time of the timed decisions (one thread: ~100 % unless the
        # process was descheduled); the paper's "CPU %" had no stated definition
        "cpu_percent": latency.get("cpu_percent") if latency else None,
        "wall_time_s": wall_time_s,
        # what the episodes follow (core/task.py); reach: {"kind": "reach"} and nothing else
        "task": cfg.task.to_dict(),
    }
    if not cfg.task.is_reach:
        summary["task_fingerprint"] = cfg.task.fingerprint()
        tracking = summarize_tracking(results, cfg.tolerances, cfg.steps)
        if tracking is not None and "settled_segments" in tracking:
            tracking["settle_lower95"] = {
                k: wilson_lower(v, tracking["segments"]) for k, v in tracking["settled_segments"].items()
            }
        summary["tracking"] = tracking
    return summary


def chatter_summary(results: list[EpisodeResult]) -> dict[str, float] | None:
    """Median, 95th percentile and largest per-episode chatter over the episodes that measured one."""
    values = np.array([r.chatter for r in results if r.chatter is not None and math.isfinite(r.chatter)])
    if not len(values):
        return None
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)), "max": float(values.max()),
            "steps": CHATTER_STEPS, "episodes": len(values)}  # fmt: skip


def cost_ratio(episodes: list[EpisodeResult], expert: dict[str, Any]) -> dict[str, float] | None:
    """Per-episode closed-loop cost over the expert's on the same episode: median and p95.

    Args:
        episodes: the controller's episode results.
        expert: the expert's evaluation JSON (with ``per_episode``) on the same episodes.

    Returns:
        ``{"median", "p95", "episodes"}``; ``None`` when the expert's episodes do not match.
    """
    theirs = {e["index"]: e.get("cost") for e in expert.get("per_episode") or []}
    ratios = []
    for e in episodes:
        ref = theirs.get(e.index)
        if ref is None or not ref > 0:
            return None
        ratios.append(e.cost / ref if math.isfinite(e.cost) else math.inf)
    if not ratios:
        return None
    r = np.array(ratios)
    return {"median": float(np.median(r)), "p95": float(np.percentile(r, 95)), "episodes": len(r)}
