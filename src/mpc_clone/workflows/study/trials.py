"""What one Ray Tune trial runs. A trial is a plain dict (JSON-able, so Tune stores and restores it):

* ``lightning``: ``mpc-clone fit`` through :func:`cli_main` (the project's logger makes the MLflow
  child run; the closed-loop callback evaluates the best checkpoint on ``eval_episodes`` with one
  worker, inside the trial's CPU), then ``test`` on the same run;
* ``sklearn``: a Table I regressor fitted on the flat view, tested, evaluated in closed loop;
* ``dagger``: :func:`run_dagger` from an earlier trial's checkpoint (its run nests under the study);
* ``compose``: :func:`compose` of an earlier trial's joint-goal checkpoint, evaluated exported.

Every trial first asks MLflow whether its key already has a finished run (``--resume``): then it
reports that run and does nothing else.
"""

from __future__ import annotations

import json
import shutil
import time
from functools import partial
from pathlib import Path
from typing import Any

from mpc_clone import tracking as tr

# MLflow metrics a trial reports back to Tune (and the report reads from MLflow)
REPORTED = ("test/mse", "test/mae", "eval/success0.02", "eval/first_passage0.02", "eval/mean_final_error_m",
            "eval/tracking_rmse_m", "eval/tracking_max_error_m")  # fmt: skip


def _threads(cpus: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(cpus)))


def run_trial(spec: dict[str, Any]) -> dict[str, Any]:
    """Run the trial ``spec`` (or find it done) and return its headline metrics."""
    t0 = time.perf_counter()
    done = tr.finished_run(spec["uri"], spec["experiment"], spec["parent"], spec["key"])
    if done is not None:
        return {"key": spec["key"], "run_id": done.info.run_id, "resumed": 1, **_brief(done.data.metrics)}
    _threads(spec.get("cpus", 1))
    kind = spec["kind"]
    run_id = {"lightning": lightning_trial, "sklearn": sklearn_trial, "dagger": dagger_trial, "compose": compose_trial}[
        kind
    ](spec)
    client = tr.client_for(spec["uri"])
    tr.retry(client.log_metric, run_id, "trial_seconds", time.perf_counter() - t0)
    tr.mark_done(spec["uri"], run_id)
    metrics = tr.retry(client.get_run, run_id).data.metrics
    return {"key": spec["key"], "run_id": run_id, "resumed": 0, **_brief(metrics)}


def _brief(metrics: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in metrics.items() if k in REPORTED}


def _checkpoint_of(spec: dict[str, Any], key: str) -> tuple[str, Any]:
    run = tr.finished_run(spec["uri"], spec["experiment"], spec["parent"], key)
    if run is None or not run.data.tags.get("best_checkpoint"):
        raise RuntimeError(f"trial {spec['key']} needs the checkpoint of {key}, which has no finished run")
    return run.data.tags["best_checkpoint"], run


# ---------------------------------------------------------------------- LightningCLI
def fit_args(spec: dict[str, Any]) -> list[str]:
    """The ``fit`` command line of a Lightning trial."""
    from mpc_clone.workflows.fit_command import fit_command
    from mpc_clone.workflows.train import config_path

    configs = [config_path(spec["model"])]
    if spec["recipe"] in ("paper", "study"):
        configs.append(config_path("recipes/paper"))
    base = spec["recipe"] in ("base", "track")  # selection by closed loop on the validation seed
    return fit_command(
        configs,
        spec["data"],
        seed=spec["seed"],
        observation=spec["observation"],
        max_epochs=spec["epochs"],
        loss=spec.get("loss", "mse"),
        # the efficient recipe: cosine decay to the end, larger batches (README)
        lr_scheduler="mpc_clone.lightning_modules.CosineToEnd" if spec["recipe"] == "study" else None,
        batch_size=spec.get("batch_size") or None,
        max_samples=spec.get("max_samples") or None,
        # the closed-loop callback: one worker inside the trial's CPU, no latency, figures for the UI
        eval_episodes=spec["eval_episodes"],
        eval_workers=1,
        latency_decisions=0,
        every_n_epochs=max(1, min(5, spec["epochs"])) if base else 0,
        periodic_episodes=spec.get("periodic_episodes", 50) if base else None,
        quiet=True,
        experiment=spec["experiment"],
        run_name=spec["key"],
        tracking_uri=spec["uri"],
        tags=tr.child_tags(spec["parent"], spec["key"], spec["part"], **spec.get("tags", {})),
        log_model=False,
        checkpoint_root=str(Path(spec["work"]) / "checkpoints"),
        callbacks=["mpc_clone.workflows.study.tune_report.TuneReport"],
        extra=spec.get("extra_args", []),
    )


