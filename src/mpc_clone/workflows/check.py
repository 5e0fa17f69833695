"""`mpc-clone check FILE.h5 ...`: validate a dataset (a file, a list of files or a shard directory)."""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from mpc_clone.core.dataset import DatasetInfo, task_label, validate
from mpc_clone.core.experts.registry import record_label
from mpc_clone.workflows.generate import counts, rejection


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("paths", nargs="+", help="HDF5 files or shard directories, read as one dataset")


def run(args: argparse.Namespace, console: Console) -> None:
    render_check(validate(args.paths), console)


def plant_label(record: str | None) -> str:
    """``nominal``, or the perturbation each episode's plant was drawn from (domain randomisation)."""
    if not record:
        return "nominal"
    return f"perturbed per episode: {record}"


def render_check(info: DatasetInfo, console: Console) -> None:
    h = info.header
    table = Table(title="dataset ok", show_header=False)
    table.add_column("field")
    table.add_column("value")
    rows = [
        ("files", escape(", ".join(str(p) for p in info.paths))),
        ("episodes", f"{info.episodes} kept, {info.skipped} skipped by the profile"),
        ("origins", ", ".join(f"{k}: {v}" for k, v in sorted(info.origins.items()))),
        ("samples", f"{info.samples} ({info.valid_samples} valid for training)"),
        (
            "reached 2 cm",
            f"{info.reached}/{info.episodes} ({100 * info.reached / max(info.episodes, 1):.1f} %)",
        ),
        ("profile", escape(f"{h['profile']}  {h['profile_params']}")),
        ("robot", f"{h['n_joints']} joints, sha256 {str(h['robot_sha256'])[:12]}…, site {h['site']}"),
        ("expert", escape(record_label(h))),
        ("actuation", f"{h['actuation']}, control period {h['control_period']} s"),
        ("plant", escape(plant_label(h.get("perturbation")))),
        ("task", escape(task_label(h.get("task") or "")) + (" (a reference per episode)" if h.get("task") else "")),
        ("seed / planned", f"{h['seed']} / {h['episodes_planned']} episodes, shard {h['shard']}"),
        (
            "complete",
            "yes" if info.complete else "[yellow]no: interrupted, finish it with generate --resume[/]",
        ),
        ("stop reasons", f"{counts(info.stop_reasons)} (episodes ending >= 1 cm from their target)"),
        ("targets", rejection(info.target_rejection) if info.target_rejection.get("draws") else "not recorded"),
        ("fingerprint", info.fingerprint),
    ]
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)
