"""The ``mpc-clone`` command: one entry point, one sub-command per job.

This module only builds the parser from the command modules and dispatches; each command's flags
(or settings) and its run function live in the module named after it (:data:`COMMANDS`). Only the
chosen command's module is imported, so ``mpc-clone --help`` and every command start without
loading what the others need.

One error boundary (:func:`main`): the project's error types (``core/errors.py``) print one line
``error: ...`` and exit 2; Ctrl-C prints one line ``interrupted: ...`` (what was kept) and exits
130; anything else is a bug: its traceback, then one line saying so, exit 1.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import import_module

from rich.console import Console
from rich.markup import escape

from mpc_clone.core.errors import InputError, MpcCloneError
from mpc_clone.workflows.console import make_console

DESCRIPTION = "Clone an IK + MPC expert into neural-network policies for MuJoCo arms: one sub-command per job."
REPORT = "the mpc-clone maintainers (the project's issue tracker)"  # where a bug, not an input error, goes


@dataclass(frozen=True)
class Command:
    """A sub-command: its module and how its arguments are read.

    ``kind`` ``argparse``: the module has ``add_arguments(parser)`` and ``run(args, console)``;
    ``settings``: ``main(argv, console)`` reads the arguments itself from a settings dataclass
    (jsonargparse, ``--config FILE``); ``lightning``: LightningCLI (``workflows/train.py``).
    """

    name: str
    module: str
    help: str
    kind: str = "argparse"


COMMANDS = (
    Command("generate", "generate", "write expert demonstrations to HDF5"),
    Command("check", "check", "validate a dataset (file, list of files or shard directory)"),
    Command("relabel", "relabel", "perturbed copies of demonstration states, labelled by the expert at that state"),
    Command("evaluate", "evaluate", "closed-loop success and latency of the expert, a checkpoint or an export"),
    Command("robustness", "robustness", "the expert and policies on each perturbation axis alone and the presets"),
    Command("robustness-merge", "robustness_merge", "one robustness sweep from sweeps run in parts (their JSON)"),
    Command("certify", "certify", "a certified failure rate and action-error bound of a policy, as a certificate"),
    Command("export", "export", "TorchScript, ONNX and NumPy files of a checkpoint, parity-checked"),
    Command("export-data", "export_data", "demonstrations in another library's dataset layout (LeRobot v3.0)"),
    Command("compose", "compose", "a Cartesian-goal policy: a learned IK and a joint-goal checkpoint, one export"),
    Command("benchmark", "benchmark", "latency and throughput ratios, measured side by side"),
    Command("dagger", "dagger", "DAgger rounds with the MPC as oracle, selected on a validation seed", "settings"),
    Command("study", "study.command", "the paper's whole study on Ray Tune, beside its numbers (docs/RESULTS.md)",
            "settings"),
    Command("demo", "demo", "the main job: data, MLP_Deep fit, closed-loop evaluation (see README)", "settings"),
    *(Command(name, "train", f"LightningCLI {name} (see `mpc-clone {name} --help`)", "lightning")
      for name in ("fit", "validate", "test", "predict")),
)  # fmt: skip
BY_NAME = {c.name: c for c in COMMANDS}


class Parser(argparse.ArgumentParser):
    """argparse, whose mistakes are one line (not a usage dump) through the error boundary."""

    def error(self, message: str):
        raise InputError(f"{self.prog}: {message} (see {self.prog} --help)")


def command_module(command: Command):
    return import_module(f"mpc_clone.workflows.{command.module}")


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The top-level parser for ``argv``: the chosen command's module adds its flags (the others
    are listed by name and help only)."""
    chosen = argv[0] if argv else None
    parser = Parser(prog="mpc-clone", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for c in COMMANDS:
        # settings and LightningCLI commands read their own arguments (and answer their own --help)
        p = sub.add_parser(c.name, help=c.help, description=c.help, add_help=c.kind == "argparse")
        if c.name == chosen and c.kind == "argparse":
            module = command_module(c)
            if c.name == "benchmark":  # its sub-commands are modules too: only the chosen one is imported
                module.add_arguments(p, argv[1] if len(argv) > 1 else None)
            else:
                module.add_arguments(p)
            p.set_defaults(run=module.run)
    return parser


def _one_blas_thread() -> None:
    """One BLAS/OpenMP thread for the processes this command starts (latencies are per-thread
    figures, and workers must not oversubscribe the machine). Set at call time, not at import."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def dispatch(argv: list[str], console: Console, from_command_line: bool) -> None:
    command = BY_NAME.get(argv[0]) if argv else None
    if command is not None and command.kind == "lightning":
        # LightningCLI reads sys.argv itself when run from the shell; args= is for Python callers
        command_module(command).cli_main(None if from_command_line else argv)
        return
    if command is not None and command.kind == "settings":
        command_module(command).main(argv[1:], console)
        return
    args = build_parser(argv).parse_args(argv)
    args.run(args, console)


def main(argv: list[str] | None = None) -> int:
    from mpc_clone.core import interrupts

    from_command_line = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    console = make_console()
    _one_blas_thread()
    restore = interrupts.install()
    try:
        dispatch(argv, console, from_command_line)
    except BaseException as exc:  # the boundary: every exit of a command goes through here
        return _ending(exc, console)
    finally:
        restore()
    return 0


def _ending(exc: BaseException, console: Console) -> int:
    from mpc_clone.core import interrupts

    if interrupts.was_interrupt(exc):
        what = str(exc) if isinstance(exc, KeyboardInterrupt) and str(exc) else ""
        console.print(f"interrupted{': ' + what if what else ''}", soft_wrap=True, markup=False, highlight=False)
        return 130
    if isinstance(exc, SystemExit):  # argparse (usage, exit 2), --help/--print_config (exit 0)
        if exc.code is None or isinstance(exc.code, int):
            return int(exc.code or 0)
        console.print(str(exc.code), soft_wrap=True, markup=False)
        return 1
    if isinstance(exc, (MpcCloneError,)):
        console.print(f"[bold red]error:[/bold red] {escape(str(exc))}", soft_wrap=True, highlight=False)
        return 2
    traceback.print_exception(exc)
    console.print(
        f"[bold red]this is a bug in mpc-clone, not a problem with your input:[/bold red] please report it with"
        f" the command and the traceback above to {REPORT}",
        soft_wrap=True,
    )
    return 1


if __name__ == "__main__":
    sys.exit(main())
