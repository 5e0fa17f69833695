"""Certified closed-loop evidence for a policy (`mpc-clone certify`, issue 21).

* :mod:`.bounds` the statistics: episodes needed for (eps, delta), exact Clopper-Pearson bounds,
  the order-statistic bound of an action error's quantile;
* :mod:`.run` the fresh episodes (certify stream) and one expert-labelled on-policy state of each;
* :mod:`.certificate` the certificate JSON and the checks that its claims follow from its counts.

Core: no Lightning, MLflow or Ray here; the command (MLflow artifact, Ray, table) is
:mod:`mpc_clone.workflows.certify`.
"""

from mpc_clone.core.certify.bounds import (
    QuantileBound,
    allowed_exceedances,
    check_rate,
    clopper_pearson_interval,
    clopper_pearson_lower,
    clopper_pearson_upper,
    episodes_needed,
    quantile_bound,
)
from mpc_clone.core.certify.certificate import body_digest, build_certificate, policy_digest, statement_problems
from mpc_clone.core.certify.run import DEFAULT_WARM_START, ActionSample, CertifyRun, certify_chunk, run_certify

__all__ = [
    "DEFAULT_WARM_START",
    "ActionSample",
    "CertifyRun",
    "QuantileBound",
    "allowed_exceedances",
    "body_digest",
    "build_certificate",
    "certify_chunk",
    "check_rate",
    "clopper_pearson_interval",
    "clopper_pearson_lower",
    "clopper_pearson_upper",
    "episodes_needed",
    "policy_digest",
    "quantile_bound",
    "run_certify",
    "statement_problems",
]
