"""The ``mpc-clone`` command: one entry point, one sub-command per job."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from rich.console import Console

from mpc_clone.core.errors import InputError, MpcCloneError
from mpc_clone.core.expert import MPC_KINDS, ExpertSpec
from mpc_clone.core.generation import DEFAULT_PROFILE, PROFILE_EXPERTS, PROFILES, parse_shard
from mpc_clone.core.observation import OBS_MODES
from mpc_clone.core.robot import DEFAULT_NON_ARM, NON_ARM_MODES, Robot
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION
from mpc_clone.core.targets import parse_region

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")
CONSTRAINTS = ("actuator", "paper")  # the MPC's constraint set: ours, or the paper's |u| <= 50 only


def make_console() -> Console:
    """Rich console; logs and pipes get 160 columns instead of rich's 80 so tables stay readable."""
    console = Console()
    return console if console.is_terminal else Console(width=160)


def _robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, help="MJCF arm (default: the paper's 3-DOF arm)")
    p.add_argument("--site", default="ee_site", help="end-effector site name")
    p.add_argument(
        "--joints",
        default=None,
        help="NAME,...: the arm's joints (default: every actuated hinge on the chain to the site)",
    )
    p.add_argument(
        "--non-arm",
        choices=NON_ARM_MODES,
        default=DEFAULT_NON_ARM,
        help="actuated joints that are not the arm's (a gripper): 'hold' them where they start with their own"
        " actuator (default) or leave them 'free' (zero actuator force)",
    )


def _region_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--region",
        default=None,
        help="target region: auto (the paper's cylinder on its arm, joint space elsewhere), joint, cylindrical,"
        " cylinder:R0,R1,Z0,Z1[,CX,CY] or box:X0,X1,Y0,Y1,Z0,Z1 (m, world frame)",
    )


def _joint_names(args: argparse.Namespace) -> list[str] | None:
    text = getattr(args, "joints", None)
    return [name.strip() for name in text.split(",") if name.strip()] if text else None


