"""`mpc-clone benchmark expert`: MPC solve latency (fast vs paper-style) and expert success.

Everything runs in one process on one thread. The latency part replays the exact QPs met in real
closed-loop episodes through every MPC implementation, side by side: ours (torque rows, OSQP
1e-7), ours on box bounds only, the paper's formulation as it ran (box bounds only, OSQP's
default tolerances 1e-3) and a strict reference (torque rows, 1e-9, polishing). The headline
ratio is the paper's MPC as it ran over ours. The success part runs the paper protocol (q = 0
start, 150 control steps, final error after the last step) for each actuation mode on the same
seeded targets.

``--expert nmpc`` (or a user's controller, ``--expert package.module:factory``) adds that expert
beside the linear one, on the first ``--expert-episodes`` of the same episodes: success, mean
final error and its time per decision (wall and CPU of this process, p50 / p99), with the linear
expert on the same plant and on its default one (:func:`mpc_clone.core.nmpc_benchmark.measure`).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from mpc_clone import paper
from mpc_clone.core.evaluation import TOLERANCES, EvalConfig, evaluate, expert_factory, specs_for
from mpc_clone.core.evaluation.latency import percentiles
from mpc_clone.core.expert import Expert, ExpertSpec, run_expert_episode
from mpc_clone.core.mpc import LinearMPC
from mpc_clone.core.mpc_reference import ReferenceMPC
from mpc_clone.core.nmpc_benchmark import HEADER, Measured, measure
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION
from mpc_clone.workflows import options


def add_arguments(p: argparse.ArgumentParser) -> None:
    options.add_robot_arguments(p)
    p.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per actuation mode")
    p.add_argument("--latency-episodes", type=int, default=10, help="episodes whose QPs are replayed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--actuation", choices=ACTUATION_MODES, default=DEFAULT_ACTUATION)
    options.add_expert_arguments(p)
    p.add_argument("--expert-episodes", type=int, default=20, help="episodes of --expert beside the linear expert")


def run(args: argparse.Namespace, console) -> None:
    options.at_least(args.episodes, 1, "--episodes")
    options.at_least(args.latency_episodes, 1, "--latency-episodes")
    options.at_least(args.expert_episodes, 1, "--expert-episodes")
    options.seed(args.seed)
    robot = options.robot_from_args(args)
    other = options.expert_from_args(args) if args.expert not in (None, "linear") else None
    bench = bench_expert(robot, args.episodes, args.latency_episodes, args.seed, args.actuation)
    render_expert_benchmark(bench, console)
    if other is not None:
        rows = bench_beside(robot, other, args.expert_episodes, args.seed)
        console.print(f"{other.label} beside the linear expert: {args.expert_episodes} paper-protocol episodes of"
                      f" seed {args.seed}, 150 steps, one process", markup=False)  # fmt: skip
        console.print("\n".join([HEADER, *(r.row() for r in rows)]), markup=False, highlight=False)


def bench_beside(robot: Robot, spec, episodes: int, seed: int = 0) -> list[Measured]:
    """``spec``'s closed-loop success and time per decision beside the linear expert's on its plant
    and on the linear expert's default plant, on the same paper-protocol episodes."""
    cfg = EvalConfig(episodes=episodes, seed=seed, expert=spec)
    specs, _ = specs_for(robot, cfg, range(episodes))
    name = spec.label if len(spec.label) <= 28 else "…" + spec.label[-27:]  # the table's column
    runs = [(name, spec)]
    for mode in dict.fromkeys((spec.actuation, DEFAULT_ACTUATION)):
        runs.append((f"linear MPC, {mode}", ExpertSpec(actuation=mode)))
    out = []
    for name, s in runs:
        sim = s.make_sim(robot)
        out.append(measure(name, lambda s=s: s.make_expert(robot), lambda s=s: s.make_sim(robot), specs, cfg.steps,
                           sim.substeps, robot.n))  # fmt: skip
    return out


class _RecordingMPC:
    """Delegates to a LinearMPC and keeps every problem it was asked to solve."""

    def __init__(self, inner: LinearMPC):
        self.inner = inner
        self.problems: list[tuple | None] = []  # None marks an episode boundary

    def reset(self) -> None:
        self.problems.append(None)
        self.inner.reset()

    def solve(self, *args):
        self.problems.append(tuple(None if a is None else np.array(a, copy=True) for a in args))
        return self.inner.solve(*args)


def record_problems(robot: Robot, episodes: int, seed: int, spec: ExpertSpec) -> list[tuple | None]:
    """Every QP the expert meets in ``episodes`` paper-protocol episodes (None between episodes)."""
    rec = _RecordingMPC(LinearMPC(robot.n, spec.mpc))
    expert = Expert(robot, spec.ik, spec.mpc, mpc=rec, torque_constraint=spec.torque_constraint)
    sim = spec.make_sim(robot)
    cfg = EvalConfig(episodes=episodes, seed=seed, expert=spec)
    specs, _ = specs_for(robot, cfg, range(episodes))
    for ep in specs:
        run_expert_episode(expert, sim, ep.target.position, ep.q0, ep.qd0, cfg.steps, ik=ep.target.ik)
    return rec.problems


def box_only(problems: list[tuple | None]) -> list[tuple | None]:
    """The same states and references without the torque rows: the paper's constraint set."""
    return [None if p is None else p[:2] for p in problems]


