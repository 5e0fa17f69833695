"""`mpc-clone generate`: expert demonstrations into HDF5, locally (worker processes, ``--shard``)
or on Ray (``--backend ray``: a directory of shard files written by Ray tasks).

Every flag and the output are checked before the first episode; Ctrl-C keeps the whole episodes
written so far and says how to complete them (``--resume``).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from mpc_clone.core.errors import InputError, Interrupted, MpcCloneError
from mpc_clone.core.expert import MPC_KINDS
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.generation import (
    DEFAULT_PROFILE,
    PROFILE_EXPERTS,
    PROFILES,
    GenerateResult,
    Profile,
    generate,
    parse_shard,
    shard_range,
)
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ACTUATION_MODES
from mpc_clone.core.targets import parse_region, reason_text
from mpc_clone.workflows import options

CONSTRAINTS = ("actuator", "paper")  # the MPC's constraint set: ours, or the paper's |u| <= 50 only


def add_arguments(p: argparse.ArgumentParser) -> None:
    options.add_robot_arguments(p)
    p.add_argument("--out", required=True, help="HDF5 file to write (a directory with --backend ray)")
    p.add_argument("--episodes", type=int, required=True, help="episodes of the whole run (all shards)")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--shard", default="0/1", help="I/N: write the I-th of N blocks of episodes")
    p.add_argument("--resume", action="store_true", help="complete an interrupted file")
    p.add_argument(
        "--profile",
        choices=sorted(PROFILES),
        default=DEFAULT_PROFILE,
        help="episodes and expert: 'paper' = q=0 starts, stop at 2 cm, reached only, bias actuation, the paper's"
        " |u|<=50 constraints (complete: reproduces the paper's data); 'coverage' = random starts, full 150 steps,"
        " every episode, computed_torque, labels inside the actuator limits",
    )
    options.add_expert_arguments(p)
    options.add_perturb_argument(p, "domain randomisation: each episode's plant (recorded in the header)")
    options.add_task_argument(p, "what each episode follows (its reference stored with it, the task in the header)")
    p.add_argument(
        "--actuation",
        choices=ACTUATION_MODES,
        default=None,
        help="the plant's actuation mode (the labels' units); default: the profile's, for --expert nmpc 'bias' (its"
        " nonlinear model)",
    )
    p.add_argument(
        "--constraints",
        choices=CONSTRAINTS,
        default=None,
        help="the linear MPC's constraint set: 'actuator' (applied torque within the limits) or 'paper' (|u|<=50"
        " only); default: the profile's",
    )
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (profile default 150)")
    p.add_argument("--init-margin", type=float, default=None, help="random starts: fraction of range kept free")
    p.add_argument("--init-velocity", type=float, default=None, help="random starts: |qd0| bound, rad/s")
    p.add_argument("--sampler", choices=("auto", "cylindrical", "joint"), default=None)
    options.add_region_argument(p)
    p.add_argument(
        "--dart-noise",
        type=float,
        default=None,
        help="DART: std of Gaussian noise on the executed action (action units); labels stay the clean MPC action",
    )
    p.add_argument(
        "--mpc",
        choices=MPC_KINDS,
        default=None,
        help="the linear MPC's implementation: 'fast' (condensed QP, ours, default), 'reference' (Opti('conic'),"
        " strict OSQP settings) or 'paper' (the paper's Opti('conic') as it ran)",
    )
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="'ray': the episodes split into Ray tasks, each writing one shard file into the directory --out"
        " (local Ray sized to the machine, or --address)",
    )
    p.add_argument("--address", default=None, help="Ray cluster address for --backend ray (default: local Ray)")
    p.add_argument("--tasks", type=int, default=None, help="--backend ray: shards/tasks (default 2 x cluster CPUs)")


def profile_from_args(args: argparse.Namespace) -> Profile:
    """The profile with the command line's overrides, every value checked."""
    if args.region:
        parse_region(args.region)  # a malformed region fails before any work
    overrides = {
        k: v
        for k, v in (
            ("steps", args.steps),
            ("init_margin", args.init_margin),
            ("init_velocity", args.init_velocity),
            ("sampler", args.region or args.sampler),
            ("dart_noise", args.dart_noise),
        )
        if v is not None
    }
    task = options.task_from_args(args)
    if not task.is_reach:
        overrides["task"] = task
    prof = replace(PROFILES[args.profile], **overrides)
    options.at_least(prof.steps, 1, "--steps")
    if not 0 <= prof.init_margin < 0.5:
        raise InputError(f"--init-margin must be in [0, 0.5), got {prof.init_margin}")
    options.non_negative(prof.init_velocity, "--init-velocity")
    options.non_negative(prof.dart_noise, "--dart-noise")
    return prof


def expert_from_args(args: argparse.Namespace) -> ExpertSpecProtocol:
    """The expert of the data (``--expert``, the profile's linear expert by default) with the
    command line's overrides; a user's controller is imported here (a wrong path fails first)."""
    linear = PROFILE_EXPERTS[args.profile]
    kind = args.expert or "linear"
    if kind != "linear":
        given = [flag for flag, v in (("--mpc", args.mpc), ("--constraints", args.constraints)) if v is not None]
        if given:
            raise InputError(f"{given[0]} sets the linear expert's MPC, not --expert {kind}")
    changes: dict = {}
    if args.mpc is not None:
        changes["mpc_impl"] = args.mpc
    if args.constraints is not None:
        changes["torque_constraint"] = args.constraints == "actuator"
    actuation = args.actuation
    if actuation is None and kind not in ("linear", "nmpc"):  # a user's controller: the profile's plant
        actuation = linear.actuation
    return options.expert_from_args(args, replace(linear, **changes), actuation)


