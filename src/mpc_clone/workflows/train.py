"""`mpc-clone fit | validate | test | predict`: LightningCLI with data -> model links and MLflow.

Configs compose left to right (``--config a.yaml --config b.yaml``: b overrides a), and the
packaged ``configs/base.yaml`` (trainer, logger, closed-loop callback, data, optimiser) is always
loaded first, as the parser's default config: ``--config configs/mlp_deep.yaml`` alone is
``--config configs/base.yaml --config configs/mlp_deep.yaml``.

``validate``, ``test`` and ``predict`` with ``--ckpt_path`` run only on the data and split of the
checkpoint's ``fit`` (its dataset fingerprint, split seed and fractions travel in the checkpoint):
on other data the held-out episodes may be training episodes of the checkpoint, so the CLI
refuses with one message unless ``--force_data true``.
"""

from __future__ import annotations

import logging
import re
import signal
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from importlib.resources import files
from typing import Any

from jsonargparse import ArgumentError, Namespace
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import RichProgressBar
from lightning.pytorch.cli import ArgsType, LightningCLI

from mpc_clone.callbacks import MLflowSaveConfigCallback, MpcMLFlowLogger, MpcProgressBar, RunCheckpoint
from mpc_clone.core.errors import InputError
from mpc_clone.datamodules import MPCDataModule
from mpc_clone.lightning_modules import BCPolicy
from mpc_clone.lightning_modules.checkpoint_io import CKPT_KEY, read_checkpoint

SUBCOMMANDS = ("fit", "validate", "test", "predict")
HELD_OUT_STAGES = ("validate", "test", "predict")  # stages that must see the fit's held-out episodes


class DataMismatchError(InputError):
    """A checkpoint is evaluated on data or a split other than its ``fit``'s."""


class CheckpointMismatchError(InputError):
    """A checkpoint was trained on another view, window or observation than the config's."""


# (message regex, category, module) of the warnings that Lightning 2.6 itself causes on every run
LIGHTNING_OWN_WARNINGS: list[tuple[str, type[Warning], str]] = [
    # torch >= 2.10 deprecates isinstance(spec, LeafSpec); Lightning's _pytree.py still does it per fit
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning, r"lightning\.pytorch\.utilities\._pytree"),
    # jsonargparse >= 4.49 deprecations of the API that LightningCLI calls (shown under pytest)
    (r"\s*``instantiate_classes`` was deprecated", DeprecationWarning, r"lightning\.pytorch\.cli"),
    (r"\s*``ArgumentParser\.add_instantiator`` was deprecated", DeprecationWarning, r"lightning\.pytorch\.cli"),
    (r"\s*skip_none parameter was deprecated", DeprecationWarning, r"lightning\.pytorch\.cli"),
    (r"\s*By default only one JsonargparseDeprecationWarning", Warning, r"lightning\.pytorch\.cli"),
]


def _no_litlogger_tip(record: logging.LogRecord) -> bool:
    message = record.getMessage()
    return not (message.startswith("💡 Tip:") and "litlogger" in message)


@contextmanager
def lightning_notices_filtered() -> Iterator[None]:
    """Silence, while the CLI runs, what Lightning prints on every run that is not about the user's
    run: the warnings of :data:`LIGHTNING_OWN_WARNINGS` (each its exact message, category and the
    Lightning module that raises it) and the "💡 Tip: ... litlogger" advertisement (an INFO record
    of Lightning's rank-zero logger). Every other warning and log line still prints."""
    loggers = [logging.getLogger(f"lightning.{pkg}.utilities.rank_zero") for pkg in ("pytorch", "fabric")]
    with warnings.catch_warnings():
        for message, category, module in LIGHTNING_OWN_WARNINGS:
            warnings.filterwarnings("ignore", message=message, category=category, module=module)
        for logger in loggers:
            logger.addFilter(_no_litlogger_tip)
        try:
            yield
        finally:
            for logger in loggers:
                logger.removeFilter(_no_litlogger_tip)


# lines of a jsonargparse error that say nothing about the problem itself
_NOISE = ("Does not validate against any of the Union subtypes", "Subtypes:", "Errors:", "Given value type:",
          "Given value:", "Expected a <class 'NoneType'>")  # fmt: skip
_KEY = re.compile(r'Parser key "([^"]+)":\s*(.*)$')
_CLASS = re.compile(r"Problem with given class_path '([^']+)':\s*(.*)$")


