"""Closed-loop runs of the expert on seeded episodes (paper protocol and others).

This is the expert's side of evaluation used by the benchmark and the demo; the shared policy
evaluator of the evaluation issue builds on the same episode specs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mpc_clone.core.episodes import make_episode
from mpc_clone.core.expert import Expert, Trajectory, run_expert_episode
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import DEFAULT_ACTUATION, ArmSim
from mpc_clone.core.targets import make_sampler

TOLERANCES = (0.01, 0.02, 0.03, 0.05)


@dataclass
class ExpertRunSummary:
    actuation: str
    episodes: int
    steps: int
    seed: int
    success_rate: dict[str, float]  # tolerance (m, as a string) -> fraction, final error
    first_passage_rate: dict[str, float]
    mean_final_error_m: float
    solve_time_s: np.ndarray = field(repr=False)
    saturation_fraction: float = 0.0
    unsolved_steps: int = 0
    wall_time_s: float = 0.0
    final_errors: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


def run_expert(
    robot: Robot,
    episodes: int,
    seed: int,
    steps: int = 150,
    actuation: str = DEFAULT_ACTUATION,
    initial: str = "zero",
    sampler: str = "auto",
    control_period: float = 0.05,
    on_episode: Callable[[int, Trajectory], None] | None = None,
) -> ExpertRunSummary:
    """Run the expert on episodes ``0..episodes-1`` of ``seed``; final error after the last step."""
    expert = Expert(robot)
    sim = ArmSim(robot, actuation, control_period)
    samp = make_sampler(sampler, expert.ik)
    finals, firsts, solve_times = [], [], []
    saturated, unsolved, total_steps = 0, 0, 0
    t0 = time.perf_counter()
    for i in range(episodes):
        spec = make_episode(robot, samp, seed, i, initial=initial)
        traj = run_expert_episode(expert, sim, spec.target.position, spec.q0, spec.qd0, steps, ik=spec.target.ik)
        errors = np.linalg.norm(traj.ee_pos - spec.target.position, axis=1)
        finals.append(traj.final_error)
        firsts.append(min(float(errors.min(initial=np.inf)), traj.final_error))
        solve_times.append(traj.solve_time_s)
        saturated += int(traj.saturated.sum())
        unsolved += int((~traj.solved).sum())
        total_steps += len(traj)
        if on_episode is not None:
            on_episode(i, traj)
    finals_a, firsts_a = np.array(finals), np.array(firsts)
    substeps = sim.substeps * robot.n * max(total_steps, 1)
    return ExpertRunSummary(
        actuation=actuation,
        episodes=episodes,
        steps=steps,
        seed=seed,
        success_rate={str(t): float(np.mean(finals_a < t)) for t in TOLERANCES},
        first_passage_rate={str(t): float(np.mean(firsts_a < t)) for t in TOLERANCES},
        mean_final_error_m=float(finals_a.mean()),
        solve_time_s=np.concatenate(solve_times),
        saturation_fraction=saturated / substeps,
        unsolved_steps=unsolved,
        wall_time_s=time.perf_counter() - t0,
        final_errors=finals_a,
    )
