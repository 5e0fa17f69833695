"""Tracking metrics of a moving task (core/task.py): per episode, and over an evaluation.

A reach episode has none (its fields stay ``None`` and its summary has no ``tracking`` block). For
a moving task (``spec.target.reference`` set) the error of step ``t`` is the end-effector's distance
to ``reference.positions[t]`` (before the step's decision; ``t = steps``: after the last step), and:

* the *transient* is the reference's ``lead_in`` steps (the held start point the arm reaches from
  rest; 0 for ``jump``/``waypoints``): the whole-episode metrics start after it
  (``transient_steps``, stated in every summary);
* ``tracking_rmse_m`` / ``tracking_max_error_m``: root mean square and maximum of the errors of
  steps ``transient .. steps`` (infinite when the episode failed: its errors stop);
* ``time_within``: per tolerance, the fraction of those steps with error below it;
* ``torque_limit_steps``: control steps ``transient .. steps - 1`` in which the actuators clamped
  (any joint, any substep: the simulation's ``saturated`` counter);
* per held segment (``reference.segments``: ``jump``/``waypoints``, the first starting at step 0),
  ``settling_steps``: per tolerance, the steps from the segment's start to the first step of a run
  of :data:`SETTLE_STEPS` consecutive errors below the tolerance inside the segment (``None``: it
  never settled there). The summary's ``settle_rate`` is the fraction of all segments settled
  ("success after each settle"), with its one-sided 95 % Wilson bound.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from mpc_clone.core.evaluation.config import SETTLE_STEPS

# EpisodeResult fields this module fills (None for reach)
EPISODE_FIELDS = (
    "transient_steps",
    "tracking_rmse_m",
    "tracking_max_error_m",
    "time_within",
    "torque_limit_steps",
    "segment_starts",
    "settling_steps",
)


def first_settle(inside: np.ndarray, run: int = SETTLE_STEPS) -> int | None:
    """Index of the first step that starts ``run`` consecutive True values of ``inside``, or None."""
    if len(inside) < run:
        return None
    counts = np.convolve(inside.astype(np.int64), np.ones(run, dtype=np.int64), mode="valid")
    hits = np.flatnonzero(counts == run)
    return int(hits[0]) if len(hits) else None


def episode_tracking(
    errors: np.ndarray,
    saturated_steps: np.ndarray,
    reference: Any,
    tolerances: Sequence[float],
    failed: bool,
) -> dict[str, Any]:
    """The tracking fields of one episode.

    Args:
        errors: ``(steps + 1,)`` error to the reference point of each step (NaN after a failure).
        saturated_steps: ``(steps,)`` clamped (joint, substep) pairs of each control step.
        reference: the episode's :class:`~mpc_clone.core.task.Reference`.
        tolerances: tolerances in m.
        failed: the episode broke (its RMSE and maximum are then infinite).
    """
    e = np.asarray(errors, dtype=float)
    steps = len(e) - 1
    start = min(int(reference.lead_in), steps)
    tail = e[start:]
    with np.errstate(invalid="ignore"):
        within = {str(t): float(np.mean(tail < t)) for t in tolerances}
    bad = failed or not np.all(np.isfinite(tail))
    seg_starts = [int(s) for s in reference.segments if s <= steps]
    settling: dict[str, list[int | None]] | None = None
    if seg_starts:
        bounds = [*seg_starts, steps + 1]
        settling = {}
        for t in tolerances:
            with np.errstate(invalid="ignore"):
                inside = e < t
            settling[str(t)] = [first_settle(inside[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    return {
        "transient_steps": start,
        "tracking_rmse_m": math.inf if bad else float(np.sqrt(np.mean(tail**2))),
        "tracking_max_error_m": math.inf if bad else float(np.max(tail)),
        "time_within": within,
        "torque_limit_steps": int(np.count_nonzero(np.asarray(saturated_steps)[start:] > 0)),
        "segment_starts": seg_starts or None,
        "settling_steps": settling,
    }


def _stats(values: list[float]) -> dict[str, float | None]:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if not len(v):
        return {"mean": None, "median": None, "p95": None, "max": None}
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
    }


def summarize_tracking(results: Sequence[Any], tolerances: Sequence[float], steps: int) -> dict[str, Any] | None:
    """The ``tracking`` block of a summary (None when no episode has a reference: reach).

    RMSE and maximum-error statistics are over the episodes that did not fail (the summary's
    ``failed_episodes`` counts the others); time within tolerance and torque-limit hits over all.
    The settle rate's Wilson bound is added by the summary (``settle_lower95``)."""
    moving = [r for r in results if r.tracking_rmse_m is not None]
    if not moving:
        return None
    keys = [str(t) for t in tolerances]
    transients = sorted({r.transient_steps for r in moving})
    counted = sum(steps - r.transient_steps for r in moving)
    hits = sum(r.torque_limit_steps for r in moving)
    out: dict[str, Any] = {
        # steps left out at the start of each episode (the reference's lead-in); one value per task
        "transient_steps": transients[0] if len(transients) == 1 else transients,
        "episodes": len(moving),
        "rmse_m": _stats([r.tracking_rmse_m for r in moving]),
        "max_error_m": _stats([r.tracking_max_error_m for r in moving]),
        "time_within": {k: float(np.mean([r.time_within[k] for r in moving])) for k in keys},
        "torque_limit_steps": int(hits),
        "torque_limit_step_fraction": hits / counted if counted else 0.0,
        "torque_limit_episodes": int(sum(r.torque_limit_steps > 0 for r in moving)),
    }
    segmented = [r for r in moving if r.settling_steps is not None]
    if segmented:
        n_seg = sum(len(r.segment_starts) for r in segmented)
        settled = {k: [s for r in segmented for s in r.settling_steps[k] if s is not None] for k in keys}
        out["segments"] = n_seg
        out["settled_segments"] = {k: len(settled[k]) for k in keys}
        out["settle_rate"] = {k: len(settled[k]) / n_seg for k in keys}
        out["mean_settling_steps"] = {k: (float(np.mean(v)) if v else None) for k, v in settled.items()}
        out["settle_steps_required"] = SETTLE_STEPS
    return out
