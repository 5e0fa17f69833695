"""Seeded episode specifications: what episode ``i`` of a run with ``seed`` starts from and aims at.

Episode ``i`` depends only on ``(seed, stream, i)`` (a NumPy ``SeedSequence`` with spawn key
``(stream, i)``), so episodes can be made in any order, by any number of workers, and every
controller evaluated with the same seed sees the same targets and initial states. Data
generation draws from stream 0 and evaluation from stream 1, so evaluating with the seed the data
was made with does not replay the training targets.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpc_clone.core.robot import Robot
from mpc_clone.core.targets import Sampler, Target
from mpc_clone.core.task import REACH, TaskSpec

INITIAL_MODES = ("zero", "random")
# generation, evaluation, the random choices of mixture controllers (DAgger's beta), and the
# noise DART adds to the executed action
DATA_STREAM, EVAL_STREAM, MIXTURE_STREAM, DART_STREAM = 0, 1, 2, 3
# `mpc-clone certify`: its episodes (targets, starts) and the on-policy state it labels per episode.
# A stream of their own, which no other command draws from (4: relabel noise, 5: IK-training
# targets), so a certificate's episodes are fresh for any seed: never those of generation, DART,
# DAgger, the validation seed of model selection or any `evaluate` run
CERTIFY_STREAM, CERTIFY_STATE_STREAM = 21, 22
# random starts are redrawn (at most this often) while the arm would start in contact
MAX_START_DRAWS = 100


def episode_rng(seed: int, index: int, stream: int = DATA_STREAM) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(stream), int(index))))


@dataclass(frozen=True)
class EpisodeSpec:
    index: int
    seed: int
    target: Target
    q0: np.ndarray
    qd0: np.ndarray


def make_episode(
    robot: Robot,
    sampler: Sampler,
    seed: int,
    index: int,
    initial: str = "zero",
    init_margin: float = 0.1,
    init_velocity: float = 0.0,
    stream: int = DATA_STREAM,
    task: TaskSpec = REACH,
    steps: int = 150,
    dt: float = 0.05,
) -> EpisodeSpec:
    """Spec of episode ``index``.

    Args:
        robot: the arm.
        sampler: target sampler (deterministic in the generator it is given).
        seed: run seed.
        index: episode number.
        initial: ``"zero"`` (the paper: q = 0, qd = 0; the model's ``home`` keyframe when it has
            one) or ``"random"`` (uniform within the joint limits less ``init_margin`` of each
            range, redrawn while the arm would touch something, velocities uniform in
            +-``init_velocity``).
        init_margin: fraction of each joint range kept free at both ends for random starts.
        init_velocity: bound of random initial joint velocities in rad/s.
        stream: random stream (``DATA_STREAM`` for generation, ``EVAL_STREAM`` for evaluation).
        task: what the episode follows (:mod:`mpc_clone.core.task`); ``reach`` (the default)
            draws one target exactly as before tasks existed. A moving task's target carries its
            reference (``target.reference``), drawn for ``steps`` control steps of ``dt`` s.
    """
    if initial not in INITIAL_MODES:
        raise ValueError(f"initial must be one of {INITIAL_MODES}, got {initial!r}")
    rng = episode_rng(seed, index, stream)
    target = sampler.sample(rng) if task.is_reach else task.reference(sampler, rng, steps, dt)[0]
    if initial == "zero":
        q0, qd0 = robot.home.copy(), np.zeros(robot.n)
    else:
        span = robot.upper - robot.lower
        lo, hi = robot.lower + init_margin * span, robot.upper - init_margin * span
        q0 = rng.uniform(lo, hi)
        for _ in range(MAX_START_DRAWS):  # no draw at all on an arm that cannot collide
            if not robot.contacts_at(q0):
                break
            q0 = rng.uniform(lo, hi)
        qd0 = rng.uniform(-init_velocity, init_velocity, robot.n) if init_velocity > 0 else np.zeros(robot.n)
    return EpisodeSpec(index=index, seed=seed, target=target, q0=q0, qd0=qd0)


# evaluation protocols: how an evaluation episode starts
PROTOCOLS = {"paper": "zero", "random-start": "random"}


def episode_specs(
    robot: Robot,
    sampler: Sampler,
    seed: int,
    indices: Sequence[int],
    initial: str = "zero",
    stream: int = EVAL_STREAM,
    task: TaskSpec = REACH,
    steps: int = 150,
    dt: float = 0.05,
    **start: float,
) -> tuple[list[EpisodeSpec], float]:
    """Specs of the given episodes and the mean IK time per target in s (IK once per target).

    Args:
        robot: the arm.
        sampler: target sampler.
        seed: run seed.
        indices: episode numbers.
        initial: ``zero`` or ``random`` (see :func:`make_episode`).
        stream: random stream (evaluation by default).
        task, steps, dt: the episodes' task (see :func:`make_episode`).
        **start: ``init_margin`` / ``init_velocity`` of random starts.
    """
    t0 = time.perf_counter()
    specs = [
        make_episode(robot, sampler, seed, i, initial, stream=stream, task=task, steps=steps, dt=dt, **start)
        for i in indices
    ]
    return specs, (time.perf_counter() - t0) / max(len(specs), 1)
