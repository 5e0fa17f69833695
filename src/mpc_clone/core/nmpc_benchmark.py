"""Closed-loop success and solve time of the NMPC expert beside the linear expert, same episodes.

``python -m mpc_clone.core.nmpc_benchmark --episodes 100`` runs the paper protocol (start at
home, 150 steps, the evaluation episodes of seed 0 that ``mpc-clone evaluate`` runs, built by
:func:`mpc_clone.core.evaluation.rollout.specs_for`) with the NMPC expert and then the linear
IK + MPC expert(s) in this one process, and prints for each: success at 0.5 / 1 / 2 cm (final
error), mean final error, per-step solve time p50 / p99 (wall and CPU time of this process),
clamped physics substeps and seconds per episode. Run it with ``OMP_NUM_THREADS=1`` for one
thread (IPOPT with MUMPS is single-threaded; the linear expert's OSQP too).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from mpc_clone.core.episodes import EpisodeSpec
from mpc_clone.core.evaluation.config import EvalConfig
from mpc_clone.core.evaluation.rollout import specs_for
from mpc_clone.core.expert import ExpertSpec, run_expert_episode
from mpc_clone.core.nmpc import NMPC_ACTUATIONS, NMPC_SOLVERS, NMPCParams
from mpc_clone.core.nmpc_expert import NMPCExpertSpec
from mpc_clone.core.robot import Robot, asset_path

TOLERANCES = (0.005, 0.01, 0.02)
ROBOTS = {"paper": None, "arm7dof": "arm7dof_table.xml"}


@dataclass
class Measured:
    name: str
    final_errors: np.ndarray  # (E,) m
    solve_wall_s: np.ndarray  # (E * T,) per decision
    solve_cpu_s: np.ndarray
    unsolved: int
    clamped_fraction: float  # clamped (joint, substep) pairs / all
    seconds_per_episode: float
    iterations: float  # mean solver iterations per decision (nan: not reported)
    reasons: dict[str, int]  # why episodes ended outside 1 cm (core/stall.py), counted

    def success(self, tol: float) -> float:
        return float(np.mean(self.final_errors < tol))

    def row(self) -> str:
        ok = " ".join(f"{100 * self.success(t):6.1f}" for t in TOLERANCES)
        w50, w99 = (1e3 * np.percentile(self.solve_wall_s, q) for q in (50, 99))
        c50, c99 = (1e3 * np.percentile(self.solve_cpu_s, q) for q in (50, 99))
        return (
            f"{self.name:<28} {ok}  {100 * np.mean(self.final_errors):7.3f}  {w50:8.3f} {w99:8.3f}"
            f"  {c50:8.3f} {c99:8.3f}  {self.unsolved:5d}  {100 * self.clamped_fraction:6.2f}"
            f"  {self.seconds_per_episode:7.2f}  {self.iterations:5.1f}  "
            + (" ".join(f"{k}:{v}" for k, v in sorted(self.reasons.items())) or "-")
        )


HEADER = (
    f"{'expert':<28} {'<0.5cm':>6} {'<1cm':>6} {'<2cm':>6}  {'mean cm':>7}  {'wall p50':>8} {'p99 ms':>8}"
    f"  {'cpu p50':>8} {'p99 ms':>8}  {'fail':>5}  {'clamp%':>6}  {'s/ep':>7}  {'iters':>5}  misses"
)


class _CpuTimed:
    """Wraps an expert's ``act`` to record the CPU time of each decision beside its wall time."""

    def __init__(self, expert):
        self.expert, self.robot, self.cpu, self.iterations = expert, expert.robot, [], []

    def reset(self, target):
        return self.expert.reset(target)

    def act(self, sim):
        t0 = time.process_time()
        dec = self.expert.act(sim)
        self.cpu.append(time.process_time() - t0)
        last = getattr(self.expert, "last", None)
        self.iterations.append(last.iterations if last is not None else np.nan)
        return dec


