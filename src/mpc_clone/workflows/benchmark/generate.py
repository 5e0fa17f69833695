"""`mpc-clone benchmark generate`: labelled samples/s of data generation (simulation and HDF5
writing included) for 1 and 2 workers, our MPC against the paper's as it ran, side by side."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.generation import generate
from mpc_clone.core.robot import Robot
from mpc_clone.workflows import options


def add_arguments(p: argparse.ArgumentParser) -> None:
    options.add_robot_arguments(p)
    p.add_argument("--episodes", type=int, default=40, help="episodes per measured run")
    p.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace, console: Console) -> None:
    options.at_least(args.episodes, 1, "--episodes")
    options.seed(args.seed)
    bench_generate(console, options.robot_from_args(args), args.episodes, args.seed)


def bench_generate(console: Console, robot: Robot, episodes: int, seed: int) -> dict[str, float]:
    """Labelled samples/s, simulation and HDF5 writing included: our pipeline vs the same pipeline
    with the paper's MPC as it ran (``Opti("conic")``, box bounds, OSQP defaults)."""
    rates: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mpc in ("fast", "paper"):
            for workers in (1, 2):
                out = Path(tmp) / f"{mpc}-{workers}.h5"
                res = generate(out, episodes, seed, robot, workers=workers, expert=ExpertSpec(mpc_impl=mpc))
                rates[f"{mpc}/{workers}"] = res.samples_per_s
    table = Table(title=f"Labelled samples/s, simulation included ({episodes} coverage episodes per run)")
    table.add_column("pipeline")
    table.add_column("1 worker", justify="right")
    table.add_column("2 workers", justify="right")
    table.add_row("fast MPC (CasADi-built QP + OSQP)", f"{rates['fast/1']:.0f}", f"{rates['fast/2']:.0f}")
    table.add_row("the paper's MPC: Opti('conic'), OSQP defaults", f"{rates['paper/1']:.0f}", f"{rates['paper/2']:.0f}")
    table.add_row(
        "ratio ours / paper's",
        f"{rates['fast/1'] / rates['paper/1']:.2f}x",
        f"{rates['fast/2'] / rates['paper/2']:.2f}x",
    )
    console.print(table)
    paper_size = 1715 * 150 / rates["fast/2"]
    console.print(f"a paper-size set (1,715 episodes x 150 steps) takes about {paper_size:.0f} s with 2 workers")
    return rates
