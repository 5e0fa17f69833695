"""`mpc-clone robustness POLICY...`: the expert and every policy on every perturbation cell.

The cells (:mod:`mpc_clone.core.robustness`): the nominal plant, each axis alone at its levels
(``--axes``, ``--levels``) and the presets (``--presets``). Every controller runs the same episodes
(``--episodes``, ``--seed``, ``--protocol``) and, in each cell, the same plant draws, through the one
evaluator. The expert is the ``--expert`` one (evaluated through its cache, so a second sweep with
another policy does not run it again); a policy is resolved as ``evaluate --policy`` resolves it (a
checkpoint, an export folder or file, ``models:/...``). Every controller must run on one plant
(actuation, control period, friction feed-forward, torque margin) and draw the same targets (IK
settings): ``--actuation`` sets the actuation of all.

Everything is checked before the first episode: the cells, the counts, the policies (loaded, and
fitting the arm), the outputs (``--out``, ``--figure``, never written over unless ``--overwrite``)
and the MLflow store of ``--tracking-uri``. Output: a table, the JSON, the figure, an MLflow run
(:mod:`mpc_clone.workflows.robustness_report`).
"""

from __future__ import annotations

import argparse
import hashlib
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.core.sim import ACTUATION_MODES
from mpc_clone.workflows import options

AXES_HELP = "comma list of the axes to sweep alone (default: {}; '' for none)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mpc_clone.core.perturbation import PRESETS
    from mpc_clone.core.robustness import AXES, DEFAULT_AXES, DEFAULT_PRESETS

    p.add_argument(
        "policy", nargs="*", help="policies: checkpoints (.ckpt), exports (folder or file) or models:/NAME/VERSION"
    )
    p.add_argument("--no-expert", action="store_true", help="leave the expert out (it is swept by default)")
    options.add_expert_arguments(p)
    p.add_argument("--axes", default=None, help=AXES_HELP.format(",".join(DEFAULT_AXES)) + f"; all: {','.join(AXES)}")
    p.add_argument(
        "--levels",
        action="append",
        default=[],
        metavar="AXIS=V,...",
        help="the levels of an axis instead of its defaults (repeatable): numbers or ranges LO:HI of its"
        " perturbation field, e.g. payload_rel=0.1,0.3 or mass_scale=0.8:1.2,0.6:1.4",
    )
    p.add_argument(
        "--presets",
        default=None,
        help=f"comma list of presets to run combined (default: {','.join(DEFAULT_PRESETS)}; of {','.join(PRESETS)};"
        " '' for none)",
    )
    p.add_argument("--episodes", type=int, default=1000, help="episodes per cell and controller (default 1000)")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0, help="episodes' seed (default 0, the report seed)")
    p.add_argument("--protocol", choices=("paper", "random-start"), default="paper")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--actuation", choices=ACTUATION_MODES, default=None, help="default: the policies' data")
    options.add_region_argument(p)
    options.add_robot_arguments(p)
    p.add_argument("--force-robot", action="store_true", help="run the policies on a --robot other than their own")
    p.add_argument("--force-unchecked", action="store_true", help="sweep an export without its parity record")
    p.add_argument("--out", default=None, help="the sweep's JSON (never written over: see --overwrite)")
    p.add_argument("--figure", default=None, help="the sweep's figure as a PNG file")
    p.add_argument("--overwrite", action="store_true", help="write --out and --figure over existing files")
    p.add_argument(
        "--tracking-uri",
        default=None,
        help="log the sweep as an MLflow run in this store (metrics per plant and controller, the JSON, the figure);"
        " also the store of a models:/ policy (which defaults to $MLFLOW_TRACKING_URI, else sqlite:///mlruns/mlflow.db)",
    )
    p.add_argument(
        "--experiment", default="robustness", help="MLflow experiment of the sweep's run (with --tracking-uri)"
    )


def plant_signature(spec: Any, robot: Any) -> dict[str, Any]:
    """What makes two controllers' episodes the same: the plant their spec builds and its IK settings."""
    sim = spec.make_sim(robot)
    return {"actuation": sim.actuation, "control_period": sim.control_period,
            "friction_compensation": sim.friction_compensation, "torque_margin": sim.torque_margin,
            "ik": asdict(spec.ik)}  # fmt: skip


PROVENANCE = ("mlflow_run_id", "checkpoint", "package_version")  # where an export came from, not what it does