def run(args: argparse.Namespace, console: Console) -> None:
    options.seed(args.seed)
    options.at_least(args.episodes, 1, "--episodes")
    options.at_least(args.workers, 1, "--workers")
    shard = parse_shard(args.shard)
    profile, expert = profile_from_args(args), expert_from_args(args)
    perturbation = options.perturbation_from_args(args)
    if args.backend == "ray":
        if args.tasks is not None:
            options.at_least(args.tasks, 1, "--tasks")
        out = Path(args.out)
        if out.suffix in (".h5", ".hdf5"):
            raise InputError(f"--backend ray writes a directory of shard files: --out {out} is a file name")
        options.writable_dir(out, "--out")
        robot = options.robot_from_args(args)
        options.report_contacts(console, robot)
        run_generate_ray(
            console, robot, out=out, episodes=args.episodes, seed=args.seed, tasks=args.tasks, resume=args.resume,
            profile=profile, expert=expert, address=args.address, perturbation=perturbation,
        )  # fmt: skip
        return
    hint = "" if args.resume else ": pass --resume to complete it, or choose another --out"
    out = options.writable_file(args.out, "--out", overwrite=args.resume, hint=hint)
    robot = options.robot_from_args(args)
    options.report_contacts(console, robot)
    run_generate(
        console, robot, out=out, episodes=args.episodes, seed=args.seed, workers=args.workers, shard=shard,
        resume=args.resume, profile=profile, expert=expert, perturbation=perturbation,
    )  # fmt: skip


def run_generate(console: Console, robot: Robot, **kwargs) -> GenerateResult:
    """:func:`~mpc_clone.core.generation.generate` with a progress bar and its summary lines; an
    interrupt ends with :class:`Interrupted` saying how many whole episodes the file keeps."""
    with Progress(
        TextColumn("[bold]generate"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]:>7.0f} samples/s"),
        TextColumn("failures {task.fields[failures]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
    ) as bar:
        task = bar.add_task("episodes", total=None, rate=0.0, failures=0)

        def on_progress(p) -> None:
            rate = p.samples / p.elapsed_s if p.elapsed_s > 0 else 0.0
            bar.update(task, total=p.total, completed=p.done, rate=rate, failures=p.failures)

        try:
            result = generate(robot=robot, on_progress=on_progress, **kwargs)
        except KeyboardInterrupt as exc:
            raise Interrupted(_kept(kwargs["out"], kwargs["episodes"], kwargs.get("shard", (0, 1)))) from exc
    console.print(
        f"wrote {result.written} episodes ({result.samples} samples) to {result.path}"
        f"{f', skipped {result.skipped}' if result.skipped else ''}"
        f"{f', {result.already_done} were already there' if result.already_done else ''}"
        f" in {result.elapsed_s:.1f} s: {result.samples_per_s:.0f} samples/s"
    )
    console.print(f"episodes ending >= 1 cm from their target, by reason: {counts(result.reasons)}")
    rej = result.target_rejection
    if rej.get("draws"):
        console.print(f"targets: {rejection(rej)}")
    return result


def _kept(out: str | Path, episodes: int, shard: tuple[int, int]) -> str:
    """What an interrupted run leaves: the whole episodes of the file (skipped ones count: done)."""
    from mpc_clone.core.dataset import validate

    planned = len(shard_range(episodes, shard))
    try:
        info = validate(out)
    except MpcCloneError:  # nothing (readable) written yet
        return f"no episode of {planned} written; rerun with --resume"
    return f"{info.episodes + info.skipped} of {planned} episodes written; rerun with --resume"


def run_generate_ray(console: Console, robot: Robot, **kwargs):
    """``generate --backend ray``: shards written by Ray tasks, with a progress bar over shards."""
    from mpc_clone.ray_backend import generate_ray

    with Progress(
        TextColumn("[bold]generate (ray)"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    ) as bar:
        task = bar.add_task("shards", total=None)
        try:
            res = generate_ray(robot=robot, on_progress=lambda d, t: bar.update(task, completed=d, total=t), **kwargs)
        except KeyboardInterrupt as exc:
            raise Interrupted(f"the finished shards in {kwargs['out']} are kept; rerun with --resume") from exc
    console.print(
        f"wrote {res.written} episodes ({res.samples} samples) into {res.shards} shards in {res.path}"
        f"{f', skipped {res.skipped}' if res.skipped else ''}"
        f"{f', {res.skipped_shards} shards were complete already' if res.skipped_shards else ''}"
        f" in {res.elapsed_s:.1f} s: {res.samples_per_s:.0f} samples/s. Read it as one dataset:"
        f" mpc-clone check {res.path}"
    )
    if res.nodes:  # "<ip> <node id>": the IP and the start of the id
        by_node = ", ".join(f"{node[:node.index(' ') + 13]}… {len(shards)}" for node, shards in res.nodes.items())
        console.print(f"shards written per Ray node ({len(res.nodes)} nodes): {by_node}", highlight=False)
    return res


def counts(by: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in by.items()) if by else "none"


def rejection(rej: dict) -> str:
    by = reason_text(rej.get("by_reason") or {}, rej.get("by_pair")) or "none"
    return f"{rej['draws']} draws for {rej['kept']} kept, {100 * rej['rejection_rate']:.1f} % rejected ({by})"