def replay(mpc, problems: list[tuple | None]) -> tuple[np.ndarray, np.ndarray]:
    """Solve every recorded problem; returns (wall seconds per solve, first controls)."""
    times, firsts = [], []
    for prob in problems:
        if prob is None:
            mpc.reset()
            continue
        t0 = time.perf_counter()
        sol = mpc.solve(*prob)
        times.append(time.perf_counter() - t0)
        firsts.append(sol.u)
    return np.array(times), np.array(firsts)


@dataclass
class ExpertBenchmark:
    latency_us: dict[str, dict[str, float]]  # row label -> percentiles
    solves: int
    max_control_diff: float  # fast vs strict reference, same problems
    paper_control_diff: float  # fast box-only vs the paper's settings, same problems
    success: dict[str, dict]  # actuation mode -> evaluator summary

    @property
    def ratio_p50(self) -> float:
        """The paper's MPC as it ran (formulation and settings) over ours, at p50."""
        return self.latency_us[PAPER_ROW]["p50"] / self.latency_us[FAST_ROW]["p50"]


FAST_ROW = "fast: condensed QP, torque rows, OSQP 1e-7, warm start (ours)"
FAST_BOX_ROW = "fast, box bounds only (the paper's constraint set)"
PAPER_ROW = "paper: Opti('conic'), box bounds only, OSQP defaults (1e-3)"
STRICT_ROW = "reference: Opti('conic'), torque rows, OSQP 1e-9 + polish"


def bench_expert(
    robot: Robot,
    episodes: int = 200,
    latency_episodes: int = 10,
    seed: int = 0,
    actuation: str = DEFAULT_ACTUATION,
) -> ExpertBenchmark:
    spec = ExpertSpec(actuation=actuation)
    problems = record_problems(robot, latency_episodes, seed, spec)
    boxed = box_only(problems)
    runs = {
        FAST_ROW: (lambda: LinearMPC(robot.n, spec.mpc), problems),
        FAST_BOX_ROW: (lambda: LinearMPC(robot.n, spec.mpc), boxed),
        PAPER_ROW: (lambda: ReferenceMPC(robot.n, spec.mpc, settings="paper"), boxed),
        STRICT_ROW: (lambda: ReferenceMPC(robot.n, spec.mpc, settings="strict"), problems),
    }
    for make, probs in runs.values():  # warm-up every implementation before timing any
        replay(make(), probs[:20])
    times, firsts = {}, {}
    for label, (make, probs) in runs.items():  # side by side, same process, same problems
        times[label], firsts[label] = replay(make(), probs)
    success = {}
    for mode in ACTUATION_MODES:  # one process: the shared evaluator, in this process
        cfg = EvalConfig(episodes=episodes, seed=seed, expert=ExpertSpec(actuation=mode), workers=1)
        summary = evaluate(robot, expert_factory(cfg.expert), cfg, "expert", latency_decisions=0).summary
        substeps = max(1, round(cfg.control_period / robot.timestep))
        summary["clamped_fraction"] = summary["saturated_substeps"] / (episodes * cfg.steps * substeps * robot.n)
        success[mode] = summary
    return ExpertBenchmark(
        latency_us={label: percentiles(t) for label, t in times.items()},
        solves=len(times[FAST_ROW]),
        max_control_diff=float(np.abs(firsts[FAST_ROW] - firsts[STRICT_ROW]).max()),
        paper_control_diff=float(np.abs(firsts[FAST_BOX_ROW] - firsts[PAPER_ROW]).max()),
        success=success,
    )


def render_expert_benchmark(b: ExpertBenchmark, console) -> None:
    from rich.table import Table

    lat = Table(title=f"MPC solve latency per control step ({b.solves} QPs from real episodes, 1 thread)")
    for col in ("MPC", "p50 µs", "p95 µs", "p99 µs", "mean µs", "p50 / ours"):
        lat.add_column(col, justify="right" if col != "MPC" else "left")
    ours = b.latency_us[FAST_ROW]["p50"]
    for name, s in b.latency_us.items():
        lat.add_row(name, *(f"{s[k]:.0f}" for k in ("p50", "p95", "p99", "mean")), f"{s['p50'] / ours:.2f}x")
    lat.add_row(
        "paper's reported MPC (time.time(), its machine)", "", "", "", f"{paper.EXPERT.latency_mean_us:.0f}", ""
    )
    console.print(lat)
    console.print(
        f"the paper's MPC as it ran / ours at p50: [bold]{b.ratio_p50:.1f}x[/bold]; max |u| difference:"
        f" ours vs strict reference {b.max_control_diff:.1e}, box-only fast vs the paper's settings"
        f" {b.paper_control_diff:.1e} (OSQP's default 1e-3 tolerance)"
    )
    succ = Table(title="Expert closed-loop success, paper protocol (q=0 start, 150 steps, final error)")
    succ.add_column("actuation")
    for t in TOLERANCES:
        succ.add_column(f"{t * 100:g} cm", justify="right")
    for col in ("mean final error", "clamped substeps", "failed", "episodes"):
        succ.add_column(col, justify="right")
    for mode, s in b.success.items():
        succ.add_row(
            mode,
            *(f"{100 * s['success_rate'][str(t)]:.1f} %" for t in TOLERANCES),
            f"{100 * s['mean_final_error_m']:.2f} cm",
            f"{100 * s['clamped_fraction']:.2f} %",
            str(s["failed_episodes"]),
            str(s["episodes"]),
        )
    ref = paper.EXPERT
    succ.add_row(
        ref.label,
        *(f"{100 * ref.success[str(t)]:.1f} %" if str(t) in ref.success else "—" for t in TOLERANCES),
        f"{100 * ref.mean_final_error_m:.2f} cm",
        "—",
        "—",
        "1000",
    )
    console.print(succ)