def flag_message(exc: BaseException) -> str:
    """One line from a jsonargparse error: the flag (the ``Parser key`` names down to the innermost
    problem, e.g. ``--model.net.hidden_dims``) and that problem. jsonargparse reports a bad value
    inside an injected class as a tree of every subtype it tried; the deepest line is the cause."""
    headers: list[tuple[int, str, str]] = []  # (indent, "key" | "class", name), outermost first
    best: tuple[int, str, list[tuple[int, str, str]]] | None = None
    for line in str(exc).splitlines():
        text = line.strip().lstrip("-").strip()
        if not text or text.startswith(_NOISE):
            continue
        indent = len(line) - len(line.lstrip(" -"))
        match = _KEY.match(text) or _CLASS.match(text)
        if match:
            kind = "key" if match.re is _KEY else "class"
            headers = [h for h in headers if h[0] < indent] + [(indent, kind, match.group(1))]
            if not match.group(2):
                continue
            indent, text = indent + 1, match.group(2)  # the problem on the header's own line
        if best is None or indent > best[0]:
            best = (indent, text, [h for h in headers if h[0] < indent])
    if best is None:
        return " ".join(str(exc).split())
    _, text, above = best
    flag = ".".join(name for _, kind, name in above if kind == "key")
    if above and above[-1][1] == "class":
        text = f"{above[-1][2]}: {text}"
    text = text if len(text) <= 300 else text[:297] + "..."
    return f"--{flag}: {text}" if flag else text


def config_path(name: str) -> str:
    """A config shipped with the package (``configs/<name>.yaml`` of the checkout, package data
    ``mpc_clone.configs`` of an installed wheel)."""
    path = files("mpc_clone.configs") / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no packaged config {name!r} ({path})")
    return str(path)


class MpcCLI(LightningCLI):
    """LightningCLI of the project: links, forced checkpointing, the fit's MLflow run reused."""

    def parse_arguments(self, parser, args: ArgsType) -> None:
        """As LightningCLI, without its warning about ``args`` next to a command line: ``args`` come
        from the project's own callers (``mpc-clone demo``, ``dagger``), whose ``sys.argv`` belongs
        to ``mpc-clone``'s parser, not to this one. ``args=None`` still reads ``sys.argv``."""
        if args is None:
            super().parse_arguments(parser, args)
        else:
            self.config = parser.parse_object(args) if isinstance(args, (dict, Namespace)) else parser.parse_args(args)
        # before LightningCLI itself loads --ckpt_path (to read its hyperparameters), which reports a
        # truncated file as torch's error without its name
        self._ckpt = self._checked_checkpoint()

    def _checked_checkpoint(self) -> dict | None:
        """The ``--ckpt_path`` checkpoint (None without one), read with one error naming the file, and
        refused when it was trained on another view, window or observation than the config gives
        (its weights would not fit the net the config builds)."""
        sub = self.config.get("subcommand")
        cfg = self.config.get(sub) if sub else None
        ckpt_path = cfg.get("ckpt_path") if cfg is not None else None
        if not ckpt_path or str(ckpt_path) in ("best", "last", "hpc") or str(ckpt_path).startswith("registry"):
            return None
        ckpt = read_checkpoint(ckpt_path)
        meta, data = ckpt.get(CKPT_KEY) or {}, cfg.get("data") or {}
        if "view" not in meta or not data:
            return ckpt
        given = {"view": data.get("view"), "observation": data.get("observation")}
        given["window"] = data.get("window") if given["view"] == "window" else 1
        trained = {key: meta.get(key) for key in given}
        if any(trained[k] is not None and trained[k] != given[k] for k in given):

            def describe(d: dict) -> str:
                return f"the {d['view']} view, window {d['window']}, observation {d['observation']}"

            flags = f"--data.view {trained['view']} --data.observation {trained['observation']}"
            flags += f" --data.window {trained['window']}" if trained["view"] == "window" else ""
            raise CheckpointMismatchError(
                f"{ckpt_path} was trained on {describe(trained)}, but the config gives {describe(given)}: use the"
                f" fit's config or {flags}"
            )
        return ckpt

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument(
            "--force_data",
            type=bool,
            default=False,
            help="validate/test/predict a --ckpt_path on a dataset or split other than its fit's (its held-out"
            " episodes may then include the checkpoint's training episodes)",
        )
        net = "model.init_args.net.init_args"
        parser.link_arguments("data.obs_dim", f"{net}.input_dim", apply_on="instantiate")
        parser.link_arguments("data.act_dim", f"{net}.output_dim", apply_on="instantiate")
        parser.link_arguments("data.window", "model.init_args.input_window", apply_on="instantiate")
        parser.link_arguments("data.observation", "model.init_args.observation", apply_on="parse")
        # the observer mode: the data's offset-free expert's observer, recorded in the checkpoint
        parser.link_arguments("data.observer_params", "model.init_args.observer", apply_on="instantiate")
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")

    def before_instantiate_classes(self) -> None:
        sub = self.subcommand
        cfg = self.config.get(sub, self.config) if sub else self.config
        if cfg.get("trainer", {}).get("enable_progress_bar") is False:
            # the rich bar is a default, not a requirement: --trainer.enable_progress_bar false wins
            self.trainer_defaults["callbacks"] = [
                c for c in self.trainer_defaults.get("callbacks", []) if not isinstance(c, RichProgressBar)
            ]
        self._fit_data: dict[str, Any] | None = None
        ckpt_path = cfg.get("ckpt_path")
        if sub is None or not ckpt_path or ckpt_path in ("best", "last"):
            return
        ckpt = self._ckpt if self._ckpt is not None else read_checkpoint(ckpt_path)  # read at parse time
        meta = dict(ckpt.get(CKPT_KEY, {}))
        if sub in HELD_OUT_STAGES and not cfg.get("force_data"):
            self._fit_data = {"ckpt_path": str(ckpt_path), **ckpt.get("datamodule_hyper_parameters", {}), **meta}
        logger = cfg.get("trainer", {}).get("logger")
        run_id = meta.get("mlflow_run_id")
        if sub != "fit" and run_id and logger is not None and hasattr(logger, "init_args"):
            # log test/validate metrics into the run of the fit that made this checkpoint
            logger.init_args.run_id = run_id
            if meta.get("mlflow_tracking_uri") and not logger.init_args.get("tracking_uri"):
                logger.init_args.tracking_uri = meta["mlflow_tracking_uri"]

    def instantiate_trainer(self, **kwargs: Any) -> Trainer:
        # the DataModule exists (and has validated its data) here; the Trainer and the run do not yet
        self._check_fit_data()
        try:
            return super().instantiate_trainer(**kwargs)
        except MisconfigurationException as exc:  # Lightning's word for a contradictory --trainer.* setting
            init = self.config_init.get(self.subcommand) if self.subcommand else self.config_init
            logger = kwargs.get("logger") or (init.get("trainer") or {}).get("logger")
            for lg in logger if isinstance(logger, list) else [logger]:
                if isinstance(lg, MpcMLFlowLogger):
                    lg.discard_new_store()  # refused before any work: the store it just created goes too
            raise InputError(f"--trainer: {' '.join(str(exc).split())}") from exc

    def _check_fit_data(self) -> None:
        """Refuse held-out stages of a checkpoint on data or a split other than its fit's."""
        fit, dm = getattr(self, "_fit_data", None), self.datamodule
        if not fit or dm is None:
            return
        differences = []
        if fit.get("fingerprint") and fit["fingerprint"] != dm.fingerprint:
            differences.append(
                f"dataset {dm.fingerprint} ({dm.path}) is not the fit's {fit['fingerprint']} ({fit.get('path', '?')})"
            )
        for key in ("split_seed", "val_fraction", "test_fraction"):
            if key in fit and fit[key] != getattr(dm, key):
                differences.append(f"--data.{key} {getattr(dm, key)} is not the fit's {fit[key]}")
        if differences:
            raise DataMismatchError(
                f"{self.subcommand} of {fit['ckpt_path']} refused: {'; '.join(differences)}. Its held-out episodes"
                " could be episodes it was trained on. Use the fit's data and split, or pass --force_data true."
            )