def lightning_trial(spec: dict[str, Any]) -> str:
    import logging

    from mpc_clone.workflows.train import cli_main

    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    cli = cli_main(fit_args(spec))
    trainer, logger = cli.trainer, cli.trainer.logger
    run_id = logger.run_id
    best = trainer.checkpoint_callback.best_model_path or trainer.checkpoint_callback.last_model_path
    trainer.test(cli.model, datamodule=cli.datamodule, ckpt_path=best or None, verbose=False)
    client = tr.client_for(spec["uri"])
    train = int(cli.datamodule.split_tensors("train")["obs"].shape[0])
    if cli.datamodule.view == "sequence":
        train = int(cli.datamodule.split_tensors("train")["mask"].sum())
    tr.retry(client.log_metric, run_id, "data/train_samples", float(train))
    tr.retry(client.set_tag, run_id, "best_checkpoint", str(best))
    return run_id  # the closed-loop callback logged eval/* (the paper's definition included)


# ---------------------------------------------------------------------- scikit-learn
def _eval_policy(factory, header: dict, episodes: int, name: str):
    from mpc_clone.callbacks.closed_loop_eval import eval_metrics
    from mpc_clone.core.evaluation import EvalConfig, evaluate_with_expert
    from mpc_clone.core.experts.registry import expert_spec_from_header
    from mpc_clone.core.robot import Robot

    robot = Robot.from_header(header)
    cfg = EvalConfig(episodes=episodes, seed=0, protocol="paper", expert=expert_spec_from_header(header), workers=1)
    res, _ = evaluate_with_expert(robot, factory, cfg, name=name, latency_decisions=0)
    return res, eval_metrics(res.summary)


def sklearn_trial(spec: dict[str, Any]) -> str:
    import numpy as np

    from mpc_clone.workflows.study.baselines import (
        SklearnPolicy,
        flat_split,
        make_model,
        offline_metrics,
        policy_factory,
        subsample,
    )

    name, seed = spec["model"], int(spec["seed"])
    train, test, dm = flat_split(spec["data"], spec["observation"])
    rows = int(spec["rows"])
    part = subsample(train, rows, seed)
    model = make_model(name, seed)
    t0 = time.perf_counter()
    model.fit(part["obs"], part["act"])
    fit_s = time.perf_counter() - t0
    pred = np.asarray(model.predict(test["obs"])).reshape(test["act"].shape)
    metrics = offline_metrics(pred, test["act"])
    metrics.update({"fit_seconds": fit_s, "data/train_samples": float(len(part["obs"]))})
    texts = {}
    if spec["eval_episodes"] > 0:
        bounds = (train["act"].min(0).astype(float), train["act"].max(0).astype(float))
        policy = SklearnPolicy(model, spec["observation"], dm.obs_dim, name, bounds)
        res, ev = _eval_policy(partial(policy_factory, policy), dm.header, spec["eval_episodes"], name)
        metrics.update(ev)
        texts["eval/policy.json"] = res.to_json()
    params = {"model": name, "seed": seed, "rows": len(part["obs"]), "estimator": repr(model)[:500]}
    tags = {"model": name, "observation": spec["observation"], "dataset": dm.fingerprint, **spec.get("tags", {})}
    return _open_child(spec, metrics, params, tags, texts)


def _open_child(spec, metrics, params, tags, texts) -> str:
    """A child run holding everything; :func:`run_trial` marks it done."""
    return tr.log_child(spec["uri"], spec["experiment"], spec["parent"], spec["key"], spec["part"], metrics,
                        params=params, tags=tags, texts=texts, done=False)  # fmt: skip


