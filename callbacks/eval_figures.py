"""Figures of a closed-loop evaluation.

Built as ``matplotlib.figure.Figure`` objects, not through pyplot: no backend is chosen and no
display is needed (saving renders with Agg), and nothing global changes when this is imported.
"""

from __future__ import annotations

from typing import Any

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from mpc_clone import paper
from mpc_clone.core.evaluation import EvalResult


def _log_if_positive(ax: Any, axis: str) -> None:
    """Log scale when the plotted data has a positive finite value (a failed episode's error is inf)."""
    data = [line.get_xdata() if axis == "x" else line.get_ydata() for line in ax.get_lines()]
    values = np.concatenate([np.asarray(d, dtype=float) for d in data]) if data else np.array([])
    if np.any(np.isfinite(values) & (values > 0)):
        (ax.set_xscale if axis == "x" else ax.set_yscale)("log")


def _figure() -> tuple[Figure, Any]:
    fig = Figure(figsize=(6, 3.5))
    return fig, fig.subplots()


def success_figure(policy: dict[str, Any], expert: dict[str, Any]) -> Figure:
    """Success rate by tolerance: this policy, the expert, and the paper's numbers."""
    tols = list(policy["success_rate"])
    x = np.arange(len(tols))
    fig, ax = _figure()
    rows = [
        (policy["controller"], [policy["success_rate"][t] for t in tols]),
        ("expert (same targets)", [expert["success_rate"].get(t, np.nan) for t in tols]),
        ("paper MLP_Deep", [paper.MLP_DEEP.success.get(t, np.nan) for t in tols]),
        ("paper expert", [paper.EXPERT.success.get(t, np.nan) for t in tols]),
    ]
    width = 0.8 / len(rows)
    for i, (label, vals) in enumerate(rows):
        ax.bar(x + (i - 1.5) * width, np.array(vals) * 100, width, label=label)
    ax.set_xticks(x, [f"{float(t) * 100:.0f} cm" for t in tols])
    ax.set_ylabel("success (final error) %")
    ax.set_ylim(0, 130)
    ax.legend(fontsize=7, loc="upper center", ncol=2)
    ax.set_title(f"closed-loop success, {policy['episodes']} episodes, {policy['protocol']} protocol")
    fig.tight_layout()
    return fig


def error_cdf_figure(policy: EvalResult, expert_finals: list[float]) -> Figure:
    fig, ax = _figure()
    for label, finals in (
        (policy.summary["controller"], [e.final_error for e in policy.episodes]),
        ("expert", expert_finals),
    ):
        v = np.sort(np.asarray(finals, dtype=float)) * 100
        ax.step(v, np.arange(1, len(v) + 1) / max(len(v), 1), where="post", label=label)
    _log_if_positive(ax, "x")
    ax.set_xlabel("final end-effector error (cm)")
    ax.set_ylabel("fraction of episodes")
    for tol in policy.summary["success_rate"]:
        ax.axvline(float(tol) * 100, color="grey", lw=0.5, ls=":")
    ax.legend()
    ax.set_title("final-error CDF")
    fig.tight_layout()
    return fig


def latency_figure(policy: dict[str, Any], expert: dict[str, Any]) -> Figure:
    fig, ax = _figure()
    names = [policy["controller"], "expert"]
    stats = [policy.get("latency_us") or {}, expert.get("latency_us") or {}]
    keys = ["p50", "p95", "p99", "mean"]
    x = np.arange(len(keys))
    for i, (name, st) in enumerate(zip(names, stats, strict=True)):
        ax.bar(x + (i - 0.5) * 0.4, [st.get(k, np.nan) for k in keys], 0.4, label=name)
    ax.set_xticks(x, keys)
    ax.set_yscale("log")
    ax.set_ylabel("decision latency (µs, batch 1, 1 thread)")
    ax.legend()
    ax.set_title("latency per control step")
    fig.tight_layout()
    return fig


def error_over_time_figure(policy: EvalResult, expert_episodes: list[dict], count: int = 5) -> Figure:
    fig, ax = _figure()
    colors = mpl.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, ep in enumerate(policy.episodes[:count]):
        c = colors[i % len(colors)]
        ax.plot(np.asarray(ep.errors) * 100, color=c, label=f"episode {ep.index}")
        if i < len(expert_episodes):
            ax.plot(np.asarray(expert_episodes[i]["errors"]) * 100, color=c, ls="--", lw=0.8)
    _log_if_positive(ax, "y")
    ax.set_xlabel("control step")
    ax.set_ylabel("end-effector error (cm)")
    ax.set_title("error over time (solid: policy, dashed: expert)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def evaluation_figures(policy: EvalResult, expert: dict[str, Any]) -> dict[str, Figure]:
    """All four figures, keyed by artifact file name."""
    expert_eps = expert.get("per_episode", [])
    figures = {
        "success_by_tolerance.png": success_figure(policy.summary, expert),
        "final_error_cdf.png": error_cdf_figure(policy, [e["final_error"] for e in expert_eps]),
        "error_over_time.png": error_over_time_figure(policy, expert_eps),
    }
    if policy.summary.get("latency_us"):  # not measured when latency_decisions = 0
        figures["latency.png"] = latency_figure(policy.summary, expert)
    return figures
