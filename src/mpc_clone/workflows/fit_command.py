"""The one builder of ``mpc-clone fit`` command lines for the workflows that train (``demo``,
``dagger``'s rounds, the study's trials): named options in, the LightningCLI argument list out,
so each flag's spelling lives here once."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

LOGGER = "--trainer.logger.init_args."
CALLBACK = "--trainer.callbacks."


def fit_command(
    configs: Sequence[str],
    data: str | Sequence[str],
    *,
    observation: str | None = None,
    seed: int | None = None,
    max_epochs: int | None = None,
    batch_size: int | None = None,
    max_samples: int | None = None,
    loss: str | None = None,
    lr_scheduler: str | None = None,
    eval_episodes: int | None = None,
    eval_workers: int | None = None,
    latency_decisions: int | None = None,
    every_n_epochs: int | None = None,
    periodic_episodes: int | None = None,
    quiet: bool = False,
    experiment: str | None = None,
    run_name: str | None = None,
    tracking_uri: str | None = None,
    tags: dict[str, Any] | None = None,
    log_model: bool | None = None,
    checkpoint_root: str | None = None,
    warm_start: str | None = None,
    callbacks: Sequence[str] = (),
    extra: Sequence[str] = (),
) -> list[str]:
    """The ``fit`` arguments (for :func:`~mpc_clone.workflows.train.cli_main`); ``None`` leaves
    an option at its config's value.

    Args:
        configs: config files, composed left to right (``configs/base.yaml`` comes first anyway).
        data: the dataset (a file or shard directory) or several (read as one).
        observation: ``--data.observation``.
        seed: ``--seed_everything``.
        max_epochs: ``--trainer.max_epochs``.
        batch_size: ``--data.batch_size``.
        max_samples: ``--data.max_samples`` (a subsample of the training split).
        loss: ``--model.init_args.loss``.
        lr_scheduler: ``--model.init_args.lr_scheduler`` (a class path).
        eval_episodes: the closed-loop callback's final evaluation episodes (at least 1).
        eval_workers: its worker processes.
        latency_decisions: its timed batch-1 decisions (0: none).
        every_n_epochs: its periodic (checkpoint-selecting) evaluation; 0: none (``null``).
        periodic_episodes: episodes of each periodic evaluation.
        quiet: no progress bar and no model summary (runs inside another command's output).
        experiment: MLflow experiment.
        run_name: MLflow run name.
        tracking_uri: MLflow store.
        tags: tags of the fit's run (``mlflow.parentRunId`` makes it a child run).
        log_model: log the best checkpoint as an MLflow model.
        checkpoint_root: ``--checkpoint.root``.
        warm_start: a checkpoint whose weights start the fit (the ``WarmStart`` callback).
        callbacks: class paths of callbacks appended to the config's.
        extra: further LightningCLI arguments, appended last.
    """
    args = ["fit"]
    for config in configs:
        args += ["--config", str(config)]
    path = data if isinstance(data, str) else json.dumps([str(p) for p in data])
    args += ["--data.path", str(path)]
    options: list[tuple[str, Any]] = [
        ("--seed_everything", seed),
        ("--data.observation", observation),
        ("--trainer.max_epochs", max_epochs),
        ("--model.init_args.loss", loss),
        ("--model.init_args.lr_scheduler", lr_scheduler),
        ("--data.batch_size", batch_size),
        ("--data.max_samples", max_samples),
        (f"{CALLBACK}episodes", None if eval_episodes is None else max(1, eval_episodes)),
        (f"{CALLBACK}workers", eval_workers),
        (f"{CALLBACK}latency_decisions", latency_decisions),
        (f"{CALLBACK}every_n_epochs", None if every_n_epochs is None else every_n_epochs or "null"),
        (f"{CALLBACK}periodic_episodes", periodic_episodes),
        (f"{LOGGER}experiment_name", experiment),
        (f"{LOGGER}run_name", run_name),
        (f"{LOGGER}tracking_uri", tracking_uri),
        (f"{LOGGER}tags", None if tags is None else json.dumps({k: str(v) for k, v in tags.items()})),
        (f"{LOGGER}log_model", None if log_model is None else str(log_model).lower()),
        ("--checkpoint.root", checkpoint_root),
    ]
    if quiet:
        options += [("--trainer.enable_progress_bar", "false"), ("--trainer.enable_model_summary", "false")]
    for flag, value in options:
        if value is not None:
            args += [flag, str(value)]
    if warm_start is not None:
        args += ["--trainer.callbacks+=mpc_clone.callbacks.WarmStart", f"{CALLBACK}checkpoint={warm_start}"]
    args += [f"--trainer.callbacks+={c}" for c in callbacks]
    return args + [str(a) for a in extra]