# ---------------------------------------------------------------------- DAgger
def dagger_trial(spec: dict[str, Any]) -> str:
    import io

    from rich.console import Console

    from mpc_clone.workflows.dagger import DaggerSettings, run_dagger
    from mpc_clone.workflows.train import config_path

    ckpt, bc_run = _checkpoint_of(spec, spec["from_key"])
    out = Path(spec["work"]) / "dagger" / spec["key"].replace("/", "_")
    shutil.rmtree(out, ignore_errors=True)  # a killed attempt's rounds: redone with the trial
    fit_options = {  # one evaluator worker inside the trial's CPU, selection by closed loop
        "eval_workers": 1,
        "latency_decisions": 0,
        "every_n_epochs": max(1, min(5, spec["epochs"])),
        "periodic_episodes": spec.get("periodic_episodes", 50),
        "quiet": True,
        "log_model": False,
        "checkpoint_root": str(Path(spec["work"]) / "checkpoints"),
    }
    settings = DaggerSettings(
        checkpoint=ckpt,
        data=[spec["data"]],
        config=config_path("mlp_deep"),
        out=str(out),
        rounds=spec["rounds"],
        episodes=spec["episodes"],
        seed=int(spec["seed"]),
        max_epochs=spec["epochs"],
        val_episodes=spec["val_episodes"],
        workers=1,
        eval_episodes=spec["eval_episodes"],
        patience=spec["rounds"],
        experiment=spec["experiment"],
        tracking_uri=spec["uri"],
        fit_options=fit_options,
        tags=tr.child_tags(spec["parent"], spec["key"], spec["part"], **spec.get("tags", {})),
    )
    result = run_dagger(Console(file=io.StringIO(), width=160), settings)
    rid = result["parent_run_id"]
    client = tr.client_for(spec["uri"])
    # labels: the start policy's training samples plus the labels of every round so far
    base = int(bc_run.data.metrics.get("data/train_samples", 0))
    first = result["history"][0]["labels"]
    rounds = tr.retry(
        client.search_runs,
        [client.get_run(rid).info.experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{rid}'",
    )
    by_round = {int(r.data.tags.get("dagger_round", -1)): r for r in rounds}
    curve = []
    for row in result["history"]:
        r = row["round"]
        metrics = bc_run.data.metrics if r == 0 else by_round[r].data.metrics if r in by_round else {}
        curve.append(
            {
                "round": r,
                "labels": base + row["labels"] - first,
                "kept": row["kept"],
                **{k: v for k, v in metrics.items() if k.startswith("eval/")},
            }
        )
    sel = next(c for c in curve if c["round"] == result["selected"]["round"])
    metrics = {k: v for k, v in sel.items() if k.startswith("eval/")}
    metrics.update({"data/train_samples": float(sel["labels"]), "dagger/selected_round": float(sel["round"])})
    metrics["dagger/labels_final"] = float(curve[-1]["labels"])
    for k, v in tr.safe_metrics(metrics).items():
        tr.retry(client.log_metric, rid, k, v)
    tr.retry(client.log_text, rid, tr.dumps(curve), "study/dagger_curve.json")
    return rid


# ---------------------------------------------------------------------- composed policy
def compose_trial(spec: dict[str, Any]) -> str:
    from mpc_clone.core.exported import load_exported
    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
    from mpc_clone.workflows.compose import compose

    ckpt, src = _checkpoint_of(spec, spec["from_key"])
    out = Path(spec["work"]) / "compose" / spec["key"].replace("/", "_")
    shutil.rmtree(out, ignore_errors=True)
    manifest = compose(
        ckpt, out, spec["ik_samples"], spec["ik_epochs"], int(spec["seed"]), workers=1, log_to_mlflow=False
    )
    meta = checkpoint_meta(ckpt)
    res, metrics = _eval_policy(partial(load_exported, str(out), "numpy"), meta, spec["eval_episodes"], "composed")
    ik = manifest["ik"]
    metrics.update(
        {
            "data/train_samples": float(src.data.metrics.get("data/train_samples", 0)),
            "ik/solves": float(ik["ik_solves"]),
            "ik/samples": float(ik["samples"]),
            "ik/held_out_fk_error_median_m": ik["held_out_fk_error_m"]["median"],
            "ik/held_out_fk_error_p95_m": ik["held_out_fk_error_m"]["p95"],
        }
    )
    params = {"checkpoint": ckpt, "export": str(out), "ik_epochs": spec["ik_epochs"]}
    texts = {"eval/policy.json": res.to_json(with_episodes=False), "export/manifest.json": json.dumps(manifest)}
    return _open_child(spec, metrics, params, {"model": "composed", **spec.get("tags", {})}, texts)