def _robot(args: argparse.Namespace) -> Robot:
    return Robot(args.robot, site=args.site, joints=_joint_names(args), non_arm=args.non_arm)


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

    bg = bench_sub.add_parser("generate", help="labelled samples/s for 1 and 2 workers, fast vs paper-style MPC")
    _robot_args(bg)
    bg.add_argument("--episodes", type=int, default=40, help="episodes per measured run")
    bg.add_argument("--seed", type=int, default=0)

    bt = bench_sub.add_parser("train", help="epoch time of Lightning fit vs a bare PyTorch loop, and the ratio")
    bt.add_argument("--data", required=True, help="HDF5 dataset (file, list or shard directory)")
    bt.add_argument("--epochs", type=int, default=3, help="timed epochs after one warm-up epoch")
    bt.add_argument("--batch-size", type=int, default=64)

    bl = bench_sub.add_parser("latency", help="decision latency: MPCs and the policy in every runtime, side by side")
    bl.add_argument("policy", nargs="?", default=None, help="a checkpoint or an exported policy (optional)")
    bl.add_argument("--decisions", type=int, default=5000)
    bl.add_argument("--batch", type=int, default=1, help="observations per call (> 1: throughput, no MPC rows)")
    bl.add_argument(
        "--block", type=int, default=1000, help="consecutive decisions per implementation in the rotation (1: cold)"
    )
    bl.add_argument("--out", default=None, help="write the result as JSON")
    bl.add_argument("--log-to-run", action="store_true", help="log the result to the checkpoint's MLflow run")

    ev = sub.add_parser("evaluate", help="closed-loop success and latency of the expert or a checkpoint")
    ev.add_argument("--policy", required=True, help="'expert' or a checkpoint (.ckpt) written by fit")
    ev.add_argument("--episodes", type=int, default=1000)
    ev.add_argument("--steps", type=int, default=150)
    ev.add_argument("--seed", type=int, default=0)
    _robot_args(ev)
    ev.add_argument("--out", default=None, help="summary + per-episode JSON")
    ev.add_argument("--protocol", choices=("paper", "random-start"), default="paper")
    ev.add_argument("--workers", type=int, default=2)
    ev.add_argument("--actuation", choices=ACTUATION_MODES, default=None, help="default: the policy's data")
    ev.add_argument("--latency-decisions", type=int, default=2000, help="batch-1 decisions timed (0: skip)")
    ev.add_argument("--render", type=int, default=0, help="save a GIF of the first N episodes")
    _region_arg(ev)

    gen = sub.add_parser("generate", help="write expert demonstrations to HDF5")
    _robot_args(gen)
    gen.add_argument("--out", required=True, help="HDF5 file to write")
    gen.add_argument("--episodes", type=int, required=True, help="episodes of the whole run (all shards)")
    gen.add_argument("--seed", type=int, required=True)
    gen.add_argument("--workers", type=int, default=1)
    gen.add_argument("--shard", default="0/1", help="I/N: write the I-th of N blocks of episodes")
    gen.add_argument("--resume", action="store_true", help="complete an interrupted file")
    gen.add_argument(
        "--profile",
        choices=sorted(PROFILES),
        default=DEFAULT_PROFILE,
        help="episodes and expert: 'paper' = q=0 starts, stop at 2 cm, reached only, bias actuation, the paper's"
        " |u|<=50 constraints (complete: reproduces the paper's data); 'coverage' = random starts, full 150 steps,"
        " every episode, computed_torque, labels inside the actuator limits",
    )
    gen.add_argument("--actuation", choices=ACTUATION_MODES, default=None, help="override the profile's actuation mode")
    gen.add_argument(
        "--constraints",
        choices=CONSTRAINTS,
        default=None,
        help="MPC constraint set: 'actuator' (applied torque within the limits) or 'paper' (|u|<=50 only);"
        " default: the profile's",
    )
    gen.add_argument("--steps", type=int, default=None, help="control steps per episode (profile default 150)")
    gen.add_argument("--init-margin", type=float, default=None, help="random starts: fraction of range kept free")
    gen.add_argument("--init-velocity", type=float, default=None, help="random starts: |qd0| bound, rad/s")
    gen.add_argument("--sampler", choices=("auto", "cylindrical", "joint"), default=None)
    _region_arg(gen)
    gen.add_argument(
        "--dart-noise",
        type=float,
        default=None,
        help="DART: std of Gaussian noise on the executed action (action units); labels stay the clean MPC action",
    )
    gen.add_argument("--mpc", choices=MPC_KINDS, default="fast", help=argparse.SUPPRESS)
    gen.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="'ray': the episodes split into Ray tasks, each writing one shard file into the directory --out"
        " (local Ray sized to the machine, or --address)",
    )
    gen.add_argument("--address", default=None, help="Ray cluster address for --backend ray (default: local Ray)")
    gen.add_argument("--tasks", type=int, default=None, help="--backend ray: shards/tasks (default 2 x cluster CPUs)")

    rel = sub.add_parser(
        "relabel", help="perturbed copies of demonstration states, labelled by the expert at the perturbed state"
    )
    rel.add_argument("--data", required=True, nargs="+", help="the demonstrations (files or a shard directory)")
    rel.add_argument("--out", required=True, help="HDF5 file of the copies (read it together with --data)")
    rel.add_argument("--q-noise", type=float, default=0.05, help="std of the joint-angle perturbation, rad")
    rel.add_argument("--qd-noise", type=float, default=0.1, help="std of the joint-velocity perturbation, rad/s")
    rel.add_argument("--copies", type=int, default=1, help="perturbed copies per episode")
    rel.add_argument("--seed", type=int, default=0, help="seed of the perturbations")
    rel.add_argument("--workers", type=int, default=2)

    dag = sub.add_parser("dagger", help="DAgger rounds with the MPC as oracle, selected on a validation seed")
    dag.add_argument("--checkpoint", required=True, help="the policy to start from (a fit checkpoint)")
    dag.add_argument("--data", required=True, nargs="+", help="the demonstrations it was trained on")
    dag.add_argument("--config", required=True, help="training config of every round (e.g. configs/mlp_deep.yaml)")
    dag.add_argument("--out", default="data/dagger", help="directory of the round files (resumed if present)")
    dag.add_argument("--rounds", type=int, default=3)
    dag.add_argument("--episodes", type=int, default=400, help="rollouts per round")
    dag.add_argument("--betas", default="0.5,0.25,0", help="beta per round (the last repeats)")
    dag.add_argument("--seed", type=int, default=0, help="seed of the rollouts' targets, starts and mixture")
    dag.add_argument("--max-epochs", type=int, default=15)
    dag.add_argument("--warm-start", action="store_true", help="start each round from the selected weights")
    dag.add_argument("--val-episodes", type=int, default=100, help="validation episodes per protocol and round")
    dag.add_argument("--select-tolerance", type=float, default=0.01, help="success tolerance the selection uses, m")
    dag.add_argument("--patience", type=int, default=2, help="stop after this many rounds without improvement")
    dag.add_argument("--workers", type=int, default=2)
    dag.add_argument("--eval-episodes", type=int, default=200, help="each round's final (report-seed) evaluation")
    dag.add_argument("--experiment", default="dagger", help="MLflow experiment")
    dag.add_argument("--tracking-uri", default=None)

    exp = sub.add_parser("export", help="TorchScript, ONNX and NumPy files of a checkpoint, parity-checked")
    exp.add_argument("checkpoint", help="a checkpoint written by fit")
    exp.add_argument("--out", required=True, help="directory to write (must not exist or be empty)")
    exp.add_argument("--formats", default="numpy,onnx,torchscript", help="comma-separated subset")
    exp.add_argument("--parity-decisions", type=int, default=10_000, help="in-distribution inputs of the parity check")
    exp.add_argument("--no-mlflow", action="store_true", help="do not log the export to the checkpoint's MLflow run")

    com = sub.add_parser(
        "compose", help="a Cartesian-goal policy: a learned IK feeding a joint-goal checkpoint, exported as one"
    )
    com.add_argument("checkpoint", help="a joint_error or joint_target checkpoint written by fit")
    com.add_argument("--out", required=True, help="directory to write (must not exist or be empty)")
    com.add_argument("--ik-samples", type=int, default=20_000, help="IK solutions the learned IK trains on")
    com.add_argument("--ik-epochs", type=int, default=60)
    com.add_argument("--seed", type=int, default=0)
    com.add_argument("--workers", type=int, default=2)
    com.add_argument("--formats", default="numpy,onnx,torchscript")
    com.add_argument("--no-mlflow", action="store_true", help="do not log the export to the checkpoint's MLflow run")

    st = sub.add_parser("study", help="the paper's whole study on Ray Tune, beside its numbers (docs/RESULTS.md)")
    st.add_argument(
        "--parts",
        default="baselines,loss,architectures,scale,online,latency,fidelity",
        help="comma-separated subset of baselines,loss,architectures,scale,online,latency,fidelity",
    )
    st.add_argument("--quick", action="store_true", help="the smoke budget (minutes)")
    st.add_argument("--runs", type=int, default=None, help="runs (seeds) per config (default 5, 2 with --quick)")
    st.add_argument(
        "--out", default=None, help="directory of RESULTS.md and figures/ (default docs, or WORK/report with --quick)"
    )
    st.add_argument("--work", default=None, help="datasets, checkpoints, Tune state (default data/study[-quick])")
    st.add_argument("--address", default=None, help="Ray cluster address (default: local Ray sized to this machine)")
    st.add_argument("--resume", action="store_true", help="continue a killed study from --work (Tune's restore)")
    st.add_argument("--experiment", default=None, help="MLflow experiment (default study / study-quick)")
    st.add_argument("--tracking-uri", default=None, help="MLflow store (default sqlite:///mlruns/mlflow.db)")
    st.add_argument("--max-concurrent", type=int, default=None, help="trials at once (default: CPUs, <= 4 on SQLite)")
    st.add_argument("--configs", default=None, help="subset of the 12 Table III configs (default: all)")
    st.add_argument("--budget-json", default=None, help=argparse.SUPPRESS)  # tests: budget fields as JSON

    chk = sub.add_parser("check", help="validate a dataset (file, list of files or shard directory)")
    chk.add_argument("paths", nargs="+")

    demo = sub.add_parser("demo", help="the main job: data, MLP_Deep fit, closed-loop evaluation (see README)")
    _robot_args(demo)
    demo.add_argument("--data", default="data/demo.h5", help="dataset to make (reused/resumed if present)")
    demo.add_argument("--episodes", type=int, default=400, help="expert episodes of the dataset")
    demo.add_argument("--dart-noise", type=float, default=1.0, help="DART noise of the data (0: plain expert)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--workers", type=int, default=2)
    demo.add_argument("--max-epochs", type=int, default=15)
    demo.add_argument("--eval-episodes", type=int, default=200)
    demo.add_argument(
        "--observation", choices=OBS_MODES, default="joint_error", help="policy input; cartesian is the paper's"
    )
    demo.add_argument("--experiment", default="demo", help="MLflow experiment")
    demo.add_argument("--tracking-uri", default=None, help="MLflow store (default sqlite:///mlruns/mlflow.db)")
    for name in LIGHTNING_COMMANDS:  # listed in --help; main() hands them to LightningCLI unparsed
        sub.add_parser(name, help=f"LightningCLI {name} (see `mpc-clone {name} --help`)", add_help=False)
    return parser


