"""DAgger data collection: roll out a beta-mixture of expert and policy, label every visited state
with the expert (the oracle, any kind: the episode's target and its IK answer are known), write the labelled
episodes as a dataset file of origin ``dagger`` and round ``r``.

The rollouts run on the data's plant: nominal, or each episode's draw of a perturbation (domain
randomisation; the draw of the episode's index in the data stream, as ``generate --perturb``
draws it). An expert with an observer (the offset-free one) labels each rollout as one closed
loop: its observer follows the states visited and the commands the mixture sent
(:func:`~mpc_clone.core.experts.episode.label_trajectory`), and its estimate at each step is
stored with the label, as a policy's own observer computes it in closed loop; so rounds of that
expert train the observer input too.

Episode ``i`` of a round depends only on ``(seed, round, i)`` and the policy: its target and
start come from the data stream of ``seed`` (never an evaluation stream), the mixture's draws
from the mixture stream, and the labels from an expert reset per episode. Files are written
crash-safely by :class:`~mpc_clone.core.dataset.DatasetWriter` and a killed round resumes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core.dataset import DatasetWriter, EpisodeRecord, dataset_header, header_json
from mpc_clone.core.episodes import DATA_STREAM, PROTOCOLS, episode_specs
from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation.config import EvalConfig
from mpc_clone.core.evaluation.controllers import ExpertController, MixtureController, as_controller
from mpc_clone.core.evaluation.rollout import chunks, run_batch
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.experts.episode import label_trajectory
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.parallel import check_picklable, make_pool
from mpc_clone.core.perturbation import NONE, PerturbationSpec
from mpc_clone.core.robot import Robot
from mpc_clone.core.targets import make_sampler
from mpc_clone.core.task import REACH, TaskSpec


@dataclass(frozen=True)
class CollectConfig:
    """One DAgger round's rollouts.

    Args:
        round: round number (1, 2, ...), recorded with every episode.
        episodes: rollouts of the round.
        seed: seed of targets, starts and the mixture's draws.
        beta: probability that the expert's action is executed at a step.
        protocol: how rollouts start: ``random-start`` (random in-limit states), ``paper`` (q = 0),
            or ``mixed`` (even episodes from q = 0, odd ones random).
        steps: control steps per rollout.
        expert: the plant and the labelling expert, any kind (must be the dataset's).
        sampler: target sampler.
        init_margin: random starts: fraction of each joint range kept free at both ends.
        init_velocity: random starts: bound of the initial joint velocities, rad/s.
        workers: worker processes.
        batch: rollouts run in lockstep per batch.
        task: what the rollouts follow (the data's task; core/task.py): a moving task's rollouts
            follow their references and the expert labels each visited state at its step.
        perturbation: the plants of the rollouts, drawn per episode (core/perturbation.py); none:
            the nominal plant.
    """

    round: int
    episodes: int
    seed: int
    beta: float
    protocol: str = "mixed"
    steps: int = 150
    expert: ExpertSpecProtocol = field(default_factory=ExpertSpec)
    sampler: str = "auto"
    init_margin: float = 0.1
    init_velocity: float = 0.5
    workers: int = 1
    batch: int = 50
    task: TaskSpec = REACH
    perturbation: PerturbationSpec = NONE

    def __post_init__(self) -> None:
        if self.round < 1:
            raise InputError(f"a DAgger round number is >= 1, got {self.round}")
        if self.episodes < 1:
            raise InputError(f"episodes per round must be >= 1, got {self.episodes}")
        if not 0.0 <= self.beta <= 1.0:
            raise InputError(f"beta must be in [0, 1], got {self.beta}")
        if self.protocol not in (*PROTOCOLS, "mixed"):
            raise InputError(f"protocol must be one of {(*PROTOCOLS, 'mixed')}, got {self.protocol!r}")
        if self.steps < 1 or self.workers < 1:
            raise InputError(f"steps and workers must be >= 1, got {self.steps} and {self.workers}")

    def header(self, robot: Robot) -> dict[str, Any]:
        skip = ("expert", "workers", "batch", "task", "perturbation")
        params = {k: v for k, v in asdict(self).items() if k not in skip}
        return dataset_header(
            robot,
            self.expert,
            seed=self.seed,
            origin="dagger",
            round=self.round,
            profile="dagger",
            profile_params=header_json(params),
            episodes_planned=self.episodes,
            task=None if self.task.is_reach else self.task,
            perturbation=self.perturbation,
        )


def _specs(robot: Robot, cfg: CollectConfig, indices: list[int]):
    sampler = make_sampler(cfg.sampler, IKSolver(robot, cfg.expert.ik))
    start = {"init_margin": cfg.init_margin, "init_velocity": cfg.init_velocity}
    out = []
    for i in indices:
        initial = ("zero" if i % 2 == 0 else "random") if cfg.protocol == "mixed" else PROTOCOLS[cfg.protocol]
        specs, _ = episode_specs(
            robot, sampler, cfg.seed, [i], initial, stream=DATA_STREAM, task=cfg.task, steps=cfg.steps,
            dt=cfg.expert.control_period, **start,
        )  # fmt: skip
        out += specs
    return out


def collect_chunk(robot: Robot, policy: Any, cfg: CollectConfig, indices: list[int]) -> list[EpisodeRecord]:
    """Roll out and label episodes ``indices`` of the round (``policy`` already built for ``robot``)."""
    specs = _specs(robot, cfg, indices)
    mixture = MixtureController(
        ExpertController(robot, cfg.expert), as_controller(policy, robot), cfg.beta, seed=cfg.seed
    )
    eval_cfg = EvalConfig(
        episodes=len(specs), steps=cfg.steps, seed=cfg.seed, expert=cfg.expert, record_trajectories=True,
        task=cfg.task, perturbation=cfg.perturbation, stream=DATA_STREAM,  # the plants of the data's episodes
    )
    results, _ = run_batch(robot, mixture, specs, eval_cfg, ik_time=0.0)
    expert, sim = cfg.expert.make_expert(robot), cfg.expert.make_sim(robot)
    records = []
    for spec, res in zip(specs, results, strict=True):
        steps = int(np.count_nonzero(np.isfinite(res.actions[:, 0])))  # up to a failure, if any
        if steps == 0:
            continue
        states = res.states[:steps]
        t0 = time.perf_counter()
        labels = label_trajectory(expert, sim, spec.target, states, executed=res.actions[:steps])
        per_step = (time.perf_counter() - t0) / steps
        final = res.final_error
        ref = spec.target.reference  # a moving task's: stored with the episode, its point per step the target
        records.append(
            EpisodeRecord(
                index=spec.index,
                states=states,
                targets=np.tile(spec.target.position, (steps, 1)) if ref is None else ref.positions[:steps],
                actions=labels.actions,
                torques=res.torques[:steps],
                ee_pos=res.ee_pos[:steps],
                valid=labels.solved,
                solve_time=np.full(steps, per_step),
                saturated=res.saturated_steps[:steps],
                q_target=spec.target.ik.q,
                reference=ref,
                disturbance=labels.disturbance,  # the offset-free expert's estimates along the loop; None otherwise
                predicted=labels.predicted,
                attrs={
                    "seed": cfg.seed,
                    "origin": "dagger",
                    "round": cfg.round,
                    "beta": cfg.beta,
                    "ik_residual": spec.target.ik.residual,
                    "ik_converged": spec.target.ik.converged,
                    "reached": bool(res.steps_to_first_entry.get("0.02") is not None),
                    "final_error": final if np.isfinite(final) else -1.0,
                    "unstable": res.failed is not None,
                    "q0": spec.q0,
                    "qd0": spec.qd0,
                },
            )
        )
    return records


_W: dict[str, Any] = {}


def _init(robot: Robot, policy_factory: Callable[[Robot], Any], cfg: CollectConfig) -> None:
    _W.update(robot=robot, policy=policy_factory(robot), cfg=cfg)


def _run(indices: list[int]) -> tuple[list[int], list[EpisodeRecord]]:
    return indices, collect_chunk(_W["robot"], _W["policy"], _W["cfg"], indices)


@dataclass
class CollectResult:
    path: Path
    written: int
    labels: int  # expert labels (valid steps) written
    already_done: int
    elapsed_s: float


def collect_round(
    robot: Robot,
    policy_factory: Callable[[Robot], Any],
    cfg: CollectConfig,
    out: str | Path,
    resume: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
) -> CollectResult:
    """Collect one DAgger round into ``out`` (a new file, or the missing episodes with ``resume``).

    Args:
        robot: the arm.
        policy_factory: picklable ``robot -> policy`` (for ``workers > 1``).
        cfg: the round.
        out: HDF5 file of the round.
        resume: complete an interrupted file of the same round.
        on_progress: ``(episodes done, total)``.
    """
    t0 = time.perf_counter()
    written = labels = 0
    with DatasetWriter(out, cfg.header(robot), resume=resume) as writer:
        done = writer.done_indices()
        todo = [i for i in range(cfg.episodes) if i not in done]
        parts = chunks(todo, cfg.batch)

        def consume(part: list[int], records: list[EpisodeRecord]) -> None:
            nonlocal written, labels, finished
            for rec in records:
                writer.write_episode(rec)
                written += 1
                labels += int(np.count_nonzero(rec.valid))
            for i in sorted(set(part) - {r.index for r in records}):  # the policy failed at step 0
                writer.write_skipped(i, -1.0, "the rollout failed before its first step")
            finished += len(part)
            if on_progress is not None:
                on_progress(finished, len(todo))

        finished = 0
        if cfg.workers <= 1 or len(parts) <= 1:
            policy = policy_factory(robot)
            for part in parts:
                consume(part, collect_chunk(robot, policy, cfg, part))
        else:
            check_picklable(policy_factory, f"workers={cfg.workers}")
            with make_pool(cfg.workers, _init, (robot, policy_factory, cfg)) as pool:
                for part, records in pool.imap(_run, parts):
                    consume(part, records)
        writer.finish()
    return CollectResult(Path(out), written, labels, len(done), time.perf_counter() - t0)
