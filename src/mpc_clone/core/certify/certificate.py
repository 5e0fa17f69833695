"""A certificate as JSON: what was run, the counts, both bounds, and the checks of ``--verify``.

The certificate holds the per-episode evidence compactly (every episode's final error, every
action sample), so that :func:`statement_problems` recomputes each claim from the recorded counts
alone: the episode count from (eps, delta), the failures from the final errors and the tolerance,
the Clopper-Pearson bound from the failures, the action-error order statistics from the samples.
Its ``digest`` (sha256 of the canonical JSON of everything else) catches an edited file.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core.certify.bounds import clopper_pearson_upper, episodes_needed, quantile_bound
from mpc_clone.core.certify.run import ActionSample
from mpc_clone.core.evaluation.results import EpisodeResult, finite_or_null

KIND = "mpc-clone certificate"
FORMAT = 1
FAILURE_METHOD = "exact one-sided Clopper-Pearson upper bound on the failure rate (binomial, independent episodes)"
ACTION_METHOD = (
    "order statistic with a binomial tail (distribution-free): one on-policy state per episode, its step"
    " uniform over the episode's decisions, so the N states are i.i.d. draws from the on-policy state"
    " distribution; each per-joint figure holds on its own, the inf-norm one for all joints at once"
)
REL_TOL = 1e-9  # recomputed bounds must match the recorded ones to this relative tolerance


def _round(v: float) -> float | None:
    """6 significant digits (what the certificate stores; its bounds are computed on these)."""
    return float(f"{v:.6g}") if math.isfinite(v) else None


def policy_digest(path: str | Path) -> str:
    """sha256 of a policy file, or of an export folder: of each file's relative path and sha256, sorted."""
    p = Path(path)
    if p.is_file():
        return hashlib.sha256(p.read_bytes()).hexdigest()
    lines = [
        f"{f.relative_to(p).as_posix()}\0{hashlib.sha256(f.read_bytes()).hexdigest()}\n"
        for f in sorted(p.rglob("*"))
        if f.is_file() and "__pycache__" not in f.parts
    ]
    return hashlib.sha256("".join(lines).encode()).hexdigest()


