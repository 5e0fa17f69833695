"""`mpc-clone generate`, `mpc-clone check` and `mpc-clone benchmark generate`."""

from __future__ import annotations

import tempfile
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
from rich.table import Table

from mpc_clone.core.dataset import DatasetInfo
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.generation import GenerateResult, generate
from mpc_clone.core.robot import Robot


def run_generate(console: Console, robot: Robot, **kwargs) -> GenerateResult:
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

        result = generate(robot=robot, on_progress=on_progress, **kwargs)
    console.print(
        f"wrote {result.written} episodes ({result.samples} samples) to {result.path}"
        f"{f', skipped {result.skipped}' if result.skipped else ''}"
        f"{f', {result.already_done} were already there' if result.already_done else ''}"
        f" in {result.elapsed_s:.1f} s: {result.samples_per_s:.0f} samples/s"
    )
    console.print(f"episodes ending >= 1 cm from their target, by reason: {_counts(result.reasons)}")
    rej = result.target_rejection
    if rej.get("draws"):
        console.print(f"targets: {_rejection(rej)}")
    return result


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) if counts else "none"


def _rejection(rej: dict) -> str:
    by = _counts(rej.get("by_reason") or {})
    return f"{rej['draws']} draws for {rej['kept']} kept, {100 * rej['rejection_rate']:.1f} % rejected ({by})"


def run_relabel(console: Console, source, out, cfg) -> None:
    from mpc_clone.core.relabel import relabel

    with Progress(
        TextColumn("[bold]relabel"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    ) as bar:
        task = bar.add_task("copies", total=None)
        res = relabel(source, out, cfg, on_progress=lambda d, t: bar.update(task, completed=d, total=t))
    console.print(
        f"wrote {res.written} relabelled episodes ({res.labels} expert labels) to {res.path} in {res.elapsed_s:.1f} s:"
        f" {res.labels_per_s:.0f} labels/s. Train on both: --data.path '[{source}, {out}]'"
    )


def render_check(info: DatasetInfo, console: Console) -> None:
    h = info.header
    table = Table(title="dataset ok", show_header=False)
    table.add_column("field")
    table.add_column("value")
    rows = [
        ("files", ", ".join(str(p) for p in info.paths)),
        ("episodes", f"{info.episodes} kept, {info.skipped} skipped by the profile"),
        ("origins", ", ".join(f"{k}: {v}" for k, v in sorted(info.origins.items()))),
        ("samples", f"{info.samples} ({info.valid_samples} valid for training)"),
        (
            "reached 2 cm",
            f"{info.reached}/{info.episodes} ({100 * info.reached / max(info.episodes, 1):.1f} %)",
        ),
        ("profile", f"{h['profile']}  {h['profile_params']}"),
        ("robot", f"{h['n_joints']} joints, sha256 {str(h['robot_sha256'])[:12]}…, site {h['site']}"),
        ("actuation", f"{h['actuation']}, control period {h['control_period']} s"),
        ("seed / planned", f"{h['seed']} / {h['episodes_planned']} episodes, shard {h['shard']}"),
        (
            "complete",
            "yes" if info.complete else "[yellow]no: interrupted, finish it with generate --resume[/]",
        ),
        ("stop reasons", f"{_counts(info.stop_reasons)} (episodes ending >= 1 cm from their target)"),
        ("targets", _rejection(info.target_rejection) if info.target_rejection.get("draws") else "not recorded"),
        ("fingerprint", info.fingerprint),
    ]
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)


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
