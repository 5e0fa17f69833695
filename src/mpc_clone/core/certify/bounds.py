"""The statistics of a certificate: how many episodes, the failure-rate bound, the action-error bound.

All three are exact, distribution-free statements about i.i.d. samples (independent episodes):

* :func:`episodes_needed`: the smallest ``N`` with ``(1 - eps)^N <= delta``. If the true failure
  rate were above ``eps``, ``N`` independent episodes would all succeed with probability below
  ``delta``: 0 failures in ``N`` certify ``P(fail) <= eps`` at confidence ``1 - delta`` (4,603
  episodes for eps = 0.1 %, delta = 1 %).
* :func:`clopper_pearson_upper`: the exact one-sided Clopper-Pearson upper confidence bound of a
  binomial rate, ``k`` failures out of ``n`` (for ``k = 0`` it is ``1 - delta^(1/n)``, the bound
  :func:`episodes_needed` inverts). :func:`clopper_pearson_interval` is the two-sided interval.
* :func:`quantile_bound`: an order statistic ``eta`` of ``n`` i.i.d. values with
  ``P(P(X > eta) > eps) <= delta``: ``eta`` is the ``(r + 1)``-th largest value, ``r`` the largest
  count with ``P(Binomial(n, eps) <= r) <= delta`` (the values above the true ``1 - eps`` quantile
  are binomial; ties only make the statement conservative).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpc_clone.core.errors import InputError


def check_rate(value: float, flag: str) -> float:
    """``value`` strictly inside (0, 1), or one :class:`InputError` naming ``flag``."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 < value < 1.0):
        raise InputError(f"{flag} must be strictly between 0 and 1, got {value}")
    return float(value)


def episodes_needed(eps: float, delta: float) -> int:
    """The smallest ``N`` with ``(1 - eps)^N <= delta``: ``ceil(ln delta / ln(1 - eps))``."""
    eps, delta = check_rate(eps, "the failure rate"), check_rate(delta, "delta (1 - confidence)")
    n = max(1, math.ceil(math.log(delta) / math.log1p(-eps)))
    while n > 1 and (1.0 - eps) ** (n - 1) <= delta:  # rounding of the logs: the smallest one
        n -= 1
    while (1.0 - eps) ** n > delta:
        n += 1
    return n


def clopper_pearson_upper(k: int, n: int, delta: float) -> float:
    """Exact one-sided upper bound, at confidence ``1 - delta``, of a rate with ``k`` events in ``n``
    trials: the ``p`` with ``P(Binomial(n, p) <= k) = delta`` (1 when ``k = n``)."""
    _check_counts(k, n)
    if k >= n:
        return 1.0
    if k == 0:
        return -math.expm1(math.log(delta) / n)  # 1 - delta^(1/n), without cancellation
    from scipy.stats import beta

    return float(beta.ppf(1.0 - delta, k + 1, n - k))


def clopper_pearson_lower(k: int, n: int, delta: float) -> float:
    """Exact one-sided lower bound at confidence ``1 - delta`` (0 when ``k = 0``)."""
    _check_counts(k, n)
    if k == 0:
        return 0.0
    if k == n:
        return math.exp(math.log(delta) / n)
    from scipy.stats import beta

    return float(beta.ppf(delta, k, n - k + 1))


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The exact two-sided Clopper-Pearson interval at ``confidence`` (each tail ``(1 - c) / 2``)."""
    tail = (1.0 - check_rate(confidence, "confidence")) / 2.0
    return clopper_pearson_lower(k, n, tail), clopper_pearson_upper(k, n, tail)


def _check_counts(k: int, n: int) -> None:
    if not (n >= 1 and 0 <= k <= n):
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")


def binomial_cdf(r: int, n: int, p: float) -> float:
    """``P(Binomial(n, p) <= r)``."""
    from scipy.stats import binom

    return float(binom.cdf(r, n, p))


def allowed_exceedances(n: int, eps: float, delta: float) -> int | None:
    """The largest ``r`` with ``P(Binomial(n, eps) <= r) <= delta``; None when even ``r = 0`` is not
    (fewer than :func:`episodes_needed` samples: no order statistic bounds the quantile)."""
    if (1.0 - eps) ** n > delta:
        return None
    from scipy.stats import binom

    r = int(binom.ppf(delta, n, eps))  # smallest r with cdf >= delta: step back while cdf(r) > delta
    while r >= 0 and binom.cdf(r, n, eps) > delta:
        r -= 1
    return max(r, 0)


@dataclass(frozen=True)
class QuantileBound:
    """``eta`` with ``P(value > eta) <= eps`` at confidence ``1 - delta`` from ``n`` i.i.d. values:
    the ``(exceedances + 1)``-th largest (``eta`` None when ``n`` is too small for any)."""

    eta: float | None
    n: int
    exceedances: int | None  # values above eta allowed by the binomial tail (r)
    empirical: float | None  # the plain empirical (1 - eps) quantile, for comparison

    def to_dict(self) -> dict[str, float | int | None]:
        return {"eta": self.eta, "n": self.n, "exceedances": self.exceedances, "empirical_quantile": self.empirical}


def quantile_bound(values: Sequence[float] | np.ndarray, eps: float, delta: float) -> QuantileBound:
    """The order-statistic bound of :mod:`this module <mpc_clone.core.certify.bounds>` on ``values``
    (non-finite values count as +inf: an error that cannot be bounded)."""
    v = np.asarray(values, dtype=float).ravel()
    v = np.where(np.isfinite(v), v, np.inf)
    n = len(v)
    if n == 0:
        return QuantileBound(None, 0, None, None)
    ordered = np.sort(v)[::-1]  # largest first
    r = allowed_exceedances(n, eps, delta)
    eta = float(ordered[r]) if r is not None else None
    empirical = float(np.quantile(v, 1.0 - eps, method="higher")) if np.all(np.isfinite(v)) else math.inf
    return QuantileBound(eta, n, r, empirical)
