"""Statistics over the runs of a config: mean, spread and intervals of the report's numbers."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_clone.workflows.study.collect import Record


@dataclass
class Stat:
    mean: float
    std: float
    ci95: float
    n: int

    def fmt(self, spread: str = "ci", digits: int = 3, scale: float = 1.0) -> str:
        if self.n == 0 or not math.isfinite(self.mean):
            return "—"
        m = self.mean * scale
        s = (self.ci95 if spread == "ci" else self.std) * scale
        if self.n < 2:
            return f"{m:.{digits}g}"
        return f"{m:.{digits}g} ± {s:.{max(1, digits - 1)}g}"

    def pct(self, spread: str = "ci") -> str:
        if self.n == 0 or not math.isfinite(self.mean):
            return "—"
        if self.n < 2:
            return f"{100 * self.mean:.1f}"
        s = self.ci95 if spread == "ci" else self.std
        return f"{100 * self.mean:.1f} ± {100 * s:.1f}"


def stat(values: list[float]) -> Stat:
    """Mean, sample standard deviation and the 95 % confidence half-width (Student t) over runs."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return Stat(math.nan, math.nan, math.nan, 0)
    if len(v) == 1:
        return Stat(float(v[0]), 0.0, 0.0, 1)
    from scipy.stats import t

    sd = float(v.std(ddof=1))
    return Stat(float(v.mean()), sd, float(t.ppf(0.975, len(v) - 1) * sd / math.sqrt(len(v))), len(v))


def metric_stat(recs: list[Record], name: str) -> Stat:
    return stat([r.get(name) for r in recs])


def summary_of(recs: list[Record]) -> dict[str, Any]:
    """Closed-loop figures of a set of runs: success / first passage / paper definition per tier."""
    out: dict[str, Any] = {}
    for tol in ("0.005", "0.01", "0.02", "0.03", "0.05"):
        out[f"success{tol}"] = metric_stat(recs, f"eval/success{tol}")
        out[f"first{tol}"] = metric_stat(recs, f"eval/first_passage{tol}")
        out[f"paper{tol}"] = metric_stat(recs, f"eval/paper_success{tol}")
    out["final"] = metric_stat(recs, "eval/mean_final_error_m")
    out["cost"] = metric_stat(recs, "eval/cost_ratio_median")
    return out
