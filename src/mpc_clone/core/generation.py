"""Expert demonstrations: episode profiles, parallel deterministic generation, resume.

Episode ``i`` of a run depends only on ``(seed, i)``: its target and start come from
:func:`~mpc_clone.core.episodes.make_episode` and the MPC is reset per episode, so any number of
workers, any shard split and any resume produce identical arrays.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mpc_clone.core.dataset import DatasetWriter, EpisodeRecord, dataset_header, header_json
from mpc_clone.core.episodes import DART_STREAM, DATA_STREAM, episode_rng, make_episode
from mpc_clone.core.errors import InputError
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertSpecProtocol, preflight
from mpc_clone.core.experts.episode import run_expert_episode
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.parallel import make_pool
from mpc_clone.core.perturbation import NONE, PerturbationSpec
from mpc_clone.core.plant import make_plant
from mpc_clone.core.robot import Robot
from mpc_clone.core.stall import count_reasons
from mpc_clone.core.targets import (
    REJECT_REASONS,
    UnreachableTargetError,
    make_sampler,
    pairs_attr,
    read_pairs_attr,
    rejection_summary,
)
from mpc_clone.core.task import REACH, TaskSpec


@dataclass(frozen=True)
class Profile:
    """How episodes are made.

    Args:
        name: profile name.
        steps: control steps per episode at most.
        initial: ``"zero"`` (q = 0, qd = 0) or ``"random"`` (within the limits).
        stop_tol: stop an episode at the first entry into this tolerance; run the full horizon
            when ``None`` (so holding at the target is in the data).
        keep_failed: keep episodes that never reached 2 cm (marked ``reached=False``).
        init_margin: fraction of each joint range kept free at both ends for random starts.
        init_velocity: bound of random initial joint velocities, rad/s.
        sampler: target region: ``"auto"``, ``"cylindrical"``, ``"joint"``,
            ``"cylinder:R0,R1,Z0,Z1[,CX,CY]"`` or ``"box:X0,X1,Y0,Y1,Z0,Z1"`` (see core/targets.py).
        dart_noise: DART: standard deviation of Gaussian noise added to the *executed* action
            (in the action's units: rad/s^2 for ``computed_torque``, N*m for ``bias``); the label
            stays the expert's clean action at the visited state. 0: plain expert rollouts.
        task: what the episodes follow (:mod:`mpc_clone.core.task`): ``reach`` (one fixed target,
            the default) or a moving reference drawn per episode for ``steps`` control steps,
            tracked by the expert and stored with the episode; recorded in the header's ``task``
            attribute, not in ``profile_params`` (a reach file's header is what it was).
    """

    name: str
    steps: int = 150
    initial: str = "random"
    stop_tol: float | None = None
    keep_failed: bool = True
    init_margin: float = 0.1
    init_velocity: float = 0.5
    sampler: str = "auto"
    dart_noise: float = 0.0
    task: TaskSpec = REACH

    @property
    def origin(self) -> str:
        return "dart" if self.dart_noise > 0 else "expert"

    def to_json(self) -> str:
        return header_json({k: v for k, v in asdict(self).items() if k != "task"})


PROFILES = {
    # faithful to the original: q = 0 start, stop at the first 2 cm entry, drop episodes that missed
    "paper": Profile("paper", steps=150, initial="zero", stop_tol=0.02, keep_failed=False, init_velocity=0.0),
    # better coverage: random starts, full horizon (holding is in the data), every episode kept
    "coverage": Profile("coverage"),
}
DEFAULT_PROFILE = "coverage"
# the plant and expert each profile implies unless overridden: the paper profile is complete, so
# `--profile paper` alone reproduces the paper's data (bias actuation, |u| <= 50 labels only)
PROFILE_EXPERTS = {
    "paper": ExpertSpec(actuation="bias", torque_constraint=False),
    "coverage": ExpertSpec(),
}


def shard_range(episodes: int, shard: tuple[int, int]) -> range:
    """Contiguous block of episode indices of shard ``I`` of ``N``."""
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise InputError(f"--shard must be I/N with 0 <= I < N, got {i}/{n}")
    return range(i * episodes // n, (i + 1) * episodes // n)


# ---------------------------------------------------------------------- one episode
class EpisodeMaker:
    """Builds the expert (any kind) and simulation once; makes episode ``i`` on demand (on a
    plant of its own when ``perturbation`` is not none: domain randomisation)."""

    def __init__(
        self, robot: Robot, seed: int, profile: Profile, expert: ExpertSpecProtocol,
        perturbation: PerturbationSpec = NONE,
    ):  # fmt: skip
        self.robot, self.spec, self.perturbation = robot, expert, perturbation
        self.expert = expert.make_expert(robot)
        self.sim = expert.make_sim(robot)
        self.sampler = make_sampler(profile.sampler, IKSolver(robot, expert.ik))
        self.seed, self.profile = seed, profile

    def episode(self, index: int):
        p = self.profile
        return make_episode(
            self.robot, self.sampler, self.seed, index, p.initial, p.init_margin, p.init_velocity,
            task=p.task, steps=p.steps, dt=self.spec.control_period,
        )  # fmt: skip

    def preflight(self, index: int) -> None:
        """Episode ``index``'s target (a region this arm cannot reach fails here) and the expert's
        first decision at its start (a user's controller that decides nothing usable fails here),
        before any file exists."""
        preflight(self.spec, self.robot, self.episode(index), self.expert, self.sim)

    def make(self, index: int) -> tuple[int, EpisodeRecord | None, dict]:
        """Episode ``index``: its record (``None`` when the profile drops it) and a summary
        (final error, stop reason and detail, target draws and rejections by reason)."""
        p = self.profile
        try:
            spec = self.episode(index)
        except UnreachableTargetError as exc:
            if p.task.is_reach:
                raise  # the sampler's region: as it always was
            return index, None, refused_summary(exc)  # this episode's reference: skipped with the reason
        noise = None
        if p.dart_noise > 0:
            noise = episode_rng(self.seed, index, DART_STREAM).normal(0.0, p.dart_noise, (p.steps, self.robot.n))
        sim = self.sim
        if not self.perturbation.is_none:
            sim = make_plant(self.spec, self.robot, self.perturbation, self.seed, index, DATA_STREAM)
        traj = run_expert_episode(
            self.expert,
            sim,
            spec.target.position,
            spec.q0,
            spec.qd0,
            p.steps,
            p.stop_tol,
            ik=spec.target.ik,
            executed_noise=noise,
            reference=spec.target.reference,
        )
        summary = {
            "final_error": traj.final_error,
            "stop_reason": traj.stop_reason,
            "stop_detail": traj.stop_detail,
            "stop_step": -1 if traj.stop_step is None else int(traj.stop_step),
            "target_draws": spec.target.draws,
            **{f"target_rejected_{k}": int(spec.target.rejected.get(k, 0)) for k in REJECT_REASONS},
            **pairs_attr(spec.target.rejected_pairs),
        }
        if not traj.reached and not p.keep_failed:
            return index, None, summary
        rec = EpisodeRecord(
            index=index,
            states=traj.states,
            targets=traj.targets,
            actions=traj.actions,
            torques=traj.torques,
            ee_pos=traj.ee_pos,
            valid=traj.solved.copy(),
            solve_time=traj.solve_time_s,
            saturated=traj.saturated,
            q_target=traj.ik.q,
            reference=spec.target.reference,
            disturbance=traj.disturbance,  # the offset-free expert's estimates; None otherwise
            predicted=traj.predicted,  # its MPC's start states when it assumes a delay; None otherwise
            attrs={
                "seed": self.seed,
                "ik_residual": traj.ik.residual,
                "ik_converged": traj.ik.converged,
                "reached": traj.reached,
                "final_error": traj.final_error,
                "unstable": traj.unstable,
                "q0": spec.q0,
                "qd0": spec.qd0,
                **{k: v for k, v in summary.items() if k != "final_error"},
            },
        )
        return index, rec, summary


def refused_summary(exc: Exception) -> dict:
    """The summary of an episode whose moving reference was refused (no feasible draw): skipped,
    with the refusal as its reason (the run goes on; the preflight still fails on the first one)."""
    return {
        "final_error": float("nan"),
        "stop_reason": REFUSED,
        "stop_detail": str(exc),
        "stop_step": -1,
        "refused": True,
    }


# the stop reason of an episode whose moving reference had no feasible draw (core/task.py)
REFUSED = "reference_refused"
_WORKER: EpisodeMaker | None = None


def _init_worker(*args) -> None:
    global _WORKER
    _WORKER = EpisodeMaker(*args)


def _make_in_worker(index: int):
    assert _WORKER is not None
    return _WORKER.make(index)


# ---------------------------------------------------------------------- a run
@dataclass
class Progress:
    done: int
    total: int
    samples: int
    failures: int  # episodes that never reached 2 cm (kept or skipped)
    elapsed_s: float
    reasons: dict[str, int] = field(default_factory=dict)  # episodes ending >= 1 cm away, by stop reason


@dataclass
class GenerateResult:
    path: Path
    written: int
    skipped: int
    already_done: int
    samples: int
    failures: int
    elapsed_s: float
    # episodes of this run that ended 1 cm or more from their target, by stop reason (core/stall.py)
    reasons: dict[str, int] = field(default_factory=dict)
    # target draws of this run: kept, rejected, rejection rate and rejections by reason
    target_rejection: dict = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.elapsed_s if self.elapsed_s > 0 else 0.0


def run_expert(prof: Profile, expert: ExpertSpecProtocol | None) -> ExpertSpecProtocol:
    """The expert of a run: the one given, else the profile's (:data:`PROFILE_EXPERTS`)."""
    return expert or PROFILE_EXPERTS.get(prof.name, ExpertSpec())


def run_header(
    robot: Robot, prof: Profile, spec: ExpertSpecProtocol, seed: int, episodes: int, shard: tuple[int, int],
    perturbation: PerturbationSpec = NONE,
) -> dict:  # fmt: skip
    """The header of the file a run writes (and that a resumed file must share, ``resume_mismatch``)."""
    return dataset_header(
        robot,
        spec,
        seed=seed,
        origin=prof.origin,
        profile=prof.name,
        profile_params=prof.to_json(),
        episodes_planned=episodes,
        shard=f"{shard[0]}/{shard[1]}",
        perturbation=perturbation,
        task=prof.task,
    )


def check_task_expert(task: TaskSpec, spec: ExpertSpecProtocol) -> None:
    """A moving task needs an expert that tracks a reference: the linear expert's fast MPC (its
    Opti variants refuse one when reset) or a user's controller (it gets ``target.reference`` and
    ``sim.step_index``); the NMPC aims at one fixed target and is refused here, before any work."""
    if not task.is_reach and spec.to_dict().get("kind") == "nmpc":
        raise InputError(
            f"--task {task.label}: the NMPC expert does not track a moving reference; use the linear expert"
            " (--expert linear, --mpc fast)"
        )


def generate(
    out: str | Path,
    episodes: int,
    seed: int,
    robot: Robot,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    resume: bool = False,
    profile: Profile | str = DEFAULT_PROFILE,
    expert: ExpertSpecProtocol | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    perturbation: PerturbationSpec = NONE,
) -> GenerateResult:
    """Generate (or complete, with ``resume``) a dataset file.

    Args:
        out: HDF5 file to write.
        episodes: total episodes of the run (all shards together).
        seed: run seed.
        robot: the arm.
        workers: worker processes (1 runs in this process).
        shard: ``(I, N)``: this file holds the I-th of N contiguous blocks of episode indices.
        resume: complete an existing file (its header must match this run).
        profile: episode profile or its name (``"paper"``, ``"coverage"``).
        expert: the plant and the expert (any kind: linear, NMPC, a user's controller); the
            profile's linear expert (:data:`PROFILE_EXPERTS`) when ``None``.
        on_progress: called after every episode.
        perturbation: the plant each episode runs on, drawn per episode from ``(seed, index)``
            (domain randomisation; recorded in the header); ``none``: the nominal plant.
    """
    prof = PROFILES[profile] if isinstance(profile, str) else profile
    spec = run_expert(prof, expert)
    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    if prof.steps < 1:
        raise InputError(f"--steps must be >= 1, got {prof.steps}")
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if not prof.dart_noise >= 0:
        raise InputError(f"--dart-noise must be >= 0, got {prof.dart_noise}")
    check_task_expert(prof.task, spec)
    indices = shard_range(episodes, shard)
    probe = EpisodeMaker(robot, seed, prof, spec, perturbation)
    if len(indices):  # pre-flight: the region and the expert's first decision, before any file exists
        probe.preflight(indices[0])
    header = run_header(robot, prof, spec, seed, episodes, shard, perturbation)
    t0 = time.perf_counter()
    with DatasetWriter(out, header, resume=resume) as writer:
        done = writer.done_indices()
        todo = [i for i in indices if i not in done]
        written = skipped = samples = failures = 0
        stops: list[str] = []
        draws: list[tuple[int, dict[str, int]]] = []

        def consume(index: int, rec: EpisodeRecord | None, summary: dict) -> None:
            nonlocal written, skipped, samples, failures
            refused = summary.get("refused", False)
            if rec is None:
                why = summary["stop_reason"] or "timeout"
                detail = f": {summary['stop_detail']}" if summary["stop_detail"] else ""
                extra = {k: v for k, v in summary.items() if k not in ("final_error", "refused")}
                text = summary["stop_detail"] if refused else f"did not reach 2 cm ({why}{detail})"
                writer.write_skipped(index, summary["final_error"], text, extra)
                skipped += 1
                failures += int(not refused)
            else:
                writer.write_episode(rec)
                written += 1
                samples += len(rec)
                failures += int(not rec.attrs["reached"])
            stops.append(summary["stop_reason"])
            if not refused:  # a refused reference's draws are in its reason, not in the target statistics
                rejected = {k: summary[f"target_rejected_{k}"] for k in REJECT_REASONS}
                draws.append((summary["target_draws"], rejected, read_pairs_attr(summary)))
            if on_progress is not None:
                n_done = written + skipped
                on_progress(
                    Progress(n_done, len(todo), samples, failures, time.perf_counter() - t0, count_reasons(stops))
                )

        if workers <= 1 or len(todo) <= 1:
            for i in todo:
                consume(*probe.make(i))
        else:
            with make_pool(workers, _init_worker, (robot, seed, prof, spec, perturbation)) as pool:
                for result in pool.imap(_make_in_worker, todo, chunksize=1):
                    consume(*result)
        writer.finish()
    return GenerateResult(
        path=Path(out),
        written=written,
        skipped=skipped,
        already_done=len(done & set(indices)),
        samples=samples,
        failures=failures,
        elapsed_s=time.perf_counter() - t0,
        reasons=count_reasons(stops),
        target_rejection=rejection_summary(draws),
    )


def parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError as exc:
        raise InputError(f"--shard must look like I/N (e.g. 0/4), got {text!r}") from exc
    shard_range(1, (i, n))
    return i, n
