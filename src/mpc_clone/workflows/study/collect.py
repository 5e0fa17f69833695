"""The study's results, read back from MLflow (the same numbers the UI shows), and statistics."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_clone import tracking as tr


@dataclass
class Record:
    key: str
    group: str
    model: str
    variant: str
    seed: int
    run_id: str
    metrics: dict[str, float] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)

    def get(self, name: str, default: float = math.nan) -> float:
        return float(self.metrics.get(name, default))


def records(uri: str, experiment: str, parent: str) -> list[Record]:
    """Every finished trial of the study (``study_done``), one record per key."""
    out: dict[str, Record] = {}
    for run in tr.children(uri, experiment, parent):
        tags = run.data.tags
        key = tags.get(tr.KEY)
        if not key or tags.get(tr.DONE) != "1":
            continue
        parts = key.split("/")
        group, model, variant = (parts + ["", "", ""])[:3]
        seed = int(parts[-1][1:]) if parts[-1].startswith("s") and parts[-1][1:].isdigit() else 0
        out.setdefault(key, Record(key, group, model, variant, seed, run.info.run_id, dict(run.data.metrics), tags))
    return list(out.values())


def select(recs: list[Record], group: str, model: str | None = None, variant: str | None = None) -> list[Record]:
    return [
        r
        for r in recs
        if r.group == group and (model is None or r.model == model) and (variant is None or r.variant == variant)
    ]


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
