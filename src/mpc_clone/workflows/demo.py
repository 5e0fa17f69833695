"""`mpc-clone demo`: the main job. First version: the expert in closed loop against the paper."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from mpc_clone.core.expert_eval import TOLERANCES, run_expert
from mpc_clone.core.robot import Robot
from mpc_clone.workflows.benchmark_expert import percentiles_us


def run_demo(robot: Robot, episodes: int, seed: int, actuation: str, console: Console) -> None:
    console.rule("[bold]mpc-clone demo: IK + MPC expert, paper protocol")
    console.print(f"robot: {robot}\nactuation: {actuation}, episodes: {episodes}, seed: {seed}")
    with Progress(
        TextColumn("expert episodes"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    ) as progress:
        task = progress.add_task("run", total=episodes)
        summary = run_expert(robot, episodes, seed, actuation=actuation, on_episode=lambda i, t: progress.advance(task))
    lat = percentiles_us(summary.solve_time_s)
    table = Table(title="Expert vs the paper's expert (SPEC §4)")
    table.add_column("controller")
    for t in TOLERANCES:
        table.add_column(f"success {t * 100:.0f} cm", justify="right")
    table.add_column("mean final error", justify="right")
    table.add_column("MPC latency p50 / mean", justify="right")
    table.add_row(
        f"this expert ({actuation})",
        *(f"{100 * summary.success_rate[str(t)]:.1f} %" for t in TOLERANCES),
        f"{100 * summary.mean_final_error_m:.2f} cm",
        f"{lat['p50'] / 1000:.3f} / {lat['mean'] / 1000:.3f} ms",
    )
    table.add_row("paper's MPC expert", "—", "90.3 %", "94.5 %", "99.5 %", "2.08 cm", "— / 3.16 ms")
    console.print(table)
    console.print(f"wall time: {summary.wall_time_s:.1f} s")
