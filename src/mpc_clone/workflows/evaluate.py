"""`mpc-clone evaluate`: one controller through the shared evaluator, beside the expert and the paper.

Before the first episode: every count, the region, the output (never written over unless
``--overwrite``), the policy (a checkpoint, an export with its parity record, ``expert``, or a
registered policy ``models:/NAME/VERSION``, resolved to its export folder first) and its robot
(a ``--robot`` other than the policy's own is refused unless ``--force-robot``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from mpc_clone import paper
from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.core.evaluation import EvalConfig, EvalResult, evaluate, evaluate_with_expert, expert_factory, specs_for
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import preflight
from mpc_clone.core.experts.registry import expert_spec_from_header
from mpc_clone.core.robot import DEFAULT_NON_ARM, Robot
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION
from mpc_clone.core.targets import parse_region, reason_text
from mpc_clone.workflows import options
from mpc_clone.workflows.tracking_view import render_tracking, tracking_figure

FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--policy",
        required=True,
        help="'expert', a checkpoint (.ckpt) written by fit, an export, or a registered policy (models:/NAME/VERSION,"
        " models:/NAME@ALIAS, models:/NAME/latest)",
    )
    options.add_tracking_argument(p)
    options.add_expert_arguments(p)  # --policy expert: which expert (a policy's comes from its data)
    options.add_perturb_argument(p, "the plant every controller runs on (the same draw per episode)")
    options.add_task_argument(
        p, "what the end effector follows in every episode (the same reference per episode; default: the task the"
        " policy was trained on, reach for --policy expert)",
    )
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    options.add_robot_arguments(p)
    p.add_argument("--out", default=None, help="summary + per-episode JSON (never written over: see --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="write --out (and its .gif) over existing files")
    p.add_argument("--protocol", choices=("paper", "random-start"), default="paper")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--actuation", choices=ACTUATION_MODES, default=None, help="default: the policy's data")
    p.add_argument("--latency-decisions", type=int, default=2000, help="batch-1 decisions timed (0: skip)")
    p.add_argument("--render", type=int, default=0, help="save a GIF of the first N episodes")
    p.add_argument(
        "--figure", default=None, metavar="PATH",
        help="save a figure (.png/.pdf/.svg) of the first --figure-episodes episodes: reference and end-effector"
        " path in 3-D, error over time",
    )  # fmt: skip
    p.add_argument("--figure-episodes", type=int, default=3, help="episodes in --figure (default 3)")
    options.add_region_argument(p)
    options.add_guard_argument(p)
    p.add_argument(
        "--force-robot", action="store_true", help="evaluate a policy on a --robot other than the one it was trained on"
    )
    p.add_argument(
        "--force-unchecked",
        action="store_true",
        help="evaluate an export whose manifest has no parity record (an interrupted or refused export)",
    )


def run(args: argparse.Namespace, console: Console) -> None:
    options.seed(args.seed)
    options.at_least(args.latency_decisions, 0, "--latency-decisions")
    options.at_least(args.render, 0, "--render")
    options.at_least(args.figure_episodes, 1, "--figure-episodes")
    task = options.task_from_args(args)
    if args.region:
        parse_region(args.region)
    guard = options.guard_params(args.guard)
    if args.guard_expert_option and guard is None:
        raise InputError("--guard-expert-option sets the guard's fallback expert: it needs --guard")
    if guard is not None and args.policy == "expert":
        raise InputError("--guard guards a policy with its expert: --policy expert has nothing to guard")
    cfg = EvalConfig(
        episodes=args.episodes,
        steps=args.steps,
        seed=args.seed,
        protocol=args.protocol,
        workers=args.workers,
        sampler=args.region or "auto",
        perturbation=options.perturbation_from_args(args),
        task=task,
    )  # checks the counts; the plant (actuation, control period) comes from the policy in run_evaluate
    if args.policy == "expert":
        cfg = replace(cfg, expert=options.expert_from_args(args, actuation=args.actuation))
    elif args.task is None:  # a policy is scored on the task it was trained for, unless --task says otherwise
        cfg = replace(cfg, task=policy_task(args.policy))
    if args.policy != "expert" and (args.expert or args.expert_options or args.expert_option):
        raise InputError(
            "--expert chooses the expert of --policy expert; a checkpoint's or an export's expert is the one its"
            " data was labelled by (recorded in it)"
        )
    if args.out:
        options.writable_file(args.out, "--out", overwrite=args.overwrite, hint=": pass --overwrite to replace it")
        if args.render:
            gif = Path(args.out).with_suffix(".gif")
            options.writable_file(gif, "--out (its --render GIF)", overwrite=args.overwrite,
                                  hint=": pass --overwrite to replace it")  # fmt: skip
    if args.figure:
        if Path(args.figure).suffix.lower() not in FIGURE_SUFFIXES:
            raise InputError(f"--figure {args.figure}: the file must end in one of {', '.join(FIGURE_SUFFIXES)}")
        options.writable_file(args.figure, "--figure", overwrite=args.overwrite,
                              hint=": pass --overwrite to replace it")  # fmt: skip
    policy, policy_uri = options.resolve_policy(args.policy, args.tracking_uri)
    run_evaluate(
        console, policy, cfg, args.robot, args.site, args.out, args.actuation, args.latency_decisions,
        args.render, joints=options.joint_names(args.joints), non_arm=args.non_arm, force_robot=args.force_robot,
        force_unchecked=args.force_unchecked, policy_uri=policy_uri, guard=guard, allow_contact=args.allow_contact,
        guard_expert=args.guard_expert_option,
        figure=args.figure, figure_episodes=args.figure_episodes,
    )  # fmt: skip


def check_parity(manifest: dict[str, Any], folder: Path, force: bool) -> None:
    """An export is trusted only with the parity record ``mpc-clone export`` writes last."""
    if force:
        return
    parity = manifest.get("parity") or {}
    scaled, tol = parity.get("max_scaled_diff") or parity.get("max_abs_diff"), parity.get("tolerance")
    if not scaled or tol is None:
        raise InputError(
            f"{folder} has no parity record in its manifest.json (an interrupted or refused export?): export it"
            " again, or pass --force-unchecked to evaluate it anyway"
        )
    bad = {f: d for f, d in scaled.items() if not d <= tol}
    if bad:
        raise InputError(
            f"{folder} failed its parity check at export ({bad} above {tol:g}): export it again, or pass"
            " --force-unchecked to evaluate it anyway"
        )


def resolve_controller(
    policy: str,
    robot_path: str | None,
    site: str,
    actuation: str | None,
    joints: list[str] | None = None,
    non_arm: str | None = None,
    force_robot: bool = False,
    force_unchecked: bool = False,
    allow_contact: list[str] | None = None,
):
    """(robot, factory, name, expert or None) for ``expert``, a checkpoint or an exported policy.

    ``expert`` is the plant and the expert the policy was trained against (from the checkpoint's
    dataset header or the export's manifest): the evaluation runs on that plant and compares
    with that expert. ``actuation`` overrides its actuation mode. A ``robot_path`` whose robot is
    not the policy's is refused unless ``force_robot``; an export without its parity record unless
    ``force_unchecked``."""
    arm = (joints, non_arm or DEFAULT_NON_ARM, allow_contact)
    override = {"actuation": actuation} if actuation else {}
    given = options.load_robot(robot_path, site, *arm) if robot_path is not None else None
    if policy == "expert":  # the caller's expert (EvalConfig.expert), with ``actuation`` if given
        return given or options.load_robot(None, site, *arm), None, "expert", None
    path = Path(policy)
    from mpc_clone.core.exported import FORMAT_OF_SUFFIX, is_exported

    if path.is_dir() or is_exported(path) or path.suffix in FORMAT_OF_SUFFIX:  # no Lightning import here
        from mpc_clone.core.exported import export_robot, load_exported, manifest_expert, read_manifest

        manifest, folder = read_manifest(path)  # a folder without manifest.json: named
        check_parity(manifest, folder, force_unchecked)
        trained = export_robot(folder, site)
        if given is not None:
            options.refuse_other_robot(trained, manifest.get("robot_sha256"), given, str(folder), force_robot)
        robot = given or trained or options.load_robot(None, site, *arm)
        fmt = None if path.is_file() else "numpy"
        name = f"{manifest.get('name', folder.name)} [{'numpy' if fmt else path.suffix.lstrip('.')}]"
        load_exported(str(path), fmt, name=name)  # a corrupt file fails here, before any episode
        return robot, partial(load_exported, str(path), fmt, name=name), name, manifest_expert(manifest, **override)
    if path.suffix == ".ckpt" or path.is_file():
        from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
        from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy

        meta = checkpoint_meta(path)
        trained = Robot.from_header(meta, site=site) if meta.get("robot_mjcf") else None
        if given is not None:
            options.refuse_other_robot(trained, meta.get("robot_sha256"), given, str(path), force_robot)
        robot = given or trained or options.load_robot(None, site, *arm)
        if "actuation" in meta and "control_period" in meta:
            spec = expert_spec_from_header(meta)
            spec = spec.with_actuation(actuation) if actuation else spec
        else:  # a checkpoint without its dataset header: the defaults
            spec = ExpertSpec(actuation=actuation or DEFAULT_ACTUATION)
        return robot, partial(load_checkpoint_policy, str(path)), path.stem, spec
    raise InputError(
        f"--policy must be 'expert', a checkpoint (.ckpt) or an exported policy (a directory written by"
        f" `mpc-clone export`, or its .npz/.onnx/.pt); not found: {policy}"
    )


def policy_task(policy: str):
    """The task of a policy's training data (a checkpoint's copy of its header, an export's manifest);
    reach when it records none, or when ``policy`` is not a file this command reads (it refuses it later)."""
    from mpc_clone.core.task import REACH, TaskSpec

    path = Path(policy)
    record: Any = None
    if path.suffix == ".ckpt" and path.is_file():
        from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta

        record = checkpoint_meta(path).get("task")
    elif path.exists():
        from mpc_clone.core.exported import read_manifest

        try:
            record = read_manifest(path)[0].get("task")
        except InputError:
            return REACH
    if not record:
        return REACH
    return TaskSpec.from_dict(json.loads(record) if isinstance(record, str) else record)


def run_evaluate(
    console: Console,
    policy: str,
    cfg: EvalConfig,
    robot_path: str | None = None,
    site: str = "ee_site",
    out: str | None = None,
    actuation: str | None = None,
    latency_decisions: int = 2000,
    render: int = 0,
    joints: list[str] | None = None,
    non_arm: str | None = None,
    force_robot: bool = False,
    force_unchecked: bool = False,
    policy_uri: str | None = None,
    guard: Any = None,
    allow_contact: list[str] | None = None,
    figure: str | None = None,
    figure_episodes: int = 3,
    guard_expert: list[str] | None = None,
) -> tuple[EvalResult, dict[str, Any]]:
    """Evaluate ``policy`` (resolved: ``expert``, a checkpoint or an export folder or file) on ``cfg``
    beside the expert; ``policy_uri`` (the ``models:/`` URI it was resolved from) goes into the JSON;
    ``guard`` (:class:`~mpc_clone.core.evaluation.guard.GuardParams`) runs the policy under the guard,
    whose fallback is the policy's expert with the ``guard_expert`` settings (``KEY=VALUE``) on top;
    ``figure``: a figure of the first ``figure_episodes`` episodes (their trajectories are recorded)."""
    robot, factory, name, spec = resolve_controller(
        policy, robot_path, site, actuation, joints, non_arm, force_robot, force_unchecked, allow_contact
    )
    options.report_contacts(console, robot)
    if guard is not None and not cfg.task.is_reach:
        raise InputError(f"--guard checks progress to one target; the task {cfg.task.label} moves (guard reach tasks)")
    if guard is not None and factory is not None:
        fallback = options.guard_fallback(spec, guard_expert)
        label = "" if fallback is spec else f", fallback {fallback.label}"
        factory, name = guarded(factory, fallback, guard), f"guarded({name}{label})"
    if spec is None:
        spec = cfg.expert.with_actuation(actuation) if actuation else cfg.expert
    cfg = replace(cfg, expert=spec, record_qpos=render, record_trajectories=cfg.record_trajectories or bool(figure))
    if factory is None:  # the expert, on the plant being evaluated
        factory = expert_factory(cfg.expert)
    # the expert (evaluated, or the reference) decides once here first: a user's controller that
    # cannot be built or decides nothing usable is one error before any episode
    preflight(cfg.expert, robot, specs_for(robot, cfg, [0])[0][0])
    done = 0
    try:
        columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=console) as bar:
            task = bar.add_task(f"evaluate {escape(name)}", total=cfg.episodes)

            def progress(d: int, t: int) -> None:
                nonlocal done
                done = d
                bar.update(task, completed=d)

            if name == "expert":
                result = evaluate(robot, factory, cfg, name, latency_decisions, on_progress=progress)
                expert = json.loads(result.to_json())
            else:  # the expert on the same episodes: a second bar while it is computed (cached after the first run)
                expert_task: list[int] = []

                def expert_progress(d: int, total: int) -> None:
                    if not expert_task:
                        expert_task.append(bar.add_task("expert, same episodes (cached after)", total=total))
                    bar.update(expert_task[0], completed=d)

                result, expert = evaluate_with_expert(
                    robot, factory, cfg, name, latency_decisions, on_progress=progress,
                    on_expert_progress=expert_progress,
                )  # fmt: skip
    except KeyboardInterrupt as exc:
        raise Interrupted(f"evaluate stopped after {done} of {cfg.episodes} episodes; nothing written") from exc
    render_table(console, result.summary, expert)
    render_tracking(console, result.summary, expert)
    render_stops(console, result.summary)
    if name != "expert":
        render_stops(console, expert)
    if out:
        payload = json.loads(result.to_json())
        if policy_uri is not None:
            payload["policy_uri"] = policy_uri
        payload["expert_reference"] = {k: v for k, v in expert.items() if k != "per_episode"}
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(payload, indent=2))
        console.print(f"wrote {escape(str(out))}")
    if figure:
        console.print(f"wrote {escape(str(tracking_figure(result.episodes[:figure_episodes], figure)))}")
    if render:
        import numpy as np

        from mpc_clone.core.render import render_episodes

        gif = Path(out).with_suffix(".gif") if out else Path(f"{name}-episodes.gif")
        episodes = [(np.array(e.qpos), np.array(e.target)) for e in result.episodes if e.qpos]
        if render_episodes(robot, episodes[:render], gif) is not None:
            console.print(f"wrote {escape(str(gif))}")
    return result, expert


def guarded(factory, spec, guard):
    """The picklable factory of ``factory``'s policy under the runtime guard, ``spec`` its expert."""
    from mpc_clone.core.evaluation.guard import guarded_factory

    return partial(guarded_factory, factory, spec, guard)


def render_stops(console: Console, summary: dict[str, Any]) -> None:
    """Why episodes ended 1 cm or more from their target, and how many target draws were rejected."""
    who = escape(str(summary.get("controller", "controller")))
    if str(summary.get("controller", "")).startswith("guarded(") and "fallback_steps" in summary:
        steps = summary["episodes"] * summary["steps"]
        console.print(
            f"{who}: the expert decided {summary['fallback_steps']} of {steps} steps"
            f" ({100 * summary['fallback_steps'] / steps:.2f} %) in {summary['fallback_episodes']} episodes"
        )
    reasons = summary.get("stop_reasons")
    if (summary.get("task") or {}).get("kind", "reach") != "reach":
        broken = ", ".join(f"{k} {v}" for k, v in (reasons or {}).items()) or "none"
        console.print(f"{who}: moving reference: no stall diagnosis (broken episodes: {broken})")
    elif reasons is not None:
        text = ", ".join(f"{k} {v}" for k, v in reasons.items()) if reasons else "none"
        console.print(f"{who}: episodes ending >= 1 cm from their target, by reason: {text}")
    chatter = summary.get("chatter")
    if chatter:
        console.print(
            f"{who}: chatter (the largest joint's std of the command over the last {chatter['steps']} steps):"
            f" median {chatter['median']:.3g}, p95 {chatter['p95']:.3g}, max {chatter['max']:.3g}"
        )
    rej = summary.get("target_rejection")
    if rej and rej.get("draws"):
        by = reason_text(rej.get("by_reason") or {}, rej.get("by_pair"))
        console.print(
            f"{who}: targets: {rej['draws']} draws for {rej['kept']} kept, {100 * rej['rejection_rate']:.1f} %"
            f" rejected{f' ({by})' if by else ''}"
        )


def plant_note(summary: dict[str, Any]) -> str:
    """``, plant perturbed (NAME)`` for a perturbed plant, else nothing."""
    pert = summary.get("perturbation") or {}
    return f", plant perturbed ({pert.get('name', 'custom')})" if summary.get("perturbation_fingerprint") else ""


def task_note(summary: dict[str, Any]) -> str:
    """``, task KIND (errors to the reference point of each step)`` for a moving task, else nothing."""
    kind = (summary.get("task") or {}).get("kind", "reach")
    return "" if kind == "reach" else f", task {escape(kind)} (errors to the reference point of each step)"


def render_table(console: Console, policy: dict[str, Any], expert: dict[str, Any]) -> None:
    """Our rows (final-error success with its 95 % lower bound, first passage, cost ratio) beside
    the expert on the same episodes and the paper's rows under the paper's own definition."""
    tols = list(policy["success_rate"])
    passage = [t for t in ("0.02", "0.03", "0.05") if t in policy["first_passage_rate"]]
    table = Table(
        title=f"closed loop: {policy['episodes']} episodes x {policy['steps']} steps, {policy['protocol']} protocol,"
        f" seed {policy['seed']}, {policy['actuation']} actuation{plant_note(policy)}{task_note(policy)}",
        caption="success at ε (%): error after the last step < ε (with its one-sided 95 % Wilson bound); first passage:"
        " error < ε at some step. The paper's rows are its own definition (2 cm: first passage with early stop;"
        " 3/5 cm: the error when the episode stopped), so they sit under first passage. Cost ratio: the episode's"
        " cost on the expert's own objective over the expert's, median. Mean final error over the episodes that"
        " did not fail.",
    )
    table.add_column("controller", no_wrap=True)
    for t in tols:  # compact headers: seven tiers and the paper's columns fit a 160-column terminal
        m = float(t)
        table.add_column(f"{m * 1000:g} mm" if m < 0.01 else f"{m * 100:g} cm", justify="right", no_wrap=True)
    table.add_column(
        "first passage " + "/".join(f"{float(t) * 100:g}" for t in passage) + " cm", justify="right", no_wrap=True
    )
    for col in ("mean final", "failed", "cost ratio", "p50/p99 µs"):
        table.add_column(col, justify="right", no_wrap=True)

    def cm(v: float | None) -> str:
        return "—" if v is None or v != v or v == float("inf") else f"{100 * v:.2f} cm"

    def pct(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:.1f}"

    def row(label: str, s: dict[str, Any]) -> None:
        lat = s.get("latency_us") or {}
        ratio = s.get("cost_ratio")
        table.add_row(
            label,
            *(pct(s["success_rate"].get(t)) for t in tols),
            "/".join(pct(s["first_passage_rate"].get(t)) for t in passage),
            cm(s["mean_final_error_m"]),
            str(s.get("failed_episodes", 0)),
            f"{ratio['median']:.3f}" if ratio else "—",
            f"{lat['p50']:.0f}/{lat['p99']:.0f}" if lat else "—",
        )
        lower = s.get("success_lower95")
        if lower:
            table.add_row("[dim]  lower 95 % bound[/dim]", *(f"[dim]{pct(lower.get(t))}[/dim]" for t in tols))

    label = policy["controller"] + (f" ({policy['observation']})" if policy.get("observation") else "")
    row(f"[bold]{escape(label)}[/bold]", policy)  # names like "mlp [onnx]" are not rich markup
    if policy["controller"] != "expert":
        row("expert (same episodes)", expert)
    for ref in paper.CLOSED_LOOP:
        table.add_row(
            f"[dim]{ref.label}[/dim]",
            *("—" for _ in tols),
            "/".join(pct(ref.success.get(t)) for t in passage),
            cm(ref.mean_final_error_m),
            "—",
            "—",
            f"mean {ref.latency_mean_us:.0f}",
        )
    console.print(table)
