"""`mpc-clone evaluate`: one controller through the shared evaluator, beside the expert and the paper."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from mpc_clone import paper
from mpc_clone.core.evaluation import (
    EvalConfig,
    EvalResult,
    ExpertController,
    evaluate,
    expert_reference,
)
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import DEFAULT_ACTUATION


def resolve_controller(policy: str, robot_path: str | None, site: str, actuation: str | None):
    """(robot, factory, name, actuation) for ``expert`` or a checkpoint path."""
    if policy == "expert":
        return Robot(robot_path, site=site), ExpertController, "expert", actuation or DEFAULT_ACTUATION
    path = Path(policy)
    if path.suffix == ".ckpt" or path.is_file():
        from mpc_clone.lightning_modules.closed_loop import checkpoint_meta, load_checkpoint_policy

        meta = checkpoint_meta(path)
        if robot_path is not None:
            robot = Robot(robot_path, site=site)
        elif meta.get("robot_mjcf"):
            robot = Robot(xml=meta["robot_mjcf"], site=meta.get("site", site))
        else:
            robot = Robot(None, site=site)
        return (
            robot,
            partial(load_checkpoint_policy, str(path)),
            path.stem,
            actuation or meta.get("actuation", DEFAULT_ACTUATION),
        )
    raise FileNotFoundError(f"--policy must be 'expert' or a checkpoint file (.ckpt); not found: {policy}")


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
) -> tuple[EvalResult, dict[str, Any]]:
    robot, factory, name, cfg.actuation = resolve_controller(policy, robot_path, site, actuation)
    cfg.record_qpos = render
    with Progress(
        TextColumn(f"[bold]evaluate {name}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    ) as bar:
        task = bar.add_task("episodes", total=cfg.episodes)
        result = evaluate(
            robot, factory, cfg, name, latency_decisions, on_progress=lambda d, t: bar.update(task, completed=d)
        )
    if name == "expert":
        expert = json.loads(result.to_json())
    else:
        with console.status("expert on the same episodes (cached after the first run)"):
            expert = expert_reference(robot, cfg, latency_decisions)
    render_table(console, result.summary, expert)
    if out:
        payload = json.loads(result.to_json())
        payload["expert_reference"] = {k: v for k, v in expert.items() if k != "per_episode"}
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(payload, indent=2))
        console.print(f"wrote {out}")
    if render:
        import numpy as np

        from mpc_clone.core.render import render_episodes

        gif = Path(out).with_suffix(".gif") if out else Path(f"{name}-episodes.gif")
        episodes = [(np.array(e.qpos), np.array(e.target)) for e in result.episodes if e.qpos]
        if render_episodes(robot, episodes[:render], gif) is not None:
            console.print(f"wrote {gif}")
    return result, expert


def render_table(console: Console, policy: dict[str, Any], expert: dict[str, Any]) -> None:
    tols = list(policy["success_rate"])
    table = Table(
        title=f"closed loop: {policy['episodes']} episodes x {policy['steps']} steps, {policy['protocol']} protocol,"
        f" seed {policy['seed']}, {policy['actuation']} actuation"
    )
    table.add_column("controller")
    for t in tols:
        table.add_column(f"{float(t) * 100:.0f} cm", justify="right")
    for col in ("mean final error", "mean tracking error", "latency p50 / p99 µs", "failed"):
        table.add_column(col, justify="right")

    def cm(v: float | None) -> str:
        return "—" if v is None or v != v or v == float("inf") else f"{100 * v:.2f} cm"

    def row(label: str, s: dict[str, Any]) -> None:
        lat = s.get("latency_us") or {}
        table.add_row(
            label,
            *(f"{100 * s['success_rate'][t]:.1f} %" if t in s["success_rate"] else "—" for t in tols),
            cm(s["mean_final_error_m"]),
            cm(s["mean_tracking_error_m"]),
            f"{lat['p50']:.0f} / {lat['p99']:.0f}" if lat else "—",
            str(s.get("failed_episodes", 0)),
        )

    label = policy["controller"] + (f" ({policy['observation']})" if policy.get("observation") else "")
    row(f"[bold]{label}[/bold]", policy)
    if policy["controller"] != "expert":
        row("expert (same episodes)", expert)
    for ref in paper.CLOSED_LOOP:
        table.add_row(
            f"[dim]{ref.label}[/dim]",
            *(f"{100 * ref.success[t]:.1f} %" if t in ref.success else "—" for t in tols),
            cm(ref.mean_final_error_m),
            "—",
            f"mean {ref.latency_mean_us:.0f}",
            "—",
        )
    console.print(table)
