"""Markdown formatting of the report's numbers and tables (no statistics, no selection)."""

from __future__ import annotations

import math

# the Table III configs as the paper names them
NAMES = {
    "mlp_small": "MLP_Small",
    "mlp_medium": "MLP_Medium",
    "mlp_deep": "MLP_Deep",
    "mlp_deep_scaled": "MLP_Deep_Scaled",
    "win5_mlp_small": "Win5_MLP_Small",
    "win5_mlp_medium": "Win5_MLP_Medium",
    "win5_mlp_deep": "Win5_MLP_Deep",
    "win5_mlp_deep_scaled": "Win5_MLP_Deep_Scaled",
    "gru_shallow": "GRU_Shallow",
    "gru_medium": "GRU_Medium",
    "gru_deep": "GRU_Deep",
    "gru_wide": "GRU_Wide",
}


def pct(x: float | None) -> str:
    """A fraction as a percentage with one decimal ("—" when missing)."""
    return "—" if x is None or not math.isfinite(x) else f"{100 * x:.1f}"


def paper_pct(x: float) -> str:
    """A paper's rate as a percentage at the precision the paper states it (0.1234 -> 12.34)."""
    return f"{100 * x:g}"


def num(x: float | None, digits: int = 3) -> str:
    """A number with ``digits`` significant digits ("—" when missing)."""
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}g}"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def ratio_note(ours: float, theirs: float) -> str:
    """``2×`` or ``1/1.3``: ours over theirs ("" when either is missing)."""
    if not (math.isfinite(ours) and theirs and math.isfinite(theirs)) or ours <= 0:
        return ""
    r = ours / theirs
    return f"{r:.2g}×" if r >= 1 else f"1/{1 / r:.2g}"


def rate(r) -> str:
    """A :class:`~.stats.Rate` as ``31.1 [27.2, 35.3]``: the pooled rate in %, in brackets its
    two-sided 95 % Wilson interval (left out when the episode counts are unknown)."""
    if not r.runs or not math.isfinite(r.value):
        return "—"
    ci = r.interval()
    return f"{100 * r.value:.1f}" + (f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else "")


def run_range(r) -> str:
    """The lowest–highest per-run rate of a :class:`~.stats.Rate` in % (the one run's rate alone)."""
    spread = r.spread()
    if spread is None:
        return "—"
    lo, hi = spread
    return f"{100 * lo:.1f}" if r.runs == 1 else f"{100 * lo:.1f}–{100 * hi:.1f}"
