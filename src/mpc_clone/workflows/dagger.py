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
from mpc_clone.core.dataset import validate
from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig, evaluate
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.robot import Robot
from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy


@dataclass
class DaggerSettings:
    """Every field has a CLI flag (``mpc-clone dagger --help``)."""

    checkpoint: str
    data: list[str]
    config: str
    out: str = "data/dagger"
    rounds: int = 3
    episodes: int = 400
    betas: list[float] = field(default_factory=lambda: [0.5, 0.25, 0.0])
    seed: int = 0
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
    # tags of the parent run from its creation (a study's trial keys: a killed trial's run is found)
    tags: dict[str, str] = field(default_factory=dict)

    def beta(self, r: int) -> float:
        return self.betas[min(r - 1, len(self.betas) - 1)]


def validation_score(robot: Robot, ckpt: str, spec: ExpertSpec, s: DaggerSettings) -> dict[str, Any]:
    """Closed loop on the validation seed, each protocol: success per tolerance and the score."""
    per = {}
    for protocol in s.protocols:
        cfg = EvalConfig(
            episodes=s.val_episodes, seed=VALIDATION_SEED, protocol=protocol, expert=spec, workers=s.workers
        )
        per[protocol] = evaluate(robot, partial(load_checkpoint_policy, ckpt), cfg, latency_decisions=0).summary
    tol = str(float(s.select_tolerance))
    success = sum(p["success_rate"][tol] for p in per.values()) / len(per)
    error = sum(p["mean_final_error_m"] for p in per.values()) / len(per)
    return {"score": (success, -error), "success": success, "mean_final_error_m": error, "per_protocol": per}


def _fit(s: DaggerSettings, paths: list[str], r: int, parent: str | None, observation: str, init: str | None) -> str:
    from mpc_clone.workflows.train_cli import cli_main

    args = ["fit", "--config", s.config, "--data.path", json.dumps(paths), "--data.observation", observation]
    args += ["--trainer.max_epochs", str(s.max_epochs), "--trainer.callbacks.episodes", str(s.eval_episodes)]
    args += ["--trainer.logger.init_args.experiment_name", s.experiment]
    args += ["--trainer.logger.init_args.run_name", f"dagger round {r}"]
    tags = {"dagger_round": str(r)} | ({"mlflow.parentRunId": parent} if parent else {})
    args += ["--trainer.logger.init_args.tags", json.dumps(tags)]
    if s.tracking_uri:
        args += ["--trainer.logger.init_args.tracking_uri", s.tracking_uri]
    if init is not None:
        args += ["--trainer.callbacks+=mpc_clone.callbacks.WarmStart", f"--trainer.callbacks.checkpoint={init}"]
    cli = cli_main(args + list(s.extra_args))
    best = cli.trainer.checkpoint_callback.best_model_path
    return best or cli.trainer.checkpoint_callback.last_model_path


class ParentRun:
    """The MLflow parent run of a DAgger session (rounds are its children)."""

    def __init__(self, s: DaggerSettings):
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


def run_dagger(console: Console, s: DaggerSettings) -> dict[str, Any]:
    if s.rounds < 1 or s.episodes < 1:
        raise InputError(f"--rounds and --episodes must be >= 1, got {s.rounds} and {s.episodes}")
    t0 = time.perf_counter()
    meta = checkpoint_meta(s.checkpoint)
    info = validate(s.data)
    head = info.header
    if meta.get("robot_sha256") and meta["robot_sha256"] != head["robot_sha256"]:
        raise InputError(f"{s.checkpoint} was trained on another robot than {s.data}")
    robot = Robot.from_header(head)
    spec = ExpertSpec.from_header(head)
    observation = str(meta.get("observation", "cartesian"))
    labels = info.valid_samples
    parent = ParentRun(s)
    out = Path(s.out)
    selected = {"round": 0, "checkpoint": s.checkpoint, "labels": labels}
    selected["val"] = validation_score(robot, s.checkpoint, spec, s)
    history = [{"round": 0, "labels": labels, "val": _brief(selected["val"]), "kept": True, "checkpoint": s.checkpoint}]
    parent.log_round(0, labels, selected["val"], True)
    _print_round(console, history[-1], s)
    rounds: list[str] = []
    stale = 0
    for r in range(1, s.rounds + 1):
        cfg = CollectConfig(round=r, episodes=s.episodes, seed=s.seed, beta=s.beta(r), expert=spec, workers=s.workers)
        path = out / f"round-{r}.h5"
        with console.status(f"round {r}: {s.episodes} rollouts at beta {cfg.beta:g}, labelled by the expert"):
            res = collect_round(
                robot, partial(load_checkpoint_policy, selected["checkpoint"]), cfg, path, resume=path.exists()
            )
        rounds.append(str(path))
        labels += res.labels
        init = selected["checkpoint"] if s.warm_start else None
        ckpt = _fit(s, [*s.data, *rounds], r, parent.run_id, observation, init)
        val = validation_score(robot, ckpt, spec, s)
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
    console.print(
        f"selected: round {selected['round']} ({selected['checkpoint']}), {selected['labels']} expert labels;"
        f" {time.perf_counter() - t0:.0f} s. MLflow parent run {parent.run_id} in experiment '{s.experiment}'."
    )
    return {"history": history, "selected": brief, "parent_run_id": parent.run_id}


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
