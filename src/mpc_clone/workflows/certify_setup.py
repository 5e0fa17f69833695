"""What `certify` and `certify --verify` share: the policy resolved the way ``evaluate`` resolves it
(:func:`mpc_clone.workflows.evaluate.resolve_controller`), its records and fingerprints, the
episodes' task as a certificate records it, and the run of the episodes with a progress bar."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.workflows import options


def warm_start(text: str) -> int | None:
    if text == "prefix":
        return None
    try:
        k = int(text)
    except ValueError:
        k = -1
    if k < 0:
        raise InputError(f"--warm-start must be a count >= 0 or 'prefix', got {text!r}")
    return k


def perturbation_record(cfg: Any) -> Any:
    """The plant perturbation of the episodes (``--perturb``), for the certificate: ``"none"`` for
    the nominal plant, else the spec's fields."""
    p = cfg.perturbation
    return "none" if p.is_none else p.to_dict()


@dataclass
class Setup:
    """What a certification runs: the policy resolved (its record in the certificate), its robot,
    controller factory and expert, the episodes' config and task, the policy's own records."""

    robot: Any
    factory: Any
    name: str
    spec: Any
    cfg: Any
    task: dict[str, Any]
    records: dict[str, Any]
    observation: str | None
    policy: dict[str, Any]


def resolve(args: argparse.Namespace, episodes: int, task: dict[str, Any] | None = None) -> Setup:
    """The policy of ``args`` resolved the way ``evaluate`` resolves it, its records (fingerprints,
    MLflow run), and the evaluation config of ``episodes`` certify episodes (``task``: a
    certificate's recorded task instead of the flags)."""
    from mpc_clone.core.certify import policy_digest
    from mpc_clone.core.evaluation import EvalConfig, expert_factory, specs_for
    from mpc_clone.core.evaluation.controllers import as_controller
    from mpc_clone.core.experts import preflight
    from mpc_clone.core.perturbation import perturbation_from_record
    from mpc_clone.core.task import REACH, TaskSpec
    from mpc_clone.workflows.evaluate import policy_task, resolve_controller

    t = task or task_of(args)
    path, uri = options.resolve_policy(args.policy, args.tracking_uri)
    if task is None and args.task is None and path != "expert":  # certified on the task it was trained for
        trained = policy_task(path)
        if not trained.is_reach:
            t = {**t, "task": trained.to_dict()}
    cfg = EvalConfig(
        episodes=episodes, steps=t["steps"], seed=t["seed"], protocol=t["protocol"], workers=args.workers,
        sampler=t["region"] or "auto", tolerances=(t["tolerance_m"],),
        perturbation=perturbation_from_record(t.get("perturbation")),
        task=TaskSpec.from_dict(t["task"]) if t.get("task") else REACH,
    )  # fmt: skip
    if args.policy == "expert":
        cfg = replace(cfg, expert=options.expert_from_args(args, actuation=t["actuation"]))
    elif args.expert or args.expert_options or args.expert_option:
        raise InputError("--expert chooses the expert of `certify expert`; a policy's expert is recorded in it")
    robot, factory, name, spec = resolve_controller(
        path, t["robot"], t["site"], t["actuation"], options.joint_names(t["joints"]), t["non_arm"],
        args.force_robot, args.force_unchecked, t.get("allow_contact"),
    )  # fmt: skip
    if spec is None:  # the expert itself
        spec, factory = cfg.expert, expert_factory(cfg.expert)
    guard = options.guard_params(t.get("guard"))
    fallback_options = t.get("guard_expert_option") or []
    if fallback_options and guard is None:
        raise InputError("--guard-expert-option sets the guard's fallback expert: it needs --guard")
    if guard is not None and t.get("task"):
        raise InputError("--guard checks progress to one target; a moving task (--task) is not guarded")
    if guard is not None:
        if path == "expert":
            raise InputError("--guard guards a policy with its expert: `certify expert` has nothing to guard")
        from mpc_clone.workflows.evaluate import guarded

        fallback = options.guard_fallback(spec, fallback_options)
        label = "" if fallback is spec else f", fallback {fallback.label}"
        factory, name = guarded(factory, fallback, guard), f"guarded({name}{label})"
    cfg = replace(cfg, expert=spec)
    from mpc_clone.core.certify.run import certify_config

    preflight(spec, robot, specs_for(robot, certify_config(cfg), [0])[0][0])
    controller = as_controller(factory(robot), robot)  # the policy fits this arm, before any episode
    records = policy_records(path)
    return Setup(
        robot=robot, factory=factory, name=name, spec=spec, cfg=cfg, task=t, records=records,
        observation=controller.observation,
        policy={"given": args.policy, "path": str(path), "uri": uri, "name": name, "kind": records["kind"],
                "sha256": None if path == "expert" else policy_digest(path)},
    )  # fmt: skip


