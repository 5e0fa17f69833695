"""Relabelled state noise: perturbed copies of demonstration states, each labelled by the expert
at the perturbed state.

Noise added to a policy's training input while the label stays the clean expert action teaches
the policy to ignore errors below the noise scale (measured: the paper's sigma 0.01 rad leaves a
1-2 cm plateau). Labelling each perturbed state with the expert's own action there teaches the
opposite: how the expert corrects that error. The MPC costs ~0.1 ms a state, so a relabelled
set is precomputed once, as a dataset file of origin ``relabel`` that is read together with the
demonstrations (``--data.path [demo.h5, demo_relabel.h5]``).

Copy ``k`` of episode ``(seed, index)`` is keyed ``("relabel", k, seed, index)``: it shares its
source's split group, so copies of held-out episodes never reach training. Its noise depends
only on ``(noise seed, source seed, index, k)``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core.dataset import (
    DatasetError,
    DatasetWriter,
    EpisodeRecord,
    dataset_header,
    header_json,
    header_task,
    iter_episodes,
    validate,
)
from mpc_clone.core.errors import InputError
from mpc_clone.core.experts import ExpertSpecProtocol, check_action, target_of
from mpc_clone.core.experts.episode import label_states
from mpc_clone.core.experts.registry import expert_spec_from_header
from mpc_clone.core.observer import ReplayedObserver
from mpc_clone.core.parallel import make_pool
from mpc_clone.core.robot import Robot

RELABEL_STREAM = 4  # random stream of the perturbations (beside those of mpc_clone.core.episodes)
SOURCE_ORIGINS = ("expert", "dart")  # what gets perturbed: demonstrations, not earlier copies


@dataclass(frozen=True)
class RelabelConfig:
    """Args:
    q_noise: standard deviation of the joint-angle perturbation, rad.
    qd_noise: standard deviation of the joint-velocity perturbation, rad/s.
    copies: perturbed copies of every demonstration episode.
    seed: seed of the perturbations.
    workers: worker processes.
    """

    q_noise: float = 0.05
    qd_noise: float = 0.1
    copies: int = 1
    seed: int = 0
    workers: int = 1
    sources: tuple[str, ...] = field(default=SOURCE_ORIGINS)

    def __post_init__(self) -> None:
        if self.q_noise < 0 or self.qd_noise < 0 or not (self.q_noise > 0 or self.qd_noise > 0):
            raise InputError(f"state noise must be >= 0 and not all zero, got q {self.q_noise}, qd {self.qd_noise}")
        if self.copies < 1:
            raise InputError(f"--copies must be >= 1, got {self.copies}")
        if self.workers < 1:
            raise InputError(f"--workers must be >= 1, got {self.workers}")


def perturb(robot: Robot, states: np.ndarray, cfg: RelabelConfig, src_seed: int, index: int, copy: int) -> np.ndarray:
    """The perturbed copy ``copy`` of an episode's states (angles kept inside the joint limits)."""
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(RELABEL_STREAM, src_seed, index, copy)))
    n = robot.n
    out = np.array(states, dtype=float)
    out[:, :n] = robot.clip_to_limits(out[:, :n] + rng.normal(0.0, cfg.q_noise, (len(out), n)))
    out[:, n:] += rng.normal(0.0, cfg.qd_noise, (len(out), n))
    return out


def record_target(rec: EpisodeRecord):
    """The target of a dataset episode: its Cartesian position and the IK answer it recorded, and
    a moving task's reference (the states of step ``t`` are labelled at the reference's step ``t``)."""
    a = rec.attrs
    converged, residual = bool(a.get("ik_converged", True)), float(a.get("ik_residual", 0.0))
    target = target_of(rec.targets[0], rec.q_target, converged, residual)
    return target if rec.reference is None else replace(target, reference=rec.reference, step=0)


def relabel_episode(
    robot: Robot, expert_spec: ExpertSpecProtocol, rec: EpisodeRecord, cfg: RelabelConfig, copy: int, tools
):
    """One perturbed, expert-labelled copy of ``rec``."""
    expert, sim = tools
    _, _, seed, index = rec.key
    states = perturb(robot, rec.states, cfg, seed, index, copy)
    t0 = time.perf_counter()
    with replayed_estimates(expert, rec) as replayed:
        labels, solved = label_states(expert, sim, record_target(rec), states)
        starts = None
        if replayed is not None and replayed.delay:  # each copy's MPC start: the stored one, moved with the state
            starts = np.array([replayed.start_state(t, x) for t, x in enumerate(states)])
    per_step = (time.perf_counter() - t0) / len(states)
    ee = np.array([robot.fk(x[: robot.n]) for x in states])
    steps = len(states)
    return EpisodeRecord(
        index=index,
        states=states,
        targets=rec.targets,
        actions=labels,
        torques=np.zeros((steps, robot.n)),  # never executed: no applied torque
        ee_pos=ee,
        valid=solved,
        solve_time=np.full(steps, per_step),
        saturated=np.zeros(steps, dtype=np.int32),
        q_target=rec.q_target,
        reference=rec.reference,
        disturbance=None if replayed is None else rec.disturbance,  # the source's estimates, replayed
        predicted=starts,
        attrs={
            "seed": seed,
            "origin": "relabel",
            "round": copy,
            "source_origin": rec.key[0],
            "q_noise": cfg.q_noise,
            "qd_noise": cfg.qd_noise,
            "reached": bool(rec.attrs.get("reached", False)),
            "final_error": float(rec.attrs.get("final_error", -1.0)),
        },
    )