def _restore_sigint(handler: Any) -> None:
    """Put back the SIGINT handler: Lightning ignores SIGINT for good once it caught a Ctrl-C."""
    if handler is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)


def cli_main(args: ArgsType = None, run: bool = True) -> MpcCLI:
    """Build (and by default run) the CLI; ``args`` as a list for Python callers and tests.

    Bad input is one :class:`~mpc_clone.core.errors.InputError` (a bad flag or config file: the flag
    and the problem in one line, instead of jsonargparse's usage dump and exit; a contradictory
    ``--trainer.*`` setting; the data and model checks), a checkpoint problem one
    :class:`~mpc_clone.lightning_modules.checkpoint_io.CheckpointError`. Ctrl-C during the run is a
    ``KeyboardInterrupt`` (Lightning turns it into ``sys.exit(1)`` after ending the run ``KILLED``),
    so callers and the CLI's boundary see an interrupt, not a failure.
    """
    base = {"default_config_files": [config_path("base")]}
    # run=False has no subcommand: the main parser then holds the trainer/model/data arguments
    subparsers = {sub: dict(base, exit_on_error=False) for sub in SUBCOMMANDS}
    parser_kwargs = {"prog": "mpc-clone", "exit_on_error": False, **(dict(base) if not run else subparsers)}
    sigint = signal.getsignal(signal.SIGINT)
    try:
        with lightning_notices_filtered():
            return MpcCLI(
                BCPolicy,
                MPCDataModule,
                subclass_mode_model=True,
                auto_configure_optimizers=False,  # the optimiser and scheduler are the model's own arguments
                save_config_callback=MLflowSaveConfigCallback,
                # the model summary is Lightning's default (RichModelSummary when rich is installed); the
                # bar is Lightning's RichProgressBar redrawn 4 times a second, not on every batch
                trainer_defaults={"callbacks": [MpcProgressBar()]},
                seed_everything_default=0,
                args=args,
                run=run,
                parser_kwargs=parser_kwargs,
            )
    except ArgumentError as exc:
        raise InputError(flag_message(exc)) from None
    except SystemExit as exc:
        if isinstance(exc.__context__, KeyboardInterrupt):  # Lightning's sys.exit(1) after a Ctrl-C
            raise KeyboardInterrupt from None
        raise
    finally:
        _restore_sigint(sigint)