def policy_fingerprint(path: str | Path) -> str:
    """What tells two parts of one sweep (``robustness-merge``) that they ran the same policy: a
    checkpoint's weights and settings (:func:`~mpc_clone.lightning_modules.checkpoint_io.policy_fingerprint`:
    a refit of the same recipe and data is the same policy); an export's manifest without its
    provenance (:data:`PROVENANCE`) and the bytes of its policy file (the one given) or files (a
    folder); any other file's bytes."""
    import json

    from mpc_clone.core.exported import MANIFEST, is_exported

    p = Path(path)
    if p.is_file() and p.suffix == ".ckpt":
        from mpc_clone.lightning_modules.checkpoint_io import policy_fingerprint as of_checkpoint

        return of_checkpoint(p)
    if not is_exported(p):
        return hashlib.sha256(p.read_bytes()).hexdigest()
    folder = p if p.is_dir() else p.parent
    manifest = json.loads((folder / MANIFEST).read_text())
    h = hashlib.sha256(json.dumps({k: v for k, v in manifest.items() if k not in PROVENANCE}, sort_keys=True,
                                  default=str).encode())  # fmt: skip
    files = [p] if p.is_file() else sorted({folder / f for f in manifest.get("files", {}).values()})
    for f in files:
        h.update(f.name.encode() + b"\0" + (hashlib.sha256(f.read_bytes()).digest() if f.is_file() else b""))
    return h.hexdigest()


def resolve_controllers(args: argparse.Namespace, cfg: Any) -> tuple[Any, list[Any], list[dict[str, Any]]]:
    """(robot, sweep controllers, their records) of the flags: every policy loaded and checked."""
    from mpc_clone.core.evaluation import specs_for
    from mpc_clone.core.evaluation.controllers import as_controller
    from mpc_clone.core.experts import preflight
    from mpc_clone.core.robustness import SweepController
    from mpc_clone.workflows.evaluate import policy_task, resolve_controller

    if not args.policy and args.no_expert:
        raise InputError("nothing to sweep: give a policy, or leave out --no-expert")
    if args.no_expert and (args.expert or args.expert_options or args.expert_option):
        raise InputError("--no-expert leaves the expert out: --expert and its options would choose it")
    if "expert" in args.policy:
        raise InputError("the expert is swept by default (the --expert one): give policies only (--no-expert: skip it)")
    arm = (args.site, args.actuation, options.joint_names(args.joints), args.non_arm)
    found = []
    for given in args.policy:
        path, uri = options.resolve_policy(given, args.tracking_uri)
        trained = policy_task(path)
        if not trained.is_reach:
            raise InputError(
                f"{given} was trained on a moving task ({trained.label}); the robustness sweep runs the paper's"
                " reach task: sweep reach policies (evaluate --perturb scores a tracking policy on one plant)"
            )
        robot, factory, name, spec = resolve_controller(path, args.robot, *arm, args.force_robot,
                                                        args.force_unchecked, args.allow_contact)  # fmt: skip
        found.append((given, path, uri, robot, factory, name, spec))
    robot = found[0][3] if found else options.robot_from_args(args)
    for given, _path, _uri, other, *_ in found:
        if other.sha256 != robot.sha256:
            raise InputError(
                f"{given} was trained on another robot than {found[0][0]} (robot sha256 {other.sha256[:12]}… vs"
                f" {robot.sha256[:12]}…): sweep policies of one robot, or pass --robot with --force-robot"
            )
    actuation = args.actuation or (found[0][6].actuation if found else None)
    expert = options.expert_from_args(args, actuation=actuation)
    controllers, records, names = [], [], set()
    if not args.no_expert:
        controllers.append(SweepController("expert", None, expert))
        records.append({"name": "expert", "given": "expert", "observation": None, "expert": expert.label,
                        "expert_record": expert.to_dict()})  # fmt: skip
        names.add("expert")
    reference = (found[0][0], found[0][6]) if args.no_expert else ("the expert", expert)
    base = plant_signature(reference[1], robot)
    for given, path, uri, _robot, factory, name, spec in found:
        mine = plant_signature(spec, robot)
        differ = [k for k in base if base[k] != mine[k]]
        if differ:
            k = differ[0]
            raise InputError(
                f"{given} runs on another plant than {reference[0]} ({k}: {mine[k]} vs {base[k]}): every controller"
                " of a sweep runs the same episodes on the same plant (--actuation sets one actuation for all)"
            )
        unique, i = name, 2
        while unique in names:
            unique, i = f"{name}#{i}", i + 1
        names.add(unique)
        observation = as_controller(factory(robot), robot).observation  # the policy fits this arm
        controllers.append(SweepController(unique, factory, spec))
        records.append({"name": unique, "given": given, "path": str(path), "uri": uri,
                        "fingerprint": policy_fingerprint(path), "observation": observation, "expert": spec.label,
                        "expert_record": spec.to_dict()})  # fmt: skip
    for c in controllers:  # a user's expert that cannot be built is one error before any episode
        preflight(c.expert, robot, specs_for(robot, replace(cfg, expert=c.expert), [0])[0][0])
    return robot, controllers, records