@contextmanager
def replayed_estimates(expert: Any, rec: EpisodeRecord) -> Iterator[ReplayedObserver | None]:
    """While open, an expert with an observer (the offset-free one) decides with the estimates
    ``rec`` stored (:class:`~mpc_clone.core.observer.ReplayedObserver` in its observer's place;
    its own is put back on exit); every other expert is left as it is (None)."""
    observer = getattr(expert, "observer", None)
    if observer is None:
        yield None
        return
    if rec.disturbance is None:
        raise DatasetError(f"episode {rec.key}: its expert has a disturbance observer but it stores no estimates")
    expert.observer = ReplayedObserver(observer, rec.disturbance, rec.states, rec.predicted)
    try:
        yield expert.observer
    finally:
        expert.observer = observer


_W: dict[str, Any] = {}


def _init(robot: Robot, spec: ExpertSpecProtocol, cfg: RelabelConfig) -> None:
    _W.update(robot=robot, spec=spec, cfg=cfg, tools=(spec.make_expert(robot), spec.make_sim(robot)))


def _run(job: tuple[EpisodeRecord, int]) -> EpisodeRecord:
    rec, copy = job
    return relabel_episode(_W["robot"], _W["spec"], rec, _W["cfg"], copy, _W["tools"])


@dataclass
class RelabelResult:
    path: Path
    written: int
    labels: int
    elapsed_s: float

    @property
    def labels_per_s(self) -> float:
        return self.labels / self.elapsed_s if self.elapsed_s > 0 else 0.0


def relabel(
    source: str | Path | list,
    out: str | Path,
    cfg: RelabelConfig,
    on_progress: Callable[[int, int], None] | None = None,
) -> RelabelResult:
    """Write ``cfg.copies`` perturbed, relabelled copies of every demonstration of ``source``.

    The robot and the expert (any kind) are the source's (its header), so the copies aggregate
    with it. The expert is built here first and labels the first perturbed state (a user's
    controller that cannot be rebuilt, or decides nothing usable, fails before any file exists).
    """
    info = validate(source)
    head = info.header
    robot = Robot.from_header(head)
    spec = expert_spec_from_header(head)
    recs = [r for r in iter_episodes(source, check=False) if r.key[0] in cfg.sources]
    if not recs:
        raise DatasetError(f"{source}: no episodes of origin {cfg.sources} to perturb")
    tools = (spec.make_expert(robot), spec.make_sim(robot))
    lacking = [r.key for r in recs if r.disturbance is None]
    if getattr(tools[0], "observer", None) is not None and lacking:  # refused before the file exists
        raise DatasetError(
            f"{source}: {len(lacking)} of {len(recs)} episodes of an expert with a disturbance observer store no"
            f" estimates (first: {lacking[0]}): their states cannot be relabelled with the estimate the expert had"
        )
    first = perturb(robot, recs[0].states[:1], cfg, recs[0].key[2], recs[0].key[3], 1)
    check_action(label_states(*tools, record_target(recs[0]), first)[0][0], robot.n, spec.label)
    params = {k: v for k, v in asdict(cfg).items() if k != "workers"}
    header = dataset_header(
        robot,
        spec,
        seed=cfg.seed,
        origin="relabel",
        profile="relabel",
        profile_params=header_json(params | {"source_fingerprint": info.fingerprint}),
        episodes_planned=len(recs) * cfg.copies,
        task=header_task(head),  # the copies follow their sources' references
    )
    jobs = [(r, k) for k in range(1, cfg.copies + 1) for r in recs]
    t0 = time.perf_counter()
    written = labels = 0
    with DatasetWriter(out, header) as writer:

        def consume(rec: EpisodeRecord) -> None:
            nonlocal written, labels
            writer.write_episode(rec, f"{rec.attrs['round']:02d}-{rec.attrs['seed']}-{rec.index:06d}")
            written += 1
            labels += int(np.count_nonzero(rec.valid))
            if on_progress is not None:
                on_progress(written, len(jobs))

        if cfg.workers <= 1:
            for rec, k in jobs:
                consume(relabel_episode(robot, spec, rec, cfg, k, tools))
        else:
            with make_pool(cfg.workers, _init, (robot, spec, cfg)) as pool:
                for rec in pool.imap(_run, jobs, chunksize=4):
                    consume(rec)
        writer.finish()
    return RelabelResult(Path(out), written, labels, time.perf_counter() - t0)