def body_digest(cert: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of the certificate without its ``digest``."""
    body = {k: v for k, v in cert.items() if k != "digest"}
    return hashlib.sha256(json.dumps(finite_or_null(body), sort_keys=True, allow_nan=False).encode()).hexdigest()


def is_failure(final_error: float | None, tolerance: float) -> bool:
    return final_error is None or not final_error < tolerance


def failure_reason(r: EpisodeResult, tolerance: float) -> str:
    if r.failed:
        return r.failed
    where = f"{100 * r.final_error:.2f} cm from its target after the last step (tolerance {100 * tolerance:g} cm)"
    why = r.stop_reason + (f": {r.stop_detail}" if r.stop_detail else "") if r.stop_reason else "no stall diagnosed"
    return f"{where}; {why}" + (f" (from step {r.stop_step})" if r.stop_step is not None else "")


def failure_claim(finals: list[float | None], tolerance: float, eps: float, delta: float) -> dict[str, Any]:
    n = len(finals)
    k = sum(is_failure(f, tolerance) for f in finals)
    upper = clopper_pearson_upper(k, n, delta)
    return {
        "method": FAILURE_METHOD,
        "episodes": n,
        "failures": k,
        "upper_bound": upper,
        "target": eps,
        "certified": upper <= eps,
        "statement": f"P(final error >= {tolerance:g} m) <= {upper:.4g} with confidence {1 - delta:g}"
        f" ({k} failures in {n} fresh episodes)",
    }


def _bound_dict(values: np.ndarray, eps: float, delta: float) -> dict[str, Any] | None:
    v = np.asarray(values, dtype=float)
    if v.size == 0 or np.all(np.isnan(v)):
        return None
    return quantile_bound(np.where(np.isnan(v), np.inf, v), eps, delta).to_dict()


def action_claim(samples: dict[str, Any], eps: float, delta: float, units: str) -> dict[str, Any]:
    """The action-error bounds of the recorded samples (``abs_error``/``torque_error``: per episode,
    per joint; an episode without a decision is a row of None: unbounded)."""

    def array(key: str, missing: float) -> np.ndarray:
        rows = samples[key]
        width = max((len(r) for r in rows if r), default=0)
        return np.array([[missing if x is None else x for x in r] if r else [math.inf] * width for r in rows])

    # a joint without a static torque limit is null (no figure); a missing decision is unbounded
    du, dt = array("abs_error", math.inf), array("torque_error", math.nan)
    n, needed = len(samples["abs_error"]), episodes_needed(eps, delta)
    asked = eps
    if 0 < n < needed:  # too few states for eps: the smallest level n states support (the largest value)
        eps = clopper_pearson_upper(0, n, delta) * (1 + 1e-9)
    inf_u = _bound_dict(du.max(axis=1) if du.size else du, eps, delta)
    inf_t = _bound_dict(np.where(np.isnan(dt), -np.inf, dt).max(axis=1) if dt.size else dt, eps, delta)
    claim = {
        "method": ACTION_METHOD,
        "states": n,
        "level": eps,  # the bounds are on the (1 - level) quantile: eps, or what n states support
        "unsolved_labels": int(sum(not s for s in samples["solved"])),
        "units": units,
        "inf_norm": inf_u,
        "per_joint": [_bound_dict(du[:, j], eps, delta) for j in range(du.shape[1])] if du.size else [],
        "torque_limit_units": {
            "inf_norm": inf_t,
            "per_joint": [_bound_dict(dt[:, j], eps, delta) for j in range(dt.shape[1])] if dt.size else [],
        },
    }
    eta = (inf_u or {}).get("eta")
    eta_t = (inf_t or {}).get("eta")
    if eta is None:
        claim["statement"] = "none: no on-policy state was labelled"
    else:
        torque = f" ({eta_t:.4g} of the torque limit)" if eta_t is not None and math.isfinite(eta_t) else ""
        fewer = f" ({n} states: eps {asked:g} needs {needed})" if eps != asked else ""
        claim["statement"] = (
            f"|u_pi - u_MPC|_inf <= {eta:.4g} {units}{torque} on at least {1 - eps:.4g} of on-policy states with"
            f" confidence {1 - delta:g}{fewer}"
        )
    return claim


def samples_record(samples: list[ActionSample], warm_start: int | None) -> dict[str, Any]:
    return {
        "warm_start": "prefix" if warm_start is None else int(warm_start),
        "index": [s.index for s in samples],
        "step": [s.step for s in samples],
        "solved": [s.solved for s in samples],
        "abs_error": [[_round(x) for x in s.abs_error] for s in samples],
        "torque_error": [[_round(x) if math.isfinite(x) else None for x in s.torque_error] for s in samples],
    }


def build_certificate(
    *,
    policy: dict[str, Any],
    fingerprints: dict[str, Any],
    task: dict[str, Any],
    perturbation: Any,
    tolerance: float,
    eps: float,
    delta: float,
    results: list[EpisodeResult],
    samples: list[ActionSample] | None,
    warm_start: int | None,
    action_units: str,
    evaluation: dict[str, Any],
    wall_time_s: float,
    version: str,
    created_utc: str,
    episodes_source: str,
) -> dict[str, Any]:
    """The certificate of ``results`` (with ``samples`` for the action bound), ``digest`` included."""
    finals = [_round(r.final_error) for r in results]
    cert: dict[str, Any] = {
        "kind": KIND,
        "format": FORMAT,
        "version": version,
        "created_utc": created_utc,
        "policy": policy,
        "fingerprints": fingerprints,
        "task": task,
        "perturbation": perturbation,
        "tolerance_m": tolerance,
        "fail_rate": eps,
        "confidence": 1 - delta,
        "delta": delta,
        "episodes_required": episodes_needed(eps, delta),
        "episodes_source": episodes_source,
        "episodes": len(results),
        "failure_rate": failure_claim(finals, tolerance, eps, delta),
        "failed_episodes": [
            {
                "index": r.index,
                "target": r.target,
                "final_error_m": _round(r.final_error),
                "reason": failure_reason(r, tolerance),
            }
            for r, f in zip(results, finals, strict=True)
            if is_failure(f, tolerance)
        ],
        "final_errors_m": finals,
        "action_error": None,
        "evaluation": evaluation,
        "wall_time_s": wall_time_s,
    }
    if samples is not None:
        record = samples_record(samples, warm_start)
        cert["action_error"] = action_claim(record, eps, delta, action_units) | {"samples": record}
    cert = finite_or_null(cert)
    cert["digest"] = body_digest(cert)
    return cert


def _close(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or abs(a - b) <= REL_TOL * max(abs(a), abs(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def statement_problems(cert: dict[str, Any]) -> list[str]:
    """What in ``cert`` does not follow from its own recorded counts (empty: everything does)."""
    if cert.get("kind") != KIND or cert.get("format") != FORMAT:
        got = f"kind {cert.get('kind')!r}, format {cert.get('format')!r}"
        return [f"not an mpc-clone certificate of format {FORMAT} ({got})"]
    problems = []
    if cert.get("digest") != body_digest(cert):
        problems.append("its digest does not match its content: the file was edited after it was written")
    try:
        eps, delta, tol = float(cert["fail_rate"]), float(cert["delta"]), float(cert["tolerance_m"])
        finals, n = cert["final_errors_m"], int(cert["episodes"])
        required = episodes_needed(eps, delta)
        if cert["episodes_required"] != required:
            problems.append(
                f"episodes_required {cert['episodes_required']} is not ceil(ln delta / ln(1 - eps)) = {required}"
            )
        if cert.get("episodes_source") == "computed" and n != required:
            problems.append(f"{n} episodes, but the computed count is {required}")
        if len(finals) != n:
            problems.append(f"{len(finals)} final errors recorded for {n} episodes")
        claim = failure_claim(finals, tol, eps, delta)
        if not _close(claim, cert["failure_rate"]):
            problems.append(
                "the failure-rate claim does not follow from the final errors: recorded"
                f" {cert['failure_rate'].get('failures')} failures, bound {cert['failure_rate'].get('upper_bound')};"
                f" recomputed {claim['failures']},"
                f" {claim['upper_bound']}"
            )
        failed = sorted(i for i, f in enumerate(finals) if is_failure(f, tol))
        if sorted(e["index"] for e in cert["failed_episodes"]) != failed:
            problems.append("the failed episodes listed are not those whose final error is at or above the tolerance")
        action = cert.get("action_error")
        if action is not None:
            record = action["samples"]
            again = action_claim(record, eps, delta, action["units"]) | {"samples": record}
            if not _close(again, action):
                problems.append("the action-error bound does not follow from its recorded samples")
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        problems.append(f"a recorded field is missing or malformed ({type(exc).__name__}: {exc})")
    return problems