def check_outputs(args: argparse.Namespace) -> None:
    hint = ": pass --overwrite to replace it"
    if args.out:
        options.writable_file(args.out, "--out", overwrite=args.overwrite, hint=hint)
    if args.figure:
        if not str(args.figure).lower().endswith(".png"):
            raise InputError(f"--figure {args.figure}: a .png file is written")
        options.writable_file(args.figure, "--figure", overwrite=args.overwrite, hint=hint)
    if args.out and args.figure and options.same_file(args.out, args.figure):
        raise InputError("--out and --figure name the same file")
    if args.tracking_uri:
        from mpc_clone.workflows.robustness_report import check_store

        check_store(args.tracking_uri)


def run(args: argparse.Namespace, console: Console) -> None:
    from mpc_clone.core.evaluation import EvalConfig
    from mpc_clone.core.robustness import build_cells, run_sweep
    from mpc_clone.core.targets import parse_region
    from mpc_clone.workflows import robustness_report as report

    options.seed(args.seed)
    cells = build_cells(args.axes, args.levels, args.presets)
    if args.region:
        parse_region(args.region)
    cfg = EvalConfig(episodes=args.episodes, steps=args.steps, seed=args.seed, protocol=args.protocol,
                     workers=args.workers, sampler=args.region or "auto")  # fmt: skip
    check_outputs(args)
    robot, controllers, records = resolve_controllers(args, cfg)
    options.report_contacts(console, robot)
    total = len(cells) * len(controllers) * cfg.episodes
    console.print(
        f"robustness sweep: {len(cells)} plants x {len(controllers)} controllers x {cfg.episodes} episodes"
        f" ({total} episodes; the expert's cached after its first run)",
        highlight=False,
    )
    done = 0
    t0 = time.perf_counter()
    try:
        columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=console) as bar:
            task = bar.add_task("robustness", total=total)

            def progress(d: int) -> None:
                nonlocal done
                done = d
                bar.update(task, completed=d)

            rows = run_sweep(robot, controllers, cells, cfg, on_progress=progress)
    except KeyboardInterrupt as exc:
        raise Interrupted(f"robustness stopped after {done} of {total} episodes; nothing written") from exc
    wall = time.perf_counter() - t0
    payload = {"command": "robustness", "settings": settings(args, cfg, robot, records), "cells": rows,
               "wall_time_s": wall}  # fmt: skip
    report.render_table(console, payload)
    console.print(f"wall time {wall:.1f} s", highlight=False)
    write_outputs(args, payload, console)


def write_outputs(args: argparse.Namespace, payload: dict[str, Any], console: Console) -> None:
    """``--out``, ``--figure`` and ``--tracking-uri`` of a sweep's payload (checked by :func:`check_outputs`)."""
    from mpc_clone.workflows import robustness_report as report

    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(report.dumps(payload))
        console.print(f"wrote {escape(str(args.out))}")
    if args.figure:
        report.save_figure(payload, Path(args.figure))
        console.print(f"wrote {escape(str(args.figure))}")
    if args.tracking_uri:
        console.print(escape(report.log_run(payload, args.tracking_uri, args.experiment)), highlight=False)


def settings(args: argparse.Namespace, cfg: Any, robot: Any, records: list[dict[str, Any]]) -> dict[str, Any]:
    """The run's settings as the JSON records them (enough to run the same sweep again)."""
    return {
        "episodes": cfg.episodes, "steps": cfg.steps, "seed": cfg.seed, "protocol": cfg.protocol,
        "stream": cfg.stream, "region": cfg.sampler, "tolerances": list(cfg.tolerances), "workers": cfg.workers,
        "robot": args.robot, "robot_sha256": robot.sha256, "site": args.site, "joints": args.joints,
        "actuation": args.actuation, "axes": args.axes, "levels": list(args.levels), "presets": args.presets,
        "controllers": records,
    }  # fmt: skip
