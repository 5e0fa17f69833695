"""The closed-loop evaluator: one harness for the expert, checkpoints, exported policies, baselines.

* :mod:`.config` what to run on (:class:`EvalConfig`, frozen) and its episodes (:func:`specs_for`);
* :mod:`.controllers` the :class:`Controller` protocol, the expert, policies, DAgger's mixture;
* :mod:`.rollout` lockstep batches over worker processes, :func:`evaluate`;
* :mod:`.latency` batch-1 decision latency on replayed expert states;
* :mod:`.results` per-episode results, the summary JSON, cost ratios, Wilson bounds;
* :mod:`.cache` the expert's result for the same episodes, cached;
* :mod:`.compare` a controller beside the expert on the same episodes (:func:`evaluate_with_expert`);
* :mod:`.guard` a policy under a runtime guard, the expert taking over (:class:`GuardedController`).

Episode ``i`` of a seed has the same target and start for every controller (evaluation stream of
:mod:`mpc_clone.core.episodes`). Success at eps = end-effector error after the last step below
eps; first passage = ever below; the paper's success (``paper_success_rate``, SPEC section 5.9) =
entered 2 cm at some step, else the final error below the tier.
"""

from mpc_clone.core.evaluation.cache import evaluate_expert_cached, expert_cache_key, expert_reference
from mpc_clone.core.evaluation.compare import evaluate_with_expert
from mpc_clone.core.evaluation.config import PAPER_TIERS, TOLERANCES, VALIDATION_SEED, EvalConfig, specs_for
from mpc_clone.core.evaluation.controllers import (
    Controller,
    ExpertController,
    MixtureController,
    PolicyController,
    StepBatch,
    as_controller,
    expert_factory,
)
from mpc_clone.core.evaluation.guard import GuardedController, GuardParams, guarded_factory
from mpc_clone.core.evaluation.latency import measure_latency, percentiles
from mpc_clone.core.evaluation.results import (
    EpisodeResult,
    EvalResult,
    cost_ratio,
    finite_or_null,
    paper_success_rate,
    wilson_lower,
)
from mpc_clone.core.evaluation.rollout import evaluate, rollout

__all__ = [
    "PAPER_TIERS",
    "TOLERANCES",
    "VALIDATION_SEED",
    "Controller",
    "EpisodeResult",
    "EvalConfig",
    "EvalResult",
    "ExpertController",
    "GuardParams",
    "GuardedController",
    "MixtureController",
    "PolicyController",
    "StepBatch",
    "as_controller",
    "cost_ratio",
    "evaluate",
    "evaluate_expert_cached",
    "evaluate_with_expert",
    "expert_cache_key",
    "expert_factory",
    "expert_reference",
    "finite_or_null",
    "guarded_factory",
    "measure_latency",
    "paper_success_rate",
    "percentiles",
    "rollout",
    "specs_for",
    "wilson_lower",
]