def measure(
    name: str,
    make_expert: Callable[[], object],
    make_sim: Callable[[], object],
    specs: Sequence[EpisodeSpec],
    steps: int,
    substeps: int,
    n: int,
) -> Measured:
    """Run ``specs`` with one expert (built once, reset per episode) and collect the figures."""
    expert = _CpuTimed(make_expert())
    sim = make_sim()
    errors, wall, unsolved, clamped = [], [], 0, 0
    reasons: dict[str, int] = {}
    t0 = time.perf_counter()
    for spec in specs:
        traj = run_expert_episode(
            expert, sim, spec.target.position, spec.q0, spec.qd0, steps=steps, ik=spec.target.ik, stall=None
        )
        errors.append(traj.final_error)
        wall.append(traj.solve_time_s)
        unsolved += int(np.sum(~traj.solved))
        clamped += int(np.sum(traj.saturated))
        if traj.stop_reason:
            reasons[traj.stop_reason] = reasons.get(traj.stop_reason, 0) + 1
    elapsed = time.perf_counter() - t0
    total = len(specs) * steps * substeps * n
    iters = float(np.mean(expert.iterations)) if expert.iterations and not np.isnan(expert.iterations[0]) else np.nan
    return Measured(name, np.array(errors), np.concatenate(wall), np.array(expert.cpu), unsolved,
                    clamped / total, elapsed / len(specs), iters, reasons)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mpc_clone.core.nmpc_benchmark", description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--robot", choices=sorted(ROBOTS), default="paper")
    ap.add_argument("--solver", choices=NMPC_SOLVERS, default=NMPCParams.solver)
    ap.add_argument("--actuation", choices=NMPC_ACTUATIONS, default=NMPCParams.actuation)
    ap.add_argument("--degree", type=int, default=NMPCParams.degree)
    ap.add_argument("--horizon", type=int, default=NMPCParams.horizon)
    ap.add_argument("--tol", type=float, default=NMPCParams.tol)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="any NMPCParams field")
    ap.add_argument("--no-linear", action="store_true", help="skip the linear experts")
    ap.add_argument("--no-nmpc", action="store_true", help="skip the NMPC")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.steps < 1:
        ap.error("--episodes and --steps must be >= 1")
    asset = ROBOTS[args.robot]
    robot = Robot(asset_path(asset)) if asset else Robot()
    cfg = EvalConfig(episodes=args.episodes, steps=args.steps, seed=args.seed, protocol="paper")
    specs, _ = specs_for(robot, cfg, range(args.episodes))
    extra = {}
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in NMPCParams.__dataclass_fields__:
            ap.error(f"--set: NMPCParams has no field {key!r}")
        extra[key] = type(getattr(NMPCParams(), key))(value)
    params = replace(NMPCParams(), solver=args.solver, actuation=args.actuation, degree=args.degree,
                     horizon=args.horizon, tol=args.tol, **extra)  # fmt: skip
    nmpc = NMPCExpertSpec(nmpc=params)
    print(f"{robot!r}: {args.episodes} paper-protocol episodes of seed {args.seed}, {args.steps} steps", flush=True)
    print(HEADER, flush=True)
    runs: list[tuple[str, Callable, Callable, int]] = []
    if not args.no_nmpc:
        degree = "" if args.actuation == "computed_torque" else f" d{args.degree}"
        name = f"nmpc {args.solver} {args.actuation}{degree}"
        runs.append((name, lambda: nmpc.make_expert(robot), lambda: nmpc.make_sim(robot), 0))
    if not args.no_linear:
        for act in ("computed_torque", "bias"):
            lin = ExpertSpec(actuation=act)
            runs.append((f"linear {act}", lambda s=lin: s.make_expert(robot), lambda s=lin: s.make_sim(robot), 0))
    for name, make_expert, make_sim, _ in runs:
        substeps = make_sim().substeps
        print(measure(name, make_expert, make_sim, specs, args.steps, substeps, robot.n).row(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