def _user_errors() -> tuple[type[BaseException], ...]:
    """The error types that mean bad input (one message, exit 2); anything else is a bug."""
    from mpc_clone.lightning_modules.checkpoint_io import CheckpointError

    return (MpcCloneError, CheckpointError)


def _lightning(argv: list[str], console: Console, from_command_line: bool) -> int:
    """fit/validate/test/predict go to LightningCLI unchanged (its own --help, --print_config)."""
    from mpc_clone.workflows.train_cli import cli_main

    try:
        # LightningCLI reads sys.argv itself when run from the shell; args= is for Python callers
        cli_main(None if from_command_line else argv)
    except _user_errors() as exc:
        console.print(f"[bold red]error:[/bold red] {exc}")
        return 2
    return 0


def _one_blas_thread() -> None:
    """One BLAS/OpenMP thread for the processes this command starts (latencies are per-thread
    figures, and workers must not oversubscribe the machine). Set at call time, not at import."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def main(argv: list[str] | None = None) -> int:
    from_command_line = argv is None
    argv = sys.argv[1:] if argv is None else argv
    console = make_console()
    _one_blas_thread()
    if argv and argv[0] in LIGHTNING_COMMANDS:
        return _lightning(argv, console, from_command_line)
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "region", None):
            parse_region(args.region)  # a malformed region fails before any work
        robot = _robot(args) if hasattr(args, "robot") and args.command != "evaluate" else None
        if args.command == "benchmark" and args.what == "expert":
            from mpc_clone.workflows.benchmark_expert import bench_expert, render_expert_benchmark

            render_expert_benchmark(
                bench_expert(robot, args.episodes, args.latency_episodes, args.seed, args.actuation), console
            )
        elif args.command == "benchmark" and args.what == "generate":
            from mpc_clone.workflows.data_cli import bench_generate

            bench_generate(console, robot, args.episodes, args.seed)
        elif args.command == "benchmark" and args.what == "train":
            from mpc_clone.workflows.benchmark.train import bench_train

            bench_train(args.data, epochs=args.epochs, batch_size=args.batch_size, console=console)
        elif args.command == "benchmark" and args.what == "latency":
            from mpc_clone.workflows.benchmark_latency import bench_latency, log_latency, render_latency

            if min(args.decisions, args.batch, args.block) < 1:
                raise InputError(
                    f"--decisions, --batch and --block must be >= 1, got {args.decisions}, {args.batch}, {args.block}"
                )
            result = bench_latency(args.policy, decisions=args.decisions, batch=args.batch, block=args.block)
            render_latency(console, result)
            if args.out:
                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                Path(args.out).write_text(json.dumps(result, indent=2))
                console.print(f"wrote {args.out}")
            if args.log_to_run:
                console.print(log_latency(args.policy, result))
        elif args.command == "evaluate":
            from mpc_clone.core.evaluation import EvalConfig
            from mpc_clone.workflows.evaluate_cli import run_evaluate

            cfg = EvalConfig(
                episodes=args.episodes,
                steps=args.steps,
                seed=args.seed,
                protocol=args.protocol,
                workers=args.workers,
                sampler=args.region or "auto",
            )  # the plant (actuation, control period) comes from the policy in run_evaluate
            run_evaluate(
                console, args.policy, cfg, args.robot, args.site, args.out, args.actuation,
                args.latency_decisions, args.render, joints=_joint_names(args), non_arm=args.non_arm,
            )  # fmt: skip
        elif args.command == "generate":
            from dataclasses import replace

            from mpc_clone.workflows.data_cli import run_generate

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
            if args.backend == "ray":
                from mpc_clone.workflows.study.data import run_generate_ray

                run_generate_ray(
                    console, robot, out=args.out, episodes=args.episodes, seed=args.seed, tasks=args.tasks,
                    resume=args.resume, profile=replace(PROFILES[args.profile], **overrides),
                    expert=_expert_spec(args), address=args.address,
                )  # fmt: skip
                return 0
            run_generate(
                console,
                robot,
                out=args.out,
                episodes=args.episodes,
                seed=args.seed,
                workers=args.workers,
                shard=parse_shard(args.shard),
                resume=args.resume,
                profile=replace(PROFILES[args.profile], **overrides),
                expert=_expert_spec(args),
            )
        elif args.command == "relabel":
            from mpc_clone.core.relabel import RelabelConfig
            from mpc_clone.workflows.data_cli import run_relabel

            cfg = RelabelConfig(args.q_noise, args.qd_noise, args.copies, args.seed, args.workers)
            run_relabel(console, args.data if len(args.data) > 1 else args.data[0], args.out, cfg)
        elif args.command == "dagger":
            from mpc_clone.workflows.dagger import DaggerSettings, run_dagger

            settings = DaggerSettings(
                checkpoint=args.checkpoint, data=list(args.data), config=args.config, out=args.out,
                rounds=args.rounds, episodes=args.episodes, betas=_floats(args.betas, "--betas"), seed=args.seed,
                max_epochs=args.max_epochs, warm_start=args.warm_start, val_episodes=args.val_episodes,
                select_tolerance=args.select_tolerance, patience=args.patience, workers=args.workers,
                eval_episodes=args.eval_episodes, experiment=args.experiment, tracking_uri=args.tracking_uri,
            )  # fmt: skip
            run_dagger(console, settings)
        elif args.command == "export":
            from mpc_clone.workflows.export import export, render_export

            formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
            manifest = export(
                args.checkpoint, args.out, formats, args.parity_decisions, log_to_mlflow=not args.no_mlflow
            )
            render_export(console, manifest, args.out)
        elif args.command == "compose":
            from mpc_clone.workflows.compose import compose
            from mpc_clone.workflows.export import render_export

            if args.ik_samples < 100 or args.ik_epochs < 1 or args.workers < 1:
                raise InputError("--ik-samples must be >= 100, --ik-epochs and --workers >= 1")
            formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
            manifest = compose(
                args.checkpoint, args.out, args.ik_samples, args.ik_epochs, args.seed, args.workers, formats,
                log_to_mlflow=not args.no_mlflow, console=console,
            )  # fmt: skip
            render_export(console, manifest, args.out)
            ik = manifest["ik"]["held_out_fk_error_m"]
            console.print(
                f"learned IK: {manifest['ik']['branches']} branches, held-out FK error median"
                f" {100 * ik['median']:.2f} cm, max {100 * ik['max']:.2f} cm"
                f" ({manifest['ik']['held_out_targets']} targets)"
            )
        elif args.command == "study":
            from mpc_clone.workflows.study.run import run_study, settings_from_args

            run_study(settings_from_args(args, None if from_command_line else argv), console)
        elif args.command == "check":
            from mpc_clone.core.dataset import validate
            from mpc_clone.workflows.data_cli import render_check

            render_check(validate(args.paths), console)
        elif args.command == "demo":
            from mpc_clone.workflows.demo import DemoSettings, run_demo

            settings = DemoSettings(
                data=args.data, episodes=args.episodes, dart_noise=args.dart_noise, seed=args.seed,
                workers=args.workers,
                max_epochs=args.max_epochs, eval_episodes=args.eval_episodes, experiment=args.experiment,
                observation=args.observation,
                tracking_uri=args.tracking_uri,
            )  # fmt: skip
            run_demo(console, robot, settings)
    except _user_errors() as exc:
        console.print(f"[bold red]error:[/bold red] {exc}")
        return 2
    return 0


def _floats(text: str, flag: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise InputError(f"{flag} must be comma-separated numbers, got {text!r}") from exc


def _expert_spec(args: argparse.Namespace) -> ExpertSpec:
    """The profile's plant and expert with the command line's overrides."""
    base = PROFILE_EXPERTS[args.profile]
    changes: dict = {"mpc_impl": args.mpc}
    if args.actuation is not None:
        changes["actuation"] = args.actuation
    if args.constraints is not None:
        changes["torque_constraint"] = args.constraints == "actuator"
    from dataclasses import replace

    return replace(base, **changes)


if __name__ == "__main__":
    sys.exit(main())