def task_of(args: argparse.Namespace) -> dict[str, Any]:
    """The episodes' task as the certificate records it (and ``--verify --rerun`` reads back)."""
    from mpc_clone.core.episodes import CERTIFY_STREAM

    return {
        "protocol": args.protocol, "steps": args.steps, "seed": args.seed, "stream": CERTIFY_STREAM,
        "region": args.region, "tolerance_m": args.tolerance, "actuation": args.actuation,
        "robot": args.robot, "site": args.site, "joints": args.joints, "non_arm": args.non_arm,
        "guard": args.guard, "perturbation": _perturbation_task(args),
        # only when given: the task of every certificate without it is unchanged
        **({"allow_contact": list(args.allow_contact)} if getattr(args, "allow_contact", None) else {}),
        **({"guard_expert_option": list(opts)} if (opts := getattr(args, "guard_expert_option", None)) else {}),
        **({"task": task.to_dict()} if not (task := options.task_from_args(args)).is_reach else {}),
    }  # fmt: skip


def _perturbation_task(args: argparse.Namespace) -> dict[str, Any] | None:
    """``--perturb`` as the task records it: the spec's fields (a file's too), None for nominal."""
    spec = options.perturbation_from_args(args)
    return None if spec.is_none else spec.to_dict()


def policy_records(path: str) -> dict[str, Any]:
    """The fingerprints and MLflow run a policy's own records hold (a checkpoint's ``mpc_clone``
    section, an export's manifest)."""
    if path == "expert":
        return {"kind": "expert", "dataset": None, "run_id": None, "tracking_uri": None}
    from mpc_clone.core.exported import FORMAT_OF_SUFFIX, is_exported, read_manifest

    p = Path(path)
    if p.is_dir() or is_exported(p) or p.suffix in FORMAT_OF_SUFFIX:
        manifest, _ = read_manifest(p)
        return {"kind": "export", "dataset": manifest.get("dataset"), "run_id": manifest.get("mlflow_run_id"),
                "tracking_uri": manifest.get("mlflow_tracking_uri")}  # fmt: skip
    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta

    meta = checkpoint_meta(p)
    return {"kind": "checkpoint", "dataset": meta.get("fingerprint"), "run_id": meta.get("mlflow_run_id"),
            "tracking_uri": meta.get("mlflow_tracking_uri")}  # fmt: skip


def fingerprints(setup: Setup) -> dict[str, Any]:
    return {
        "policy_sha256": setup.policy["sha256"],
        "robot_sha256": setup.robot.sha256,
        "expert_fingerprint": setup.spec.fingerprint(),
        "dataset_fingerprint": setup.records["dataset"],
    }


def run_episodes(console: Console, setup: Setup, args: argparse.Namespace, label: bool, what: str):
    """The certify episodes of ``setup.cfg`` with a progress bar (local workers or Ray actors)."""
    from mpc_clone.core.certify import run_certify

    mapper = None
    if args.backend == "ray":
        from mpc_clone.ray_backend import ray_mapper

        mapper = ray_mapper(args.address, setup.cfg.workers)
    done = 0
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    try:
        with Progress(*columns, console=console) as bar:
            task = bar.add_task(f"{what} {escape(setup.name)}", total=setup.cfg.episodes)

            def progress(d: int, total: int) -> None:
                nonlocal done
                done = d
                bar.update(task, completed=d)

            warm = warm_start(args.warm_start)
            return run_certify(setup.robot, setup.factory, setup.cfg, label, warm, progress, mapper)
    except KeyboardInterrupt as exc:
        raise Interrupted(f"{what} stopped after {done} of {setup.cfg.episodes} episodes; nothing written") from exc
