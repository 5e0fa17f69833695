"""`mpc-clone certify POLICY`: a certified failure rate and action-error bound, as a certificate.

N fresh episodes (``ceil(ln delta / ln(1 - eps))``, or ``--episodes``) of the evaluator, from the
certify stream no other command draws from (:data:`mpc_clone.core.episodes.CERTIFY_STREAM`: fresh
for any ``--seed``); success = the end-effector error after the last step below ``--tolerance``.
The failure rate gets its exact one-sided Clopper-Pearson upper bound at ``--confidence``; one
on-policy state per episode is labelled by the expert for the action-error bound
(:mod:`mpc_clone.core.certify`). The certificate goes to ``--out`` and, when the policy has an
MLflow run, onto that run as an artifact (``certificates/``).

``mpc-clone certify --verify CERT.json POLICY`` checks a certificate against a policy: its claims
from its own counts, the policy's hash and fingerprints, and with ``--rerun K`` its first K episodes
run again. The policy is resolved as ``evaluate`` resolves it (a checkpoint, an export folder or
file, ``models:/...``, or ``expert``); every flag and file is checked before the first episode.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape

from mpc_clone.core.errors import InputError
from mpc_clone.core.sim import ACTUATION_MODES
from mpc_clone.workflows import options
from mpc_clone.workflows.certify_setup import (
    Setup,
    fingerprints,
    perturbation_record,
    resolve,
    run_episodes,
    warm_start,
)

MAX_EPISODES_WITHOUT_YES = 50_000  # more episodes than this only with --yes (an hour or more here)
WARM_START_HELP = (
    "the expert labels the sampled on-policy state after the K states the policy visited just before it, in"
    " order (its warm start, as DAgger and relabel label states); 'prefix' labels the episode up to the state"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "policy", nargs="?", help="'expert', a checkpoint, an export (folder or file) or models:/NAME/VERSION"
    )
    p.add_argument("--verify", default=None, metavar="CERT.json", help="check this certificate against POLICY")
    p.add_argument("--rerun", type=int, default=0, metavar="K", help="--verify: run the first K episodes again")
    p.add_argument("--fail-rate", type=float, default=0.001, help="eps: the failure rate to certify (default 0.001)")
    p.add_argument("--confidence", type=float, default=0.99, help="1 - delta (default 0.99)")
    p.add_argument("--tolerance", type=float, default=0.01, help="success: final error below this, m (default 0.01)")
    p.add_argument("--episodes", type=int, default=None, help="override the computed episode count N")
    p.add_argument("--yes", action="store_true", help=f"run more than {MAX_EPISODES_WITHOUT_YES:,} episodes")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0, help="seed of the certify stream (fresh episodes for any seed)")
    p.add_argument("--protocol", choices=("paper", "random-start"), default="paper")
    options.add_region_argument(p)
    options.add_robot_arguments(p)
    p.add_argument("--actuation", choices=ACTUATION_MODES, default=None, help="default: the policy's data")
    p.add_argument("--force-robot", action="store_true", help="certify on a --robot other than the policy's own")
    p.add_argument("--force-unchecked", action="store_true", help="certify an export without its parity record")
    options.add_guard_argument(p)
    options.add_perturb_argument(p, "the plant of the episodes (the same draw per episode for policy and expert)")
    options.add_task_argument(p, "what the episodes follow (success: the error to the reference's last point)")
    options.add_expert_arguments(p)  # `certify expert`: which expert (a policy's comes from its data)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="worker processes or Ray actors")
    p.add_argument("--address", default=None, help="--backend ray: a Ray cluster's address (default: a local Ray)")
    p.add_argument("--no-action-bound", action="store_true", help="skip the action-error bound (no expert solves)")
    p.add_argument("--warm-start", default="4", metavar="K|prefix", help=WARM_START_HELP)
    p.add_argument("--out", default=None, help="the certificate JSON (never written over: see --overwrite)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-mlflow", action="store_true", help="do not log the certificate on the policy's MLflow run")
    options.add_tracking_argument(p)


def check_flags(args: argparse.Namespace) -> tuple[float, float, int, str]:
    """``(eps, delta, N, where N came from)``, every flag checked (each error names its flag)."""
    from mpc_clone.core.certify import check_rate, episodes_needed

    eps = check_rate(args.fail_rate, "--fail-rate")
    delta = 1.0 - check_rate(args.confidence, "--confidence")
    options.positive(args.tolerance, "--tolerance")
    options.seed(args.seed)
    options.at_least(args.steps, 1, "--steps")
    options.at_least(args.workers, 1, "--workers")
    warm_start(args.warm_start)
    options.guard_params(args.guard)
    options.task_from_args(args)
    if args.region:
        from mpc_clone.core.targets import parse_region

        parse_region(args.region)
    if args.episodes is not None:
        options.at_least(args.episodes, 1, "--episodes")
    n, source = (args.episodes, "--episodes") if args.episodes else (episodes_needed(eps, delta), "computed")
    if n > MAX_EPISODES_WITHOUT_YES and not args.yes:
        raise InputError(
            f"--fail-rate {eps:g} at --confidence {1 - delta:g} needs {n:,} episodes (more than"
            f" {MAX_EPISODES_WITHOUT_YES:,}): pass --yes to run them, or --episodes N for the bound N gives"
        )
    if args.policy is None:
        raise InputError("certify needs a POLICY: 'expert', a checkpoint, an export or models:/NAME/VERSION")
    return eps, delta, n, source


def run(args: argparse.Namespace, console: Console) -> None:
    if args.verify is not None:
        from mpc_clone.workflows.certify_verify import run_verify

        run_verify(args, console)
        return
    if args.rerun:
        raise InputError("--rerun re-runs episodes of a certificate: it goes with --verify CERT.json")
    eps, delta, n, source = check_flags(args)
    if args.out:
        options.writable_file(args.out, "--out", overwrite=args.overwrite, hint=": pass --overwrite to replace it")
    setup = resolve(args, n)
    cert = certify(console, setup, args, eps, delta, source)
    from mpc_clone.workflows.certify_report import log_certificate, render_certificate

    render_certificate(console, cert)
    if args.out:
        write_json(Path(args.out), cert)
        console.print(f"wrote {escape(str(args.out))}")
    if not args.no_mlflow:
        line = log_certificate(cert, setup.records, args.tracking_uri)
        if line:
            console.print(escape(line), soft_wrap=True)


def certify(
    console: Console, setup: Setup, args: argparse.Namespace, eps: float, delta: float, source: str
) -> dict[str, Any]:
    """Run the episodes of ``setup`` and return the certificate."""
    from mpc_clone import __version__
    from mpc_clone.core.certify import build_certificate
    from mpc_clone.core.evaluation.results import summarize

    t0 = time.perf_counter()
    label = not args.no_action_bound
    out = run_episodes(console, setup, args, label, "certify")
    cfg = setup.cfg
    summary = summarize(setup.name, setup.observation, setup.robot, cfg, out.results, out.warnings, None,
                        out.wall_time_s, cfg.expert.closed_loop_cost(setup.robot).name)  # fmt: skip
    keep = ("controller", "observation", "actuation", "success_rate", "first_passage_rate", "mean_final_error_m",
            "median_final_error_m", "failed_episodes", "failure_reasons", "stop_reasons", "saturated_substeps",
            "action_bound_steps", "mujoco_warnings", "target_rejection", "fallback_steps",
            "fallback_episodes")  # fmt: skip
    if not cfg.task.is_reach:  # a moving task's record and tracking metrics; a reach certificate is as it was
        keep += ("task", "task_fingerprint", "tracking")
    units = "rad/s^2" if cfg.actuation == "computed_torque" else "N*m"
    return build_certificate(
        policy=setup.policy, fingerprints=fingerprints(setup), task=setup.task | {"expert": cfg.expert.label},
        perturbation=perturbation_record(cfg), tolerance=setup.task["tolerance_m"], eps=eps, delta=delta,
        results=out.results, samples=out.samples if label else None, warm_start=warm_start(args.warm_start),
        action_units=units, evaluation={k: summary.get(k) for k in keep},
        wall_time_s=time.perf_counter() - t0, version=__version__,
        created_utc=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), episodes_source=source,
    )  # fmt: skip


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` whole or not at all (a temporary sibling renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(payload, indent=1, allow_nan=False))
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
