"""The report's figures (PNG, matplotlib's Agg backend): Figs. 5, 6, 7, 8, 9 and label efficiency."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def bars(path: Path, labels: list[str], means, errs, title: str, ylabel: str, paper: dict[int, float] | None = None,
         log: bool = False) -> Path:  # fmt: skip
    """Fig. 7 (and Fig. 6's per-model bars): mean ± std per config, the paper's value as a marker."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(labels)), 4))
    x = np.arange(len(labels))
    ax.bar(x, means, yerr=errs, capsize=3, color="tab:blue", label="ours (mean ± std over runs)")
    for i, v in (paper or {}).items():
        ax.scatter([i], [v], marker="D", color="tab:red", zorder=3, label="paper" if i == min(paper) else None)
    ax.set_xticks(x, labels, rotation=35, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if log:
        ax.set_yscale("log")
    ax.legend()
    return _save(fig, path)


def grouped_success(
    path: Path, rows: list[tuple[str, list[float], list[tuple[float, float] | None]]], tiers: list[str], title: str
) -> Path:
    """Fig. 8: success per tier, one group of bars per model: ``(label, rates, (low, high) or None
    per tier)``, the interval drawn as an asymmetric error bar."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(7, 0.9 * len(rows)), 4.2))
    width = 0.8 / max(1, len(tiers))
    x = np.arange(len(rows))
    for j, tier in enumerate(tiers):
        values = np.array([100 * r[1][j] for r in rows], dtype=float)
        ci = [r[2][j] or (r[1][j], r[1][j]) for r in rows]
        below = np.clip(values - [100 * c[0] for c in ci], 0, None)
        above = np.clip([100 * c[1] for c in ci] - values, 0, None)
        ax.bar(x + (j - (len(tiers) - 1) / 2) * width, values, width, yerr=[below, above], capsize=2, label=tier)
    ax.set_xticks(x, [r[0] for r in rows], rotation=30, ha="right")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 105)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def scale(path: Path, curves: dict[str, tuple[list[int], list[float], list[float]]]) -> Path:
    """Fig. 5: test MSE against training samples (mean ± std over runs)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, (xs, ms, ss) in curves.items():
        ax.errorbar(xs, ms, yerr=ss, marker="o", capsize=3, label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training samples")
    ax.set_ylabel("test MSE (N·m)²")
    ax.set_title("Fig. 5: test MSE vs training samples")
    ax.legend()
    return _save(fig, path)


def latency(path: Path, rows: dict[str, dict[str, Any]]) -> Path:
    """Fig. 9: per-decision latency distributions (log scale)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4))
    names = list(rows)
    data = [np.maximum(np.array(rows[n]["samples_us"]), 1e-1) for n in names]
    ax.violinplot([np.log10(d) for d in data], showmedians=True)
    ax.set_xticks(np.arange(1, len(names) + 1), names, rotation=20)
    ticks = [1, 10, 100, 1000, 10000]
    ax.set_yticks(np.log10(ticks), [f"{t} µs" for t in ticks])
    ax.set_ylabel("time per decision")
    ax.set_title("Fig. 9: decision latency, batch 1, one thread, same states")
    return _save(fig, path)


def label_efficiency(path: Path, series: dict[str, list[tuple[float, float, float]]], expert: dict[str, float]) -> Path:
    """Success at 1 and 2 cm against expert labels: ``series[name] = [(labels, s1cm, s2cm), ...]``."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, j, tol in ((axes[0], 1, "1 cm"), (axes[1], 2, "2 cm")):
        for name, pts in series.items():
            pts = sorted(pts)
            ax.plot([p[0] for p in pts], [100 * p[j] for p in pts], marker="o", label=name)
        if tol in expert:
            ax.axhline(100 * expert[tol], color="k", ls="--", lw=1, label="expert")
        ax.set_xscale("log")
        ax.set_xlabel("expert labels (training samples + DAgger labels)")
        ax.set_title(f"success at {tol} (final error)")
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("success %")
    axes[1].legend(fontsize=8)
    fig.suptitle("Label efficiency: BC vs DART vs DAgger vs the composed Cartesian-goal policy")
    return _save(fig, path)


def tracking(path: Path, rows: list[tuple[str, float, float, float, float]], title: str) -> Path:
    """The tracking study: RMSE and maximum error (mm) per controller, ``(label, rmse, std, max,
    std)``, mean ± std over runs."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)), 4))
    x = np.arange(len(rows))
    for j, (name, col) in enumerate((("RMSE", 1), ("max error", 3))):
        ax.bar(x + (j - 0.5) * 0.38, [r[col] for r in rows], 0.38, yerr=[r[col + 1] for r in rows], capsize=3,
               label=name)  # fmt: skip
    ax.set_xticks(x, [r[0] for r in rows], rotation=20, ha="right")
    ax.set_ylabel("end-effector error after the transient, mm")
    ax.set_title(title)
    ax.legend()
    return _save(fig, path)
