"""Trials on Ray Tune: one trial per (config, seed), sized, bounded, restorable.

* Resources: a trial asks for ``spec["cpus"]`` CPUs (``tune.with_resources``); its closed-loop
  evaluator runs one worker inside them, so trials never oversubscribe the machine.
* Concurrency: ``max_concurrent_trials`` (SQLite is one writer at a time: at most 4 trials on a
  SQLite store; use ``mlflow server`` with a database backend for a cluster).
* Paths: every path a trial sees is absolute, and ``RAY_CHDIR_TO_TRIAL_DIR=0`` keeps trials in the
  driver's working directory (a relative ``sqlite:///mlruns/...`` would otherwise land in the trial
  folder).
* ``--resume``: ``Tuner.restore`` of the phase's experiment (finished trials are not run again,
  unfinished and errored ones are); a trial whose key already has a finished MLflow run returns it
  at once, so a driver killed between a trial's end and Tune's record loses and duplicates nothing.
* Ctrl-C: Tune stops the trials and saves its state one last time, then returns as if done; the
  trials it left unfinished make :func:`run_trials` raise :class:`Interrupted` (the study ends,
  ``--resume`` continues it). Tune's own two log lines about it are left out (one line is ours).
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

from ray import tune
from rich.console import Console

from mpc_clone.core.errors import Interrupted

_TUNE_STOP_NOTICES = ("Stop signal received", "Experiment has been interrupted")


def _no_stop_notice(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(_TUNE_STOP_NOTICES)


def trial_main(config: dict[str, Any]) -> None:
    """The Tune trainable: run the trial and report its final metrics."""
    from mpc_clone.workflows.study.trials import run_trial

    tune.report(run_trial(config["trial"]) | {"done": 1})


def _resources(config: dict[str, Any]):
    return tune.PlacementGroupFactory([{"CPU": float(config["trial"].get("cpus", 1))}])


def _trial_name(trial) -> str:
    return str(trial.config["trial"]["key"]).replace("/", "_")[:120]


class TrialProgress(tune.Callback):
    """One line per finished or failed trial (module level: Tune pickles its callbacks)."""

    def __init__(self, total: int) -> None:
        self.total, self.done = total, 0

    def _print(self, text: str) -> None:
        from mpc_clone.workflows.console import make_console

        make_console().print(text)

    def on_trial_complete(self, iteration, trials, trial, **info) -> None:
        self.done += 1
        r = trial.last_result or {}
        bits = [f"{k.split('/')[-1]} {r[k]:.4g}" for k in ("test/mse", "eval/success0.02") if k in r]
        tag = " (finished before: resumed)" if r.get("resumed") else ""
        self._print(f"[{self.done}/{self.total}] {trial.config['trial']['key']}: {', '.join(bits) or 'done'}{tag}")

    def on_trial_error(self, iteration, trials, trial, **info) -> None:
        self.done += 1
        self._print(f"[red][{self.done}/{self.total}] {trial.config['trial']['key']} failed[/] (see {trial.path})")


def run_trials(
    specs: list[dict[str, Any]], name: str, storage: Path, max_concurrent: int, resume: bool, console: Console
) -> dict[str, Any]:
    """Run ``specs`` as the Tune experiment ``storage/name``; returns ``{key: final result}`` and
    the keys of failed trials under ``"_failed"``."""
    if not specs:
        return {"_failed": []}
    path = storage / name
    trainable = tune.with_resources(trial_main, _resources)
    callbacks = [TrialProgress(len(specs))]
    if resume and tune.Tuner.can_restore(str(path)):
        console.print(f"[bold]{name}[/]: restoring the Tune experiment {path}")
        tuner = tune.Tuner.restore(str(path), trainable=trainable, resume_unfinished=True, resume_errored=True)
    else:
        if path.exists():
            shutil.rmtree(path)  # a previous study's state in this work directory: not ours to resume
        tuner = tune.Tuner(
            trainable,
            param_space={"trial": tune.grid_search(specs)},
            tune_config=tune.TuneConfig(
                max_concurrent_trials=max_concurrent,
                reuse_actors=True,
                trial_name_creator=_trial_name,
                trial_dirname_creator=_trial_name,
            ),
            run_config=tune.RunConfig(
                name=name,
                storage_path=str(storage),
                verbose=0,
                callbacks=callbacks,
                failure_config=tune.FailureConfig(max_failures=1),
            ),
        )
    tune_log = logging.getLogger("ray.tune.tune")
    tune_log.addFilter(_no_stop_notice)
    try:
        grid = tuner.fit()
    finally:
        tune_log.removeFilter(_no_stop_notice)
    if grid.num_terminated + grid.num_errors < len(specs):  # Tune stopped on Ctrl-C (its SIGINT handler)
        raise Interrupted(
            f"{grid.num_terminated} of {len(specs)} trials of {name} finished (kept)"
        )
    out: dict[str, Any] = {"_failed": []}
    for res in grid:
        key = res.config["trial"]["key"] if res.config else "?"
        if res.error is not None:
            out["_failed"].append(key)
        else:
            out[key] = res.metrics
    return out
