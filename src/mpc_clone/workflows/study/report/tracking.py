"""Tracking (``mpc-clone study --task``): every config's clone beside its expert on the same moving
references: RMSE and maximum error after the transient, their ratios to the expert's, time within
tolerance, torque-limit steps, the cost ratio and, on held tasks, the settle rate."""

from __future__ import annotations

import math
from typing import Any

from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import NAMES, num, pct, rate, table
from mpc_clone.workflows.study.report.stats import Rate, metric_stat
from mpc_clone.workflows.study.settings import Budget

SETTLE = "0.01"  # the settle rate's tolerance (issue 19's bar: success at 1 cm after each settle)
WITHIN = ("0.005", "0.01")
HEADER = [
    "controller",
    "runs",
    "RMSE mm",
    "RMSE / expert",
    "max error mm",
    "max / expert",
    *(f"time within {float(t) * 100:g} cm %" for t in WITHIN),
    "torque-limit steps",
    "cost ratio (median)",
]
SETTLE_HEADER = ["settled at 1 cm %", "settle / expert"]


def _mm(x: float) -> str:
    return num(1000 * x, 3)


def _spread(values: list[float], digits: int = 3) -> str:
    """The lowest–highest of per-run values (``1.03–1.06``; the one value of one run)."""
    v = [x for x in values if math.isfinite(x)]
    if not v:
        return "—"
    lo, hi = num(min(v), digits), num(max(v), digits)
    return lo if lo == hi else f"{lo}–{hi}"


def _ratio(mean: float, per_run: list[float], expert: float) -> str:
    """The mean's ratio to the expert's and, over several runs, the lowest-highest run's."""
    if not (math.isfinite(expert) and expert > 0):
        return "—"
    text = num(mean / expert, 3)
    return text + (f" ({_spread([v / expert for v in per_run])})" if len(per_run) > 1 else "")


def settle(recs: list[Record]) -> Rate:
    """The settle rate at :data:`SETTLE`, pooled over the runs' held segments (``eval/segments``)."""
    runs = [(r.get(f"eval/settle{SETTLE}"), r.get("eval/segments")) for r in recs]
    runs = [(v, n) for v, n in runs if math.isfinite(v)]
    per_run = tuple(v for v, _ in runs)
    if not runs or any(not math.isfinite(n) or n < 1 for _, n in runs):
        return Rate(per_run)
    return Rate(per_run, sum(round(v * n) for v, n in runs), sum(int(n) for _, n in runs))


def expert_settle(expert: dict[str, Any]) -> Rate:
    """The expert's settle rate at :data:`SETTLE`, counted on its held segments."""
    track = expert.get("tracking") or {}
    if "segments" not in track:
        return Rate()
    value, n = float(track["settle_rate"][SETTLE]), int(track["segments"])
    return Rate((value,), round(value * n), n)


def bars(recs: list[Record], expert: dict[str, Any] | None, configs: tuple[str, ...]) -> list[tuple]:
    """The figure's bars: ``(label, RMSE mm, its std, max error mm, its std)``, the expert first."""
    e = (expert or {}).get("tracking") or {}
    out = []
    if e:
        out.append(("expert", 1000 * e["rmse_m"]["mean"], 0.0, 1000 * e["max_error_m"]["mean"], 0.0))
    for model in configs:
        rs = select(recs, "track", model)
        if rs:
            rmse, mx = metric_stat(rs, "eval/tracking_rmse_m"), metric_stat(rs, "eval/tracking_max_error_m")
            out.append((NAMES.get(model, model), 1000 * rmse.mean, 1000 * rmse.std, 1000 * mx.mean, 1000 * mx.std))
    return out


def markdown(recs: list[Record], expert: dict[str, Any] | None, b: Budget, task: str, configs: tuple[str, ...]) -> str:
    """``expert``: the expert's summary on the tracking episodes."""
    track_recs = select(recs, "track")
    if not track_recs and not expert:
        return ""
    e = (expert or {}).get("tracking") or {}
    e_rmse = (e.get("rmse_m") or {}).get("mean", math.nan)
    e_max = (e.get("max_error_m") or {}).get("mean", math.nan)
    held = "segments" in e
    header = HEADER + (SETTLE_HEADER if held else [])
    table_rows = []
    if e:
        row = ["MPC expert (the labeller)", "—", _mm(e_rmse), "1", _mm(e_max), "1"]
        row += [pct(e["time_within"].get(t)) for t in WITHIN]
        row += [str(e["torque_limit_steps"]), "1"]
        if held:
            row += [rate(expert_settle(expert)), "1"]
        table_rows.append(row)
    for model in configs:
        rs = sorted(select(track_recs, "track", model), key=lambda r: r.seed)
        if not rs:
            continue
        rmse, mx = metric_stat(rs, "eval/tracking_rmse_m"), metric_stat(rs, "eval/tracking_max_error_m")
        row = [
            NAMES.get(model, model),
            str(len(rs)),
            rmse.fmt("std", scale=1000),
            _ratio(rmse.mean, [r.get("eval/tracking_rmse_m") for r in rs], e_rmse),
            mx.fmt("std", scale=1000),
            _ratio(mx.mean, [r.get("eval/tracking_max_error_m") for r in rs], e_max),
            *(pct(metric_stat(rs, f"eval/time_within{t}").mean) for t in WITHIN),
            _spread([r.get("eval/torque_limit_steps") for r in rs], 6),
            num(metric_stat(rs, "eval/cost_ratio_median").mean, 4),
        ]
        if held:
            clone, ref = settle(rs), expert_settle(expert)
            row += [rate(clone), num(clone.value / ref.value, 3) if ref.value else "—"]
        table_rows.append(row)
    transient = e.get("transient_steps", "—")
    return "\n".join(
        [
            f"## Tracking: {task}",
            "",
            f"Data: {b.track_episodes} episodes of the task's references (seed 0, random starts, 150 steps), the"
            ' tracking expert (the linear MPC with the exact hold and 10× position weights, README "Moving'
            ' references") with DART σ = 1. Input `joint_track`: the state, the joint reference now and its preview.'
            f" Recipe: configs/base.yaml with batch 512 (GRU: 16 episodes) and lr 0.003, {b.track_epochs} epochs"
            f" (GRU {b.gru_epochs}), the checkpoint by closed-loop final error on {min(50, b.eval_small)} episodes of"
            f" the validation seed. Every policy and the expert run the same {b.eval_track} episodes of the report"
            f" seed 0. RMSE and maximum error of the end effector from the reference after the first {transient}"
            " steps (the lead-in), averaged over episodes; a config's value is the mean ± the standard deviation over"
            " its runs, its ratio that mean over the expert's, in brackets the lowest–highest run. Time within ε:"
            " the fraction of those steps within ε of the reference. Torque-limit steps: per run (the expert's on the"
            " same episodes). Cost ratio: the closed-loop cost on the MPC's own objective along the reference over"
            " the expert's, median over episodes, mean over runs."
            + (
                " Settled at 1 cm: held segments where the end effector ends inside 1 cm for the last steps,"
                " pooled over runs, in brackets the two-sided 95 % Wilson interval."
                if held
                else ""
            ),
            "",
            table(header, table_rows),
            "",
            "![tracking](figures/tracking.png)",
        ]
    )
