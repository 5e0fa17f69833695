"""What an evaluation runs on: episodes, protocol, plant and expert, workers; and its episodes.

:func:`specs_for` is the one place the evaluation episodes are drawn: the rollouts, the latency
replay and every benchmark take them from here (episode ``i`` of a seed is the same target and
start for every controller).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpc_clone.core.episodes import EVAL_STREAM, PROTOCOLS, EpisodeSpec, episode_specs
from mpc_clone.core.errors import InputError
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.perturbation import NONE, PerturbationSpec
from mpc_clone.core.robot import Robot
from mpc_clone.core.targets import make_sampler
from mpc_clone.core.task import REACH, TaskSpec

# success tolerances in m; 0.5 cm shows what 1 cm hides once a policy is as precise as its expert,
# and 1 mm / 2.5 mm what 0.5 cm hides once the expert is sub-millimetre (offset-free, the 7-DOF arm)
TOLERANCES = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.03, 0.05)
SETTLE_STEPS = 10  # "settled at eps": inside eps for the last SETTLE_STEPS steps
# chatter: the largest joint's standard deviation of the command over an episode's last CHATTER_STEPS
# steps (an arm at rest on its target commands a constant; a limit cycle alternates it)
CHATTER_STEPS = 30
# success under the paper's own definition (SPEC section 5.9): its episodes stopped at the first
# entry into PAPER_STOP_M, so an episode counts at every tier once it entered PAPER_STOP_M, and
# otherwise when its final error is below the tier
PAPER_STOP_M = 0.02
PAPER_TIERS = ("0.02", "0.03", "0.05")
# model selection (periodic evaluation, checkpoint monitors, DAgger's stopping rule) evaluates on
# this seed; reported figures use another one (0 by default), so selection never sees them
VALIDATION_SEED = 1000


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate on. Frozen: derive variants with ``dataclasses.replace``.

    Args:
        episodes: number of episodes (indices 0..episodes-1 of the evaluation stream of ``seed``).
        steps: control steps per episode.
        seed: target/start seed.
        protocol: ``paper`` (start at q = 0) or ``random-start`` (random in-limit start).
        expert: the plant (actuation, control period) and the expert that runs on it (any kind:
            its spec also gives the target sampler's IK settings and the cost's objective).
        tolerances: success tolerances in m.
        sampler: target sampler (``auto``: the paper's region on the paper's arm).
        workers: worker processes (1: in this process).
        batch_per_worker: episodes run in lockstep per batch (results do not depend on it).
        record_qpos: keep the full ``qpos`` per step of the first this-many episodes (videos).
        record_trajectories: keep every episode's states and applied actions (DAgger).
        stream: the random stream of the episodes (:mod:`mpc_clone.core.episodes`): the
            evaluation stream, or ``CERTIFY_STREAM`` for `mpc-clone certify`'s fresh episodes.
        perturbation: how the simulated plant differs from the expert's model, drawn per episode
            (:mod:`mpc_clone.core.perturbation`); ``none``: the nominal plant.
        task: what the episodes follow (:mod:`mpc_clone.core.task`); ``reach``: one fixed target.
    """

    episodes: int = 1000
    steps: int = 150
    seed: int = 0
    protocol: str = "paper"
    expert: ExpertSpecProtocol = field(default_factory=ExpertSpec)
    tolerances: tuple[float, ...] = TOLERANCES
    sampler: str = "auto"
    workers: int = 1
    batch_per_worker: int = 100
    record_qpos: int = 0
    record_trajectories: bool = False
    stream: int = EVAL_STREAM
    perturbation: PerturbationSpec = NONE
    task: TaskSpec = REACH

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise InputError(f"protocol must be one of {tuple(PROTOCOLS)}, got {self.protocol!r}")
        if self.episodes < 1:
            raise InputError(f"episodes must be >= 1, got {self.episodes}")
        if self.steps < 1:
            raise InputError(f"steps must be >= 1, got {self.steps}")
        if self.workers < 1:
            raise InputError(f"workers must be >= 1, got {self.workers}")
        tols = tuple(sorted(float(t) for t in self.tolerances))
        if not tols or tols[0] <= 0:
            raise InputError(f"tolerances must be positive, got {self.tolerances}")
        object.__setattr__(self, "tolerances", tols)

    @property
    def actuation(self) -> str:
        return self.expert.actuation

    @property
    def control_period(self) -> float:
        return self.expert.control_period

    @property
    def initial(self) -> str:
        return PROTOCOLS[self.protocol]


def default_cache_dir() -> Path:
    """Where the expert's results and rollouts are kept (``MPC_CLONE_CACHE``, else ~/.cache/mpc-clone)."""
    return Path(os.environ.get("MPC_CLONE_CACHE", Path.home() / ".cache" / "mpc-clone"))


def specs_for(robot: Robot, cfg: EvalConfig, indices: Sequence[int]) -> tuple[list[EpisodeSpec], float]:
    """The evaluation episodes ``indices`` of ``cfg`` and the IK time per target (s); a moving
    task's are drawn once and kept in the cache directory (:mod:`.references`)."""
    sampler = make_sampler(cfg.sampler, IKSolver(robot, cfg.expert.ik))
    if not cfg.task.is_reach:
        from mpc_clone.core.evaluation.references import cached_specs

        return cached_specs(robot, sampler, cfg, indices, default_cache_dir())
    return episode_specs(
        robot, sampler, cfg.seed, indices, cfg.initial, stream=cfg.stream, task=cfg.task, steps=cfg.steps,
        dt=cfg.control_period,
    )  # fmt: skip


def eval_config_from_header(
    header: dict[str, Any], *, episodes: int, steps: int, seed: int, protocol: str,
    tolerances: Sequence[float], workers: int = 1, record_qpos: int = 0,
) -> tuple[Robot, EvalConfig]:  # fmt: skip
    """The robot and the evaluation of a dataset's policy: the data's arm (MJCF text, assets and
    joints, checked by hash), plant, expert and task (a tracking policy is scored on its
    references). The closed-loop callback's evaluations, and the demo's expert computed ahead of them."""
    from mpc_clone.core.dataset import header_task
    from mpc_clone.core.experts.registry import expert_spec_from_header

    robot = Robot.from_header(header)
    cfg = EvalConfig(
        episodes=episodes,
        steps=steps,
        seed=seed,
        protocol=protocol,
        expert=expert_spec_from_header(header),
        task=header_task(header),
        tolerances=tuple(float(t) for t in tolerances),
        workers=workers,
        record_qpos=record_qpos,
    )
    return robot, cfg
