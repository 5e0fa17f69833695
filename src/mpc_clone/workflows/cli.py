"""The ``mpc-clone`` command: one entry point, one sub-command per job."""

from __future__ import annotations

import argparse
import os
import sys

# one thread for BLAS/OpenMP before numpy and friends load: latencies are per-thread figures
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from rich.console import Console  # noqa: E402

from mpc_clone.core.robot import Robot, RobotModelError  # noqa: E402
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION  # noqa: E402


def make_console() -> Console:
    """Rich console; logs and pipes get 160 columns instead of rich's 80 so tables stay readable."""
    console = Console()
    return console if console.is_terminal else Console(width=160)


def _robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, help="MJCF arm (default: the paper's 3-DOF arm)")
    p.add_argument("--site", default="ee_site", help="end-effector site name")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mpc-clone", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("benchmark", help="latency and throughput ratios, measured side by side")
    bench_sub = bench.add_subparsers(dest="what", required=True)
    be = bench_sub.add_parser("expert", help="MPC solve latency (fast vs paper-style) and expert success")
    _robot_args(be)
    be.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per actuation mode")
    be.add_argument("--latency-episodes", type=int, default=10, help="episodes whose QPs are replayed")
    be.add_argument("--seed", type=int, default=0)
    be.add_argument("--actuation", choices=ACTUATION_MODES, default=DEFAULT_ACTUATION)

    demo = sub.add_parser("demo", help="the main job (see README)")
    _robot_args(demo)
    demo.add_argument("--episodes", type=int, default=100)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--actuation", choices=ACTUATION_MODES, default=DEFAULT_ACTUATION)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    console = make_console()
    try:
        robot = Robot(args.robot, site=args.site) if hasattr(args, "robot") else None
        if args.command == "benchmark" and args.what == "expert":
            from mpc_clone.workflows.benchmark_expert import bench_expert, render_expert_benchmark

            render_expert_benchmark(
                bench_expert(robot, args.episodes, args.latency_episodes, args.seed, args.actuation), console
            )
        elif args.command == "demo":
            from mpc_clone.workflows.demo import run_demo

            run_demo(robot, args.episodes, args.seed, args.actuation, console)
    except RobotModelError as exc:
        console.print(f"[bold red]error:[/bold red] {exc}")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
