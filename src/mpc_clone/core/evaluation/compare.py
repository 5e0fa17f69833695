"""A controller beside the expert on the same episodes: the one sequence every caller runs.

``mpc-clone evaluate``, the closed-loop callback at the end of fit and the study's trials all
evaluate a controller, then the expert on the same episodes (cached; its latency measured in this
process, beside the controller's) and the per-episode cost ratio; they call :func:`evaluate_with_expert`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mpc_clone.core.evaluation.cache import expert_reference
from mpc_clone.core.evaluation.config import EvalConfig
from mpc_clone.core.evaluation.results import EvalResult, cost_ratio
from mpc_clone.core.evaluation.rollout import ControllerFactory, evaluate
from mpc_clone.core.robot import Robot


def evaluate_with_expert(
    robot: Robot,
    make_controller: ControllerFactory,
    cfg: EvalConfig,
    name: str = "policy",
    latency_decisions: int = 2000,
    on_progress: Callable[[int, int], None] | None = None,
    on_expert_progress: Callable[[int, int], None] | None = None,
) -> tuple[EvalResult, dict[str, Any]]:
    """Evaluate ``make_controller(robot)`` and compare it with the expert on the same episodes.

    Args:
        robot: the arm.
        make_controller: picklable factory ``robot -> controller or policy`` (see :func:`evaluate`).
        cfg: episodes, protocol, plant and expert, workers; the expert is ``cfg.expert``.
        name: controller name in the summary.
        latency_decisions: batch-1 decisions timed for the controller and for the expert (0: none).
        on_progress: ``(episodes done, total)`` of the controller's evaluation.
        on_expert_progress: the same for the expert's, when it is not cached yet.

    Returns:
        The controller's result, its summary carrying ``cost_ratio`` (per-episode cost over the
        expert's: median, p95; ``None`` when the episodes do not match), and the expert's
        evaluation JSON (``per_episode`` included; ``latency_us`` measured now when asked).
    """
    result = evaluate(robot, make_controller, cfg, name, latency_decisions, on_progress)
    expert = expert_reference(robot, cfg, latency_decisions, on_progress=on_expert_progress)
    result.summary["cost_ratio"] = cost_ratio(result.episodes, expert)
    return result, expert
