"""MLflow store helpers of the whole project: MLflow only (no Lightning, no torch).

Layers: ``core`` -> ``tracking`` -> the Lightning wings -> the workflows. The wing's logger
(:class:`mpc_clone.callbacks.MpcMLFlowLogger`) and the workflows (study, DAgger, demo, export) all
reach the store through this module, so a workflow that only logs to MLflow never imports Lightning.

The store: MLflow 3 refuses the plain ``./mlruns`` file store, so runs go to
``sqlite:///mlruns/mlflow.db`` (or ``$MLFLOW_TRACKING_URI``) with artifacts under
``mlruns/artifacts`` beside the SQLite file. Every experiment the project creates or writes into is
tagged ``mlflow.experimentKind = custom_model_development`` (MLflow 3's UI otherwise opens it on
its GenAI view: traces, prompts).

The study: one parent run per study, every training and evaluation a child run. A child run
carries the tags ``mlflow.parentRunId`` (the UI nests it under the study), ``study_key`` (the
trial: part, config, observation, seed), ``study_part`` and, once everything the trial logs is
there, ``study_done = 1``. ``--resume`` counts a trial done when its key has a run with
``study_done``; a run of the key without it (a trial killed mid-way) is deleted before the trial
runs again, so a resumed study has each trial exactly once.

SQLite takes one writer at a time: the helpers here retry on "database is locked"; for a cluster,
use ``mlflow server --backend-store-uri postgresql://... --host 0.0.0.0`` and ``--tracking-uri
http://HOST:5000``.

MLflow itself is imported inside the functions: importing this module costs nothing, so command
lines that never log (``--help``, bad flags) do not pay MLflow's import.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mpc_clone.core.errors import InputError

DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"  # read by MLflow 3's UI to choose the experiment's view
MODEL_TRAINING_KIND = "custom_model_development"  # the UI's "Machine learning" kind: runs, charts

PARENT_TAG = "mlflow.parentRunId"
KEY, PART, DONE, STUDY = "study_key", "study_part", "study_done", "study_id"

# run statuses of MLflow (mlflow.entities.RunStatus names)
FINISHED, FAILED, KILLED = "FINISHED", "FAILED", "KILLED"


# ---------------------------------------------------------------------------- the store
def default_tracking_uri() -> str:
    """``$MLFLOW_TRACKING_URI``, else ``sqlite:///mlruns/mlflow.db``."""
    return os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)


def artifact_location_for(tracking_uri: str) -> str | None:
    """``<dir of the sqlite file>/artifacts`` as an absolute file URI (None for other stores)."""
    if tracking_uri.startswith("sqlite:///"):
        db = Path(tracking_uri[len("sqlite:///") :])
        db.parent.mkdir(parents=True, exist_ok=True)
        return (db.parent.resolve() / "artifacts").as_uri()
    return None


def client_for(uri: str):
    """An ``MlflowClient`` of the store ``uri`` (never mlflow's process-wide default store)."""
    import mlflow

    return mlflow.MlflowClient(uri)


def retry(fn, *args, attempts: int = 8, **kwargs):
    """``fn(*args, **kwargs)``, retried with jittered back-off while SQLite reports a lock, or a
    unique row that another process created at the same moment (two study trials logging the same
    dataset as their input: the retry finds the row and links it)."""
    for i in range(attempts):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # MlflowException wraps sqlalchemy's OperationalError and IntegrityError
            text = str(exc).lower()
            if ("locked" not in text and "unique constraint failed" not in text) or i == attempts - 1:
                raise
            time.sleep(0.2 * (2**i) * (0.5 + random.random()))
    return None


# ---------------------------------------------------------------------------- experiments
def tag_model_training(client, experiment) -> None:
    """Tag an experiment as model training, unless someone chose its kind explicitly (the UI writes
    ``*_inferred`` / ``no_inferred_type`` values of its own guesses: those are replaced)."""
    kind = experiment.tags.get(EXPERIMENT_KIND_TAG, "")
    if not kind or kind.endswith("_inferred") or kind == "no_inferred_type":
        client.set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING_KIND)


