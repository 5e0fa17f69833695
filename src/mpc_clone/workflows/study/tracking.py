"""MLflow for the study: one parent run per study, every training and evaluation a child run.

A child run carries the tags ``mlflow.parentRunId`` (the UI nests it under the study),
``study_key`` (the trial: part, config, observation, seed), ``study_part`` and, once everything the
trial logs is there, ``study_done = 1``. ``--resume`` counts a trial done when its key has a run
with ``study_done``; a run of the key without it (a trial killed mid-way) is deleted before the
trial runs again, so a resumed study has each trial exactly once.

SQLite takes one writer at a time: calls here retry on "database is locked"; for a cluster, use
``mlflow server --backend-store-uri postgresql://... --host 0.0.0.0`` and ``--tracking-uri
http://HOST:5000``.
"""

from __future__ import annotations

import json
import math
import random
import time
from typing import Any

PARENT_TAG = "mlflow.parentRunId"
KEY, PART, DONE, STUDY = "study_key", "study_part", "study_done", "study_id"


def client_for(uri: str):
    import mlflow

    return mlflow.MlflowClient(uri)


def retry(fn, *args, attempts: int = 8, **kwargs):
    """``fn(*args, **kwargs)``, retried with jittered back-off while SQLite reports a lock."""
    for i in range(attempts):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # MlflowException wraps sqlalchemy's OperationalError
            if "locked" not in str(exc).lower() or i == attempts - 1:
                raise
            time.sleep(0.2 * (2**i) * (0.5 + random.random()))
    return None


def experiment_id(uri: str, name: str) -> str:
    from mpc_clone.callbacks.tracking import artifact_location_for, ensure_experiment

    return retry(ensure_experiment, client_for(uri), name, artifact_location_for(uri))


def create_parent(uri: str, experiment: str, name: str, params: dict[str, Any]) -> str:
    client = client_for(uri)
    exp = experiment_id(uri, experiment)
    run = retry(client.create_run, exp, run_name=name, tags={"kind": "study"})
    for k, v in params.items():
        retry(client.log_param, run.info.run_id, k, str(v)[:6000])
    return run.info.run_id


def child_tags(parent: str, key: str, part: str, **extra: Any) -> dict[str, str]:
    return {PARENT_TAG: parent, KEY: key, PART: part, STUDY: parent, **{k: str(v) for k, v in extra.items()}}


def children(uri: str, experiment: str, parent: str) -> list:
    """Every live child run of the study (all pages)."""
    client = client_for(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs, token = [], None
    while True:
        page = retry(
            client.search_runs,
            [exp.experiment_id],
            filter_string=f"tags.{STUDY} = '{parent}'",
            max_results=1000,
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def finished_run(uri: str, experiment: str, parent: str, key: str):
    """The finished run of trial ``key`` (None); unfinished runs of the key are deleted."""
    client = client_for(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    runs = retry(
        client.search_runs, [exp.experiment_id], filter_string=f"tags.{STUDY} = '{parent}' and tags.{KEY} = '{key}'"
    )
    done = [r for r in runs if r.data.tags.get(DONE) == "1"]
    for r in runs:
        if r not in done[:1]:
            retry(client.delete_run, r.info.run_id)  # a killed attempt (or a duplicate): not a result
    return done[0] if done else None


def mark_done(uri: str, run_id: str) -> None:
    client = client_for(uri)
    retry(client.set_tag, run_id, DONE, "1")
    retry(client.set_terminated, run_id, "FINISHED")


def safe_metrics(metrics: dict[str, float]) -> dict[str, float]:
    """MLflow metric names without ``@`` (as Lightning's logger stores them), finite values only."""
    return {k.replace("@", ""): float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}


def log_child(
    uri: str,
    experiment: str,
    parent: str,
    key: str,
    part: str,
    metrics: dict[str, float],
    params: dict[str, Any] | None = None,
    tags: dict[str, Any] | None = None,
    texts: dict[str, str] | None = None,
    figures: dict[str, Any] | None = None,
    done: bool = True,
) -> str:
    """A child run holding ``metrics``, ``params``, tags and text/figure artifacts; finished (marked
    done) unless ``done`` is False (a trial's run, which the trial runner marks done)."""
    from mlflow.entities import Metric, Param, RunTag

    client = client_for(uri)
    exp = experiment_id(uri, experiment)
    run = retry(client.create_run, exp, run_name=key, tags=child_tags(parent, key, part, **(tags or {})))
    rid = run.info.run_id
    now = int(time.time() * 1000)
    ms = [Metric(k, v, now, 0) for k, v in safe_metrics(metrics).items()]
    ps = [Param(k, str(v)[:6000]) for k, v in (params or {}).items()]
    for i in range(0, max(len(ms), len(ps)), 100):
        retry(client.log_batch, rid, metrics=ms[i : i + 100], params=ps[i : i + 100], tags=[RunTag("kind", part)])
    for name, text in (texts or {}).items():
        retry(client.log_text, rid, text, name)
    for name, fig in (figures or {}).items():
        retry(client.log_figure, rid, fig, name)
    if done:
        mark_done(uri, rid)
    return rid


def dumps(obj: Any) -> str:
    from mpc_clone.core.evaluation import finite_or_null

    return json.dumps(finite_or_null(obj), indent=2)
