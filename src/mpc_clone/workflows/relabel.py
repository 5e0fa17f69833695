"""`mpc-clone relabel`: perturbed copies of demonstration states, each labelled by the expert at
the perturbed state (:mod:`mpc_clone.core.relabel`), written to a new file read beside the data.

``relabel`` has no ``--resume``: it never writes over an existing file, and a run that fails or
is interrupted removes its partial output.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mpc_clone.core.dataset import resolve_paths
from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.core.relabel import RelabelConfig
from mpc_clone.workflows import options


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, nargs="+", help="the demonstrations (files or a shard directory)")
    p.add_argument("--out", required=True, help="HDF5 file of the copies (read it together with --data)")
    p.add_argument("--q-noise", type=float, default=0.05, help="std of the joint-angle perturbation, rad")
    p.add_argument("--qd-noise", type=float, default=0.1, help="std of the joint-velocity perturbation, rad/s")
    p.add_argument("--copies", type=int, default=1, help="perturbed copies per episode")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations")
    p.add_argument("--workers", type=int, default=2)


def run(args: argparse.Namespace, console: Console) -> None:
    options.non_negative(args.q_noise, "--q-noise")
    options.non_negative(args.qd_noise, "--qd-noise")
    options.at_least(args.copies, 1, "--copies")
    options.seed(args.seed)
    options.at_least(args.workers, 1, "--workers")
    sources = resolve_paths(args.data)  # every --data exists (a missing one: named)
    if any(options.same_file(src, args.out) for src in sources):
        raise InputError(
            f"--out {args.out} is one of the --data files: relabel writes its copies to a new file (read both"
            f" with --data.path '[DATA, OUT]'); choose another --out"
        )
    hint = ": relabel never writes over a file (it has no --resume); choose another --out or delete it"
    options.writable_file(args.out, "--out", hint=hint)
    cfg = RelabelConfig(args.q_noise, args.qd_noise, args.copies, args.seed, args.workers)
    run_relabel(console, args.data if len(args.data) > 1 else args.data[0], args.out, cfg)


def run_relabel(console: Console, source, out: str | Path, cfg: RelabelConfig) -> None:
    """Relabel with a progress bar; a failed or interrupted run leaves no partial ``out``."""
    from mpc_clone.core.relabel import relabel

    out = Path(out)
    existed = out.exists()
    try:
        with Progress(
            TextColumn("[bold]relabel"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
        ) as bar:
            task = bar.add_task("copies", total=None)
            res = relabel(source, out, cfg, on_progress=lambda d, t: bar.update(task, completed=d, total=t))
    except BaseException as exc:
        if not existed:
            out.unlink(missing_ok=True)
        if isinstance(exc, KeyboardInterrupt):
            raise Interrupted(f"nothing kept (relabel has no --resume; the partial {out} was removed)") from exc
        raise
    sources = source if isinstance(source, (list, tuple)) else [source]
    both = "[" + ", ".join(str(p) for p in [*sources, out]) + "]"
    console.print(
        escape(
            f"wrote {res.written} relabelled episodes ({res.labels} expert labels) to {res.path} in"
            f" {res.elapsed_s:.1f} s: {res.labels_per_s:.0f} labels/s. Train on both: --data.path '{both}'"
        )
    )