def ensure_experiment(client, name: str, artifact_location: str | None = None) -> str:
    """The id of the MLflow experiment ``name``, created if missing, tagged as model training.

    A deleted experiment of that name is one :class:`~mpc_clone.core.errors.InputError` (MLflow
    would refuse to create it again, or log into the bin)."""
    from mlflow.exceptions import MlflowException

    exp = client.get_experiment_by_name(name)
    if exp is None:
        try:
            return client.create_experiment(name, artifact_location, tags={EXPERIMENT_KIND_TAG: MODEL_TRAINING_KIND})
        except MlflowException:  # created meanwhile by a concurrent run (parallel trials): use it
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise
    if exp.lifecycle_stage == "deleted":
        raise InputError(
            f"MLflow experiment {name!r} is deleted: restore it (mlflow experiments restore --experiment-id"
            f" {exp.experiment_id}) or choose another experiment name"
        )
    tag_model_training(client, exp)
    return exp.experiment_id


def experiment_id(uri: str, name: str) -> str:
    """:func:`ensure_experiment` in the store ``uri``, retried on a locked SQLite file."""
    return retry(ensure_experiment, client_for(uri), name, artifact_location_for(uri))


# ---------------------------------------------------------------------------- run status
def status_for(exc: BaseException | None) -> str:
    """The MLflow status of a run that ended with ``exc``: ``FINISHED`` for none (or a
    ``SystemExit`` of code 0), ``KILLED`` for an interrupt (Ctrl-C), ``FAILED`` otherwise."""
    if exc is None or (isinstance(exc, SystemExit) and exc.code in (None, 0)):
        return FINISHED
    if isinstance(exc, KeyboardInterrupt):
        return KILLED
    return FAILED


@contextmanager
def run_status(client, run_id: str, finish: bool = True) -> Iterator[None]:
    """End the run ``run_id`` by how the block ends: ``KILLED`` on ``KeyboardInterrupt``,
    ``FAILED`` on any other exception (both re-raised), ``FINISHED`` otherwise (unless ``finish``
    is False: the block or a later step ends the run itself).

    A store that cannot be written while the run is ended does not hide the block's own exception.

    Example::

        client = client_for(uri)
        run = client.create_run(experiment_id(uri, "dagger"))
        with run_status(client, run.info.run_id):
            ...  # a failed or interrupted session never stays RUNNING
    """
    try:
        yield
    except BaseException as exc:
        try:
            retry(client.set_terminated, run_id, status_for(exc))
        except Exception:  # the store itself failed: the block's exception is the one to show
            pass
        raise
    if finish:
        retry(client.set_terminated, run_id, FINISHED)


# ---------------------------------------------------------------------------- study runs
def create_parent(uri: str, experiment: str, name: str, params: dict[str, Any]) -> str:
    """A parent run (tag ``kind = study``) holding ``params``; returns its id."""
    client = client_for(uri)
    exp = experiment_id(uri, experiment)
    run = retry(client.create_run, exp, run_name=name, tags={"kind": "study"})
    for k, v in params.items():
        retry(client.log_param, run.info.run_id, k, str(v)[:6000])
    return run.info.run_id


def child_tags(parent: str, key: str, part: str, **extra: Any) -> dict[str, str]:
    """The tags of a child run of ``parent`` for trial ``key`` of study part ``part``."""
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
    """Tag the run ``study_done = 1`` and end it ``FINISHED``."""
    client = client_for(uri)
    retry(client.set_tag, run_id, DONE, "1")
    retry(client.set_terminated, run_id, FINISHED)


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


def artifact_text(run_id: str, path: str, uri: str) -> str | None:
    """A text artifact of a run in the store ``uri`` (None when it cannot be read); the client is
    given the store explicitly: mlflow's process-wide default would open (and create) another."""
    import tempfile

    from mlflow.exceptions import MlflowException

    try:
        with tempfile.TemporaryDirectory() as tmp:
            local = client_for(uri).download_artifacts(run_id, path, tmp)
            return Path(local).read_text()
    except (MlflowException, OSError):
        return None


def dumps(obj: Any) -> str:
    """JSON of ``obj`` with non-finite floats as ``null`` (MLflow text artifacts)."""
    from mpc_clone.core.evaluation import finite_or_null

    return json.dumps(finite_or_null(obj), indent=2)
