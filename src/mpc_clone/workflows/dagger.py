"""`mpc-clone dagger`: DAgger rounds with the MPC as the oracle, selected on a validation seed.

Each round:

1. roll out a beta-mixture of the expert and the *selected* policy (the best so far on the
   validation seed; the first is the given checkpoint) and label every visited state with the
   expert (:mod:`mpc_clone.core.dagger`): ``<out>/round-<r>.h5``, crash-safe, resumable;
2. fit a new policy on the demonstrations plus every round so far (from scratch, or warm-started
   from the selected policy), through the same LightningCLI as ``mpc-clone fit``: a child run of
   the DAgger parent run in MLflow;
3. evaluate it in closed loop on the validation seed (never the reported one), on each protocol.

The round is kept when its validation score beats the selected policy's, so rounds never
regress the selected policy; the loop stops after ``patience`` rounds without improvement. The
score is the mean over protocols of the success at ``select_tolerance``, ties broken by the
mean final error.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from mpc_clone.core.dagger import CollectConfig, collect_round
from mpc_clone.core.dataset import header_task, validate
from mpc_clone.core.episodes import PROTOCOLS
from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig, evaluate
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.experts.registry import expert_spec_from_header
from mpc_clone.core.perturbation import NONE, PerturbationSpec, parse_perturbation, perturbation_from_record
from mpc_clone.core.robot import Robot
from mpc_clone.core.task import REACH, TaskSpec
from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy
from mpc_clone.workflows import options

SETTINGS_FLAG = "--settings"  # --config is the rounds' training config (documented before this file flag)
PYTHON_ONLY = ("extra_args", "fit_options", "tags")  # fields for Python callers (the study), not flags


@dataclass
class DaggerSettings:
    """The settings of mpc-clone dagger: flags, and keys of a --settings YAML file.

    The last three fields are for Python callers (the study) and have no flag.

    Args:
        checkpoint: the policy to start from (a checkpoint written by fit).
        data: the demonstrations it was trained on (files or shard directories).
        config: training config of every round (e.g. configs/mlp_deep.yaml).
        out: directory of the round files (resumed if present).
        rounds: DAgger rounds.
        episodes: rollouts per round.
        betas: the expert's share of each round's mixture (the last repeats), each in [0, 1].
        seed: seed of the rollouts' targets, starts and mixture.
        perturb: the plants of the rollouts and of the validation, a perturbation SPEC (a preset,
            a file or inline fields, as ``generate --perturb``); default: the data's own (its
            header's perturbation, the nominal plant for nominal data).
        max_epochs: epochs of each round's fit.
        warm_start: start each round from the selected weights.
        val_episodes: validation episodes per protocol and round.
        protocols: the protocols of the validation score (paper, random-start).
        select_tolerance: success tolerance the selection uses, m.
        patience: stop after this many rounds without improvement.
        workers: worker processes of the rollouts and evaluations.
        eval_episodes: episodes of each round's final (report-seed) evaluation.
        experiment: MLflow experiment.
        tracking_uri: MLflow store (default sqlite:///mlruns/mlflow.db).
        extra_args: LightningCLI arguments appended to every round's fit.
        fit_options: named options of every round's fit (see workflows/fit_command.py).
        tags: tags of the parent run from its creation (a study's trial keys: a killed trial's run is found).
    """

    checkpoint: str
    data: list[str]
    config: str
    out: str = "data/dagger"
    rounds: int = 3
    episodes: int = 400
    betas: list[float] = field(default_factory=lambda: [0.5, 0.25, 0.0])
    seed: int = 0
    perturb: str | None = None
    max_epochs: int = 15
    warm_start: bool = False
    val_episodes: int = 100
    protocols: list[str] = field(default_factory=lambda: ["paper", "random-start"])
    select_tolerance: float = 0.01
    patience: int = 2
    workers: int = 2
    eval_episodes: int = 200
    experiment: str = "dagger"
    tracking_uri: str | None = None
    extra_args: list[str] = field(default_factory=list)
    fit_options: dict[str, Any] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)

    def beta(self, r: int) -> float:
        return self.betas[min(r - 1, len(self.betas) - 1)]

    def check(self) -> None:
        """Every value, the files it reads and the directory it writes, before any work."""
        for flag in ("rounds", "episodes", "max_epochs", "val_episodes", "patience", "workers", "eval_episodes"):
            options.at_least(getattr(self, flag), 1, f"--{flag.replace('_', '-')}")
        options.seed(self.seed)
        if not self.betas:
            raise InputError("--betas needs at least one value in [0, 1]")
        for b in self.betas:
            options.fraction(b, "--betas")
        options.positive(self.select_tolerance, "--select-tolerance")
        bad = [p for p in self.protocols if p not in PROTOCOLS]
        if bad or not self.protocols:
            raise InputError(f"--protocols must be among {', '.join(PROTOCOLS)}; got {bad or 'none'}")
        options.readable_file(self.config, "--config")
        import yaml

        try:
            if not isinstance(yaml.safe_load(Path(self.config).read_text()), dict):
                raise InputError(f"--config {self.config}: not a YAML mapping of fit settings")
        except yaml.YAMLError as exc:
            raise InputError(f"--config {self.config}: not valid YAML ({' '.join(str(exc).split())[:200]})") from exc
        options.writable_dir(self.out, "--out")
        if self.perturb is not None:
            parse_perturbation(self.perturb)

    def perturbation(self, header: dict[str, Any]) -> PerturbationSpec:
        """The plants of the rounds: ``--perturb``, else the data's own."""
        if self.perturb is not None:
            return parse_perturbation(self.perturb)
        return perturbation_from_record(header.get("perturbation"))


def validation_score(
    robot: Robot, ckpt: str, spec: ExpertSpecProtocol, s: DaggerSettings, task: TaskSpec = REACH,
    perturbation: PerturbationSpec = NONE,
) -> dict[str, Any]:
    """Closed loop on the validation seed (on the rounds' plants), each protocol: success per
    tolerance and the score; a moving task's error is its tracking RMSE after the transient (the
    final error on reach)."""
    per = {}
    for protocol in s.protocols:
        cfg = EvalConfig(
            episodes=s.val_episodes, seed=VALIDATION_SEED, protocol=protocol, expert=spec, workers=s.workers,
            task=task, perturbation=perturbation,
        )  # fmt: skip
        per[protocol] = evaluate(robot, partial(load_checkpoint_policy, ckpt), cfg, latency_decisions=0).summary
    tol = str(float(s.select_tolerance))
    success = sum(p["success_rate"][tol] for p in per.values()) / len(per)

    def error_of(p: dict[str, Any]) -> float:
        return p["tracking"]["rmse_m"]["mean"] if p.get("tracking") else p["mean_final_error_m"]

    error = sum(error_of(p) for p in per.values()) / len(per)
    return {"score": (success, -error), "success": success, "mean_final_error_m": error, "per_protocol": per}


def _fit(s: DaggerSettings, paths: list[str], r: int, parent: str | None, observation: str, init: str | None) -> str:
    from mpc_clone.workflows.fit_command import fit_command
    from mpc_clone.workflows.train import cli_main

    tags = {"dagger_round": str(r)} | ({"mlflow.parentRunId": parent} if parent else {})
    args = fit_command(
        [s.config], paths, observation=observation, max_epochs=s.max_epochs, eval_episodes=s.eval_episodes,
        experiment=s.experiment, run_name=f"dagger round {r}", tags=tags, tracking_uri=s.tracking_uri,
        warm_start=init, **s.fit_options, extra=s.extra_args,
    )  # fmt: skip
    cli = cli_main(args)
    best = cli.trainer.checkpoint_callback.best_model_path
    return best or cli.trainer.checkpoint_callback.last_model_path


class ParentRun:
    """The MLflow parent run of a DAgger session (rounds are its children)."""

    def __init__(self, s: DaggerSettings, perturbation: PerturbationSpec = NONE):
        import mlflow

        from mpc_clone.tracking import artifact_location_for, default_tracking_uri, ensure_experiment

        uri = s.tracking_uri or default_tracking_uri()
        self.client = mlflow.MlflowClient(uri)
        # created (or found) and tagged as a model-training experiment, as the rounds' fits do
        exp_id = ensure_experiment(self.client, s.experiment, artifact_location_for(uri))
        run = self.client.create_run(exp_id, run_name="dagger", tags={"kind": "dagger", **s.tags})
        self.run_id = run.info.run_id
        for key, value in {
            "checkpoint": s.checkpoint,
            "data": json.dumps(s.data),
            "rounds": s.rounds,
            "episodes_per_round": s.episodes,
            "betas": json.dumps(s.betas),
            "warm_start": s.warm_start,
            "select_tolerance": s.select_tolerance,
            "validation_seed": VALIDATION_SEED,
            "max_epochs": s.max_epochs,
            "perturbation": "none" if perturbation.is_none else perturbation.to_json(),
        }.items():
            self.client.log_param(self.run_id, key, str(value))

    def log_round(self, r: int, labels: int, val: dict[str, Any], kept: bool) -> None:
        metrics = {"expert_labels": labels, "val/score_success": val["success"], "kept": float(kept)}
        metrics["val/mean_final_error_m"] = val["mean_final_error_m"]
        for protocol, summary in val["per_protocol"].items():
            for tol, v in summary["success_rate"].items():
                metrics[f"val/{protocol}/success{tol}"] = v
        for k, v in metrics.items():
            if isinstance(v, float) and not math.isfinite(v):
                continue
            self.client.log_metric(self.run_id, k, float(v), step=r)

    def finish(self, history: list[dict[str, Any]], selected: dict[str, Any]) -> None:
        self.client.log_text(
            self.run_id, json.dumps({"rounds": history, "selected": selected}, indent=2), "dagger.json"
        )
        self.client.set_tag(self.run_id, "selected_checkpoint", selected["checkpoint"])
        self.client.set_terminated(self.run_id)

    def fail(self, exc: BaseException) -> None:
        """End the run as KILLED (interrupted) or FAILED, never left RUNNING."""
        self.client.set_terminated(self.run_id, "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")


def run_dagger(console: Console, s: DaggerSettings) -> dict[str, Any]:
    s.check()
    t0 = time.perf_counter()
    meta = checkpoint_meta(s.checkpoint)
    info = validate(s.data)
    head = info.header
    task = header_task(head)  # the data's task: the rounds' rollouts and the validation follow it
    robot = Robot.from_header(head)
    if meta.get("robot_sha256") and meta["robot_sha256"] != head["robot_sha256"]:
        from mpc_clone.core.robot_diff import describe_difference, summary

        trained = Robot.from_header(meta) if meta.get("robot_mjcf") else None
        what = summary(describe_difference(trained, robot)) if trained is not None else "their robot hashes differ"
        raise InputError(f"{s.checkpoint} was trained on another robot than --data {s.data} (checkpoint vs data:"
                         f" {what})")  # fmt: skip
    spec = expert_spec_from_header(head)  # the oracle: the data's expert, any kind
    observation = str(meta.get("observation", "cartesian"))
    perturbation = s.perturbation(head)
    parent = ParentRun(s, perturbation)
    try:
        result = _rounds(console, s, robot, spec, observation, info.valid_samples, parent, task, perturbation)
    except BaseException as exc:
        parent.fail(exc)
        if isinstance(exc, KeyboardInterrupt):
            raise Interrupted(
                f"the finished round files in {s.out} are kept (rerun the same command to resume); MLflow run"
                f" {parent.run_id} ended KILLED"
            ) from exc
        raise
    console.print(
        f"selected: round {result['selected']['round']} ({result['selected']['checkpoint']}),"
        f" {result['selected']['labels']} expert labels; {time.perf_counter() - t0:.0f} s. MLflow parent run"
        f" {parent.run_id} in experiment '{s.experiment}'."
    )
    return result


def _rounds(
    console: Console, s: DaggerSettings, robot: Robot, spec: ExpertSpecProtocol, observation: str, labels: int, parent,
    task: TaskSpec = REACH,
    perturbation: PerturbationSpec = NONE,
) -> dict[str, Any]:
    out = Path(s.out)
    selected = {"round": 0, "checkpoint": s.checkpoint, "labels": labels}
    selected["val"] = validation_score(robot, s.checkpoint, spec, s, task, perturbation)
    history = [{"round": 0, "labels": labels, "val": _brief(selected["val"]), "kept": True, "checkpoint": s.checkpoint}]
    parent.log_round(0, labels, selected["val"], True)
    _print_round(console, history[-1], s)
    rounds: list[str] = []
    stale = 0
    for r in range(1, s.rounds + 1):
        cfg = CollectConfig(
            round=r, episodes=s.episodes, seed=s.seed, beta=s.beta(r), expert=spec, workers=s.workers, task=task,
            perturbation=perturbation,
        )
        path = out / f"round-{r}.h5"
        with console.status(f"round {r}: {s.episodes} rollouts at beta {cfg.beta:g}, labelled by the expert"):
            res = collect_round(
                robot, partial(load_checkpoint_policy, selected["checkpoint"]), cfg, path, resume=path.exists()
            )
        rounds.append(str(path))
        labels += res.labels
        init = selected["checkpoint"] if s.warm_start else None
        ckpt = _fit(s, [*s.data, *rounds], r, parent.run_id, observation, init)
        val = validation_score(robot, ckpt, spec, s, task, perturbation)
        kept = val["score"] > selected["val"]["score"]
        if kept:
            selected = {"round": r, "checkpoint": ckpt, "labels": labels, "val": val}
            stale = 0
        else:
            stale += 1
        history.append({"round": r, "labels": labels, "val": _brief(val), "kept": kept, "checkpoint": ckpt})
        parent.log_round(r, labels, val, kept)
        _print_round(console, history[-1], s)
        if stale >= s.patience:
            console.print(f"no validation improvement in {stale} rounds: stopping")
            break
    brief = {"round": selected["round"], "checkpoint": selected["checkpoint"], "labels": selected["labels"]}
    parent.finish(history, brief)
    return {"history": history, "selected": brief, "parent_run_id": parent.run_id}


def main(argv: list[str], console: Console) -> None:
    """``mpc-clone dagger ...``: the settings from the flags (and ``--settings FILE``), then the rounds."""
    from mpc_clone.workflows.settings_parser import parse_settings, settings_parser

    parser = settings_parser(
        DaggerSettings, "mpc-clone dagger", __doc__.split("\n\n")[0], SETTINGS_FLAG, skip=PYTHON_ONLY
    )
    run_dagger(console, parse_settings(parser, DaggerSettings, argv, skip=PYTHON_ONLY))


def _brief(val: dict[str, Any]) -> dict[str, Any]:
    return {
        "success": val["success"],
        "mean_final_error_m": val["mean_final_error_m"],
        "success_rate": {p: v["success_rate"] for p, v in val["per_protocol"].items()},
    }


def _print_round(console: Console, row: dict[str, Any], s: DaggerSettings) -> None:
    table = Table(title=f"DAgger round {row['round']} (validation seed {VALIDATION_SEED}, {s.val_episodes} episodes)")
    table.add_column("protocol")
    tols = list(next(iter(row["val"]["success_rate"].values())))
    for t in tols:
        table.add_column(f"{float(t) * 100:g} cm %", justify="right")
    for protocol, rates in row["val"]["success_rate"].items():
        table.add_row(protocol, *(f"{100 * rates[t]:.1f}" for t in tols))
    table.caption = (
        f"expert labels so far {row['labels']}; mean final error {100 * row['val']['mean_final_error_m']:.2f} cm;"
        f" {'kept (new best)' if row['kept'] else 'not kept (no improvement)'}"
    )
    console.print(table)
