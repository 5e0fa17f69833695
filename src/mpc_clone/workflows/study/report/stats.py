"""Statistics over the runs of a config.

* offline metrics (MSE, MAE: not rates): :class:`Stat`, the mean over runs with the sample standard
  deviation and the 95 % Student-t half-width;
* closed-loop rates: :class:`Rate`, the successes over the episodes pooled across the runs, with
  the two-sided 95 % Wilson score interval on that pooled count (always inside [0, 1]), and the
  per-run rates for the spread between runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_clone.core.evaluation.results import wilson_lower
from mpc_clone.workflows.study.collect import Record

Z_95_TWO_SIDED = 1.959963984540054  # the normal quantile of a two-sided 95 % interval
TOLERANCES = ("0.005", "0.01", "0.02", "0.03", "0.05")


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


def wilson(successes: int, n: int, z: float = Z_95_TWO_SIDED) -> tuple[float, float]:
    """The two-sided Wilson score interval of ``successes`` out of ``n`` (95 % by default); the
    evaluator's one-sided bound with the two-sided quantile, the upper end by symmetry."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson: need 0 <= successes <= n and n > 0, got {successes} of {n}")
    p = successes / n  # the clamps only absorb rounding at 0 and n
    return min(p, wilson_lower(successes, n, z)), max(p, min(1.0, 1.0 - wilson_lower(n - successes, n, z)))


@dataclass(frozen=True)
class Rate:
    """A closed-loop rate of one config: the per-run rates and, when every run's episode count is
    known, the successes and episodes pooled over the runs."""

    per_run: tuple[float, ...] = ()
    successes: int | None = None
    episodes: int | None = None

    @property
    def runs(self) -> int:
        return len(self.per_run)

    @property
    def value(self) -> float:
        """The pooled rate (the mean of the runs' rates when the counts are unknown; NaN: no runs)."""
        if self.episodes:
            return self.successes / self.episodes
        return float(np.mean(self.per_run)) if self.per_run else math.nan

    def interval(self) -> tuple[float, float] | None:
        """The two-sided 95 % Wilson interval on the pooled count (None when it is unknown)."""
        return wilson(self.successes, self.episodes) if self.episodes else None

    def spread(self) -> tuple[float, float] | None:
        """The lowest and highest per-run rate."""
        return (min(self.per_run), max(self.per_run)) if self.per_run else None


def pooled(recs: list[Record], name: str) -> Rate:
    """The rate metric ``name`` of the runs ``recs``, pooled over their episodes (runs without the
    metric are left out; a run's successes are its rate times its episodes)."""
    runs = [(r.get(name), r.episodes) for r in recs if math.isfinite(r.get(name))]
    per_run = tuple(v for v, _ in runs)
    if not runs or any(not n or n < 1 for _, n in runs):
        return Rate(per_run)
    return Rate(per_run, sum(round(v * n) for v, n in runs), sum(n for _, n in runs))


def summary_rate(summary: dict[str, Any] | None, key: str, tol: str) -> Rate:
    """A rate of one evaluation summary (``success_rate``, ``first_passage_rate``,
    ``paper_success_rate``) at ``tol``, counted on its ``episodes``."""
    value = ((summary or {}).get(key) or {}).get(tol)
    if value is None or not math.isfinite(value):
        return Rate()
    n = int(summary.get("episodes") or 0)
    return Rate((float(value),), round(value * n), n) if n > 0 else Rate((float(value),))


def episodes_per_run(recs: list[Record]) -> str:
    """The runs' closed-loop episodes: one number, ``lo–hi`` when they differ, "—" when unknown."""
    counts = {r.episodes for r in recs}
    if not counts or None in counts:
        return "—"
    return str(min(counts)) if len(counts) == 1 else f"{min(counts)}–{max(counts)}"


def summary_of(recs: list[Record]) -> dict[str, Any]:
    """Closed-loop figures of a set of runs: success / first passage / paper definition per tier
    (:class:`Rate`), the mean final error and the median cost ratio (:class:`Stat`)."""
    out: dict[str, Any] = {}
    for tol in TOLERANCES:
        out[f"success{tol}"] = pooled(recs, f"eval/success{tol}")
        out[f"first{tol}"] = pooled(recs, f"eval/first_passage{tol}")
        out[f"paper{tol}"] = pooled(recs, f"eval/paper_success{tol}")
    out["final"] = metric_stat(recs, "eval/mean_final_error_m")
    out["cost"] = metric_stat(recs, "eval/cost_ratio_median")
    return out
