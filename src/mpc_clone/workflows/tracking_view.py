"""What `mpc-clone evaluate --task` shows of a moving task: the tracking table and the figure.

The numbers come from the summary's ``tracking`` block (core/evaluation/tracking.py); the figure
from the recorded trajectories of the first episodes (``EpisodeResult.ee_pos`` and
``reference_positions``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

TABLE_TOLERANCES = ("0.005", "0.01", "0.02", "0.05")


def _cm(v: float | None) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{100 * v:.2f}"


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.1f}"


def render_tracking(console: Console, policy: dict[str, Any], expert: dict[str, Any] | None) -> None:
    """The tracking metrics of the controller (and of the expert on the same episodes, if it is another)."""
    track = policy.get("tracking")
    if not track:
        return
    tols = [t for t in TABLE_TOLERANCES if t in track["time_within"]]
    segmented = "settle_rate" in track
    table = Table(
        title=f"tracking: task {escape(str(policy.get('task', {}).get('kind')))}, after the transient of"
        f" {track['transient_steps']} steps",
        caption="RMSE and maximum end-effector error to the reference point of each step after the transient"
        " (mean over episodes; worst episode's maximum), time within ε (fraction of those steps), torque-limit"
        " hits (steps with clamped actuators)"
        + (
            f"; settled at ε: the fraction of held segments with {track.get('settle_steps_required')} consecutive"
            " steps inside ε, and the mean steps from the segment's start to the first such run"
            if segmented
            else ""
        )
        + ". Cost ratio: the episode's cost on the expert's own objective along the reference over the expert's,"
        " median.",
    )
    table.add_column("controller", no_wrap=True)
    for col in ("RMSE cm", "p95 RMSE cm", "max err cm", "worst cm"):
        table.add_column(col, justify="right", no_wrap=True)
    table.add_column("within " + " / ".join(f"{float(t) * 100:g}" for t in tols) + " cm %", justify="right")
    table.add_column("torque-limit steps", justify="right", no_wrap=True)
    if segmented:
        table.add_column("settled " + " / ".join(f"{float(t) * 100:g}" for t in tols) + " cm %", justify="right")
        table.add_column("settling steps " + " / ".join(f"{float(t) * 100:g}" for t in tols), justify="right")
    table.add_column("cost ratio", justify="right", no_wrap=True)

    def row(label: str, s: dict[str, Any]) -> None:
        t = s.get("tracking") or {}
        if not t:
            return
        ratio = s.get("cost_ratio")
        cells = [
            _cm(t["rmse_m"]["mean"]),
            _cm(t["rmse_m"]["p95"]),
            _cm(t["max_error_m"]["mean"]),
            _cm(t["max_error_m"]["max"]),
            " / ".join(_pct(t["time_within"].get(k)) for k in tols),
            f"{t['torque_limit_steps']} ({100 * t['torque_limit_step_fraction']:.2f} %)",
        ]
        if segmented:
            settle = t.get("settle_rate") or {}
            steps = t.get("mean_settling_steps") or {}
            cells.append(" / ".join(_pct(settle.get(k)) for k in tols))
            cells.append(" / ".join("—" if steps.get(k) is None else f"{steps[k]:.1f}" for k in tols))
        cells.append(f"{ratio['median']:.3f}" if ratio else "—")
        table.add_row(label, *cells)

    row(f"[bold]{escape(str(policy['controller']))}[/bold]", policy)
    if expert is not None and policy["controller"] != "expert":
        row("expert (same episodes)", expert)
    console.print(table)


def tracking_figure(episodes: list[Any], path: str | Path, tolerances: tuple[float, ...] = (0.01, 0.02)) -> Path:
    """A PNG of the first episodes: reference and end-effector path in 3-D (top), error over time (bottom).

    Args:
        episodes: :class:`~mpc_clone.core.evaluation.EpisodeResult` with recorded trajectories
            (``ee_pos``; ``reference_positions`` for a moving task, else the fixed target).
        path: the PNG to write.
        tolerances: tolerance lines drawn on the error plots, m.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(episodes)
    fig = plt.figure(figsize=(4.2 * k, 7.5))
    for i, e in enumerate(episodes):
        ee = np.asarray(e.ee_pos, dtype=float)
        ref = (
            np.asarray(e.reference_positions, dtype=float)
            if e.reference_positions is not None
            else np.tile(np.asarray(e.target, dtype=float), (len(ee), 1))
        )
        ax = fig.add_subplot(2, k, i + 1, projection="3d")
        if e.segment_starts:  # held targets (jump/waypoints): the points, numbered, not a path between them
            held = ref[e.segment_starts]
            ax.scatter(*held.T, color="tab:gray", s=30, marker="x", label="reference (held targets)")
            for k, p in enumerate(held):
                ax.text(*p, f" {k + 1}", fontsize=7, color="tab:gray")
        else:
            ax.plot(*ref.T, color="tab:gray", lw=2, label="reference")
        ax.plot(*ee.T, color="tab:blue", lw=1, label="end effector")
        ax.scatter(*ee[0], color="tab:blue", s=12)
        finite = np.concatenate([ref, ee[np.all(np.isfinite(ee), axis=1)]])
        ax.set_box_aspect(np.maximum(np.ptp(finite, axis=0), 1e-3))  # metres look like metres on every axis
        ax.set_title(f"episode {e.index}", fontsize=9)
        ax.set_xlabel("x m", fontsize=7)
        ax.set_ylabel("y m", fontsize=7)
        ax.set_zlabel("z m", fontsize=7)
        ax.tick_params(labelsize=6)
        if i == 0:
            ax.legend(fontsize=7, loc="upper left")
        ax2 = fig.add_subplot(2, k, k + i + 1)
        err = np.asarray(e.errors, dtype=float)
        ax2.semilogy(np.arange(len(err)), np.maximum(err, 1e-5), color="tab:blue", lw=1)
        start = e.transient_steps or 0
        if start:
            ax2.axvspan(0, start, color="tab:gray", alpha=0.15, label=f"transient ({start} steps)")
        for s in e.segment_starts or ():
            if s:
                ax2.axvline(s, color="tab:red", lw=0.8, ls=":")
        for tol in tolerances:
            ax2.axhline(tol, color="k", lw=0.6, ls="--")
            ax2.text(len(err) - 1, tol, f"{tol * 100:g} cm", fontsize=6, ha="right", va="bottom")
        rmse = e.tracking_rmse_m
        ax2.set_title(f"RMSE {100 * rmse:.2f} cm" if rmse is not None and np.isfinite(rmse) else "error", fontsize=9)
        ax2.set_xlabel("control step", fontsize=8)
        ax2.set_ylabel("end-effector error m", fontsize=8)
        ax2.tick_params(labelsize=7)
        if start and i == 0:
            ax2.legend(fontsize=7)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
