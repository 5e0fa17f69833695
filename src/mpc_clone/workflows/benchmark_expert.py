"""`mpc-clone benchmark expert`: MPC solve latency (fast vs paper-style) and expert success.

Everything runs in one process on one thread. The latency part replays the exact QPs met in real
closed-loop episodes through both MPC implementations, side by side, so the ratio compares equal
work. The success part runs the paper protocol (q = 0 start, 150 control steps, final error after
the last step) for each actuation mode on the same seeded targets.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mpc_clone import paper
from mpc_clone.core.evaluation import TOLERANCES, EvalConfig, ExpertController, episode_specs, evaluate
from mpc_clone.core.expert import Expert, run_expert_episode
from mpc_clone.core.mpc import LinearMPC
from mpc_clone.core.mpc_reference import ReferenceMPC
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION, ArmSim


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


def record_problems(robot: Robot, episodes: int, seed: int, actuation: str) -> list[tuple | None]:
    rec = _RecordingMPC(LinearMPC(robot.n))
    expert = Expert(robot, mpc=rec)
    sim = ArmSim(robot, actuation)
    specs, _ = episode_specs(robot, EvalConfig(episodes=episodes, seed=seed, actuation=actuation), range(episodes))
    for spec in specs:
        run_expert_episode(expert, sim, spec.target.position, spec.q0, spec.qd0, 150, ik=spec.target.ik)
    return rec.problems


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


def percentiles_us(times_s: np.ndarray) -> dict[str, float]:
    return {
        "p50": float(np.percentile(times_s, 50) * 1e6),
        "p95": float(np.percentile(times_s, 95) * 1e6),
        "p99": float(np.percentile(times_s, 99) * 1e6),
        "mean": float(times_s.mean() * 1e6),
    }


@dataclass
class ExpertBenchmark:
    fast_us: dict[str, float]
    reference_us: dict[str, float]
    solves: int
    max_control_diff: float
    success: dict[str, dict]  # actuation mode -> evaluator summary

    @property
    def ratio_p50(self) -> float:
        return self.reference_us["p50"] / self.fast_us["p50"]


def bench_expert(
    robot: Robot,
    episodes: int = 200,
    latency_episodes: int = 10,
    seed: int = 0,
    actuation: str = DEFAULT_ACTUATION,
) -> ExpertBenchmark:
    problems = record_problems(robot, latency_episodes, seed, actuation)
    # warm-up both, then measure side by side on the same problems
    warm = [p for p in problems[:20]]
    replay(LinearMPC(robot.n), warm)
    replay(ReferenceMPC(robot.n), warm)
    fast_t, fast_u = replay(LinearMPC(robot.n), problems)
    ref_t, ref_u = replay(ReferenceMPC(robot.n), problems)
    success = {}
    for mode in ACTUATION_MODES:  # one process: the shared evaluator, in this process
        cfg = EvalConfig(episodes=episodes, seed=seed, actuation=mode, workers=1)
        summary = evaluate(robot, ExpertController, cfg, "expert", latency_decisions=0).summary
        substeps = max(1, round(cfg.control_period / robot.timestep))
        summary["clamped_fraction"] = summary["saturated_substeps"] / (episodes * cfg.steps * substeps * robot.n)
        success[mode] = summary
    return ExpertBenchmark(
        fast_us=percentiles_us(fast_t),
        reference_us=percentiles_us(ref_t),
        solves=len(fast_t),
        max_control_diff=float(np.abs(fast_u - ref_u).max()),
        success=success,
    )


def render_expert_benchmark(b: ExpertBenchmark, console) -> None:
    from rich.table import Table

    lat = Table(title=f"MPC solve latency per control step ({b.solves} QPs from real episodes, 1 thread)")
    for col in ("MPC", "p50 µs", "p95 µs", "p99 µs", "mean µs"):
        lat.add_column(col, justify="right" if col != "MPC" else "left")
    for name, s in (
        ("fast (CasADi-built QP, OSQP warm start)", b.fast_us),
        ("paper-style Opti('conic')", b.reference_us),
    ):
        lat.add_row(name, *(f"{s[k]:.0f}" for k in ("p50", "p95", "p99", "mean")))
    lat.add_row("paper's reported MPC", "", "", "", f"{paper.EXPERT.latency_mean_us:.0f}")
    console.print(lat)
    console.print(
        f"speed-up at p50: [bold]{b.ratio_p50:.1f}x[/bold]  (max |u_fast - u_ref| = {b.max_control_diff:.2e})"
    )
    succ = Table(title="Expert closed-loop success, paper protocol (q=0 start, 150 steps, final error)")
    succ.add_column("actuation")
    for t in TOLERANCES:
        succ.add_column(f"{t * 100:.0f} cm", justify="right")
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
