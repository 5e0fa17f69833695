"""MLflow wiring of the Lightning wing: a logger with the project's store defaults, and a
config-saving callback (configs name them as ``mpc_clone.callbacks.MpcMLFlowLogger``).

The store helpers (default URI, artifact location, experiment kind) are :mod:`mpc_clone.tracking`,
which the workflows use without Lightning. Runs go to ``sqlite:///mlruns/mlflow.db`` with
artifacts under ``mlruns/artifacts`` (both inside the design card's ``mlruns/`` folder).
Browse them with ``mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db --host 127.0.0.1``.

Every experiment the project creates or writes into is tagged ``mlflow.experimentKind =
custom_model_development`` (MLflow 3's UI otherwise opens it on its GenAI view: traces, prompts),
and every ``fit`` run logs its dataset as an MLflow input (name, fingerprint as digest, path as
source, the per-step HDF5 schema), which fills the runs table's Dataset column.
"""

from __future__ import annotations

import json
import math
import re
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning.pytorch as L
import yaml
from lightning.pytorch.cli import SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.loggers.logger import rank_zero_experiment
from lightning.pytorch.utilities import rank_zero_only, rank_zero_warn

from mpc_clone.core.errors import InputError
from mpc_clone.tracking import (
    FAILED,
    FINISHED,
    KILLED,
    artifact_location_for,
    client_for,
    default_tracking_uri,
    ensure_experiment,
    retry,
    tag_model_training,
)


class MpcMLFlowLogger(MLFlowLogger):
    """``MLFlowLogger`` defaulting to the project's SQLite store; checkpoints logged at the end.

    Only ``MLFlowLogger``'s public API is used. Before Lightning's ``experiment`` first looks the
    experiment up, the logger creates (or finds) it with an ``MlflowClient`` of its own through
    :func:`mpc_clone.tracking.ensure_experiment`: created with its artifact location and tagged as
    model training (so MLflow's UI opens it on runs and charts), refused in one message when it is
    deleted; Lightning then finds it by name. For a reused run (``run_id``) the run's experiment is
    tagged instead.

    A run ends ``FINISHED``, ``FAILED`` when the fit raises, ``KILLED`` when it is interrupted
    (Ctrl-C); a reused run keeps the status its own fit gave it (a failed ``test`` does not turn
    the fit's run into a failed one).

    Metrics are written in batches: an SQLite write costs tens of milliseconds (48 ms median on
    this 2-core machine), so writing ``train/loss_step`` every ``log_every_n_steps`` steps cost a
    fit of MLP_Deep ~10 % of its epoch time. Each metric keeps the step and the time at which
    Lightning logged it; the batch is written on the first call, then once ``flush_every_s`` has
    passed, and when the run ends (also when it fails or is interrupted). The UI shows a point up
    to ``flush_every_s`` late; a process killed with ``kill -9`` loses at most that much.

    Args:
        experiment_name: MLflow experiment (one per study).
        run_name: run name shown in the UI.
        tracking_uri: MLflow store; ``$MLFLOW_TRACKING_URI`` or ``sqlite:///mlruns/mlflow.db``.
        tags: extra run tags.
        log_model: log checkpoints as artifacts (``True``: best and last at the end of fit).
        artifact_location: artifact root of a new experiment (default beside the SQLite file).
        run_id: log into this existing run (``test`` after ``fit`` does this from the checkpoint).
        flush_every_s: seconds between two writes of the metrics logged meanwhile (0: write each
            ``log_metrics`` call at once, as Lightning's logger does).
    """

    def __init__(
        self,
        experiment_name: str = "mpc-clone",
        run_name: str | None = None,
        tracking_uri: str | None = None,
        tags: dict[str, Any] | None = None,
        log_model: bool = True,
        artifact_location: str | None = None,
        run_id: str | None = None,
        flush_every_s: float = 10.0,
    ) -> None:
        if flush_every_s < 0:
            raise InputError(f"--trainer.logger.init_args.flush_every_s must be >= 0, got {flush_every_s}")
        tracking_uri = tracking_uri or default_tracking_uri()
        # what building the logger creates (MLflow's client makes the SQLite file and its folder at
        # once), so that a command refused before its run starts can take it back: discard_new_store()
        db = Path(tracking_uri[len("sqlite:///") :]) if tracking_uri.startswith("sqlite:///") else None
        self._new_store = [p for p in (db, db.parent) if p is not None and not p.exists()] if db else []
        artifact_location = artifact_location or artifact_location_for(tracking_uri)
        super().__init__(
            experiment_name=experiment_name,
            run_name=run_name,
            tracking_uri=tracking_uri,
            # MLflow tags are strings: the SQLite store converts other values, a tracking server's REST API
            # refuses them (jsonargparse reads --trainer.logger.init_args.tags '{"seed": "0"}' as the int 0)
            tags=None if tags is None else {str(k): str(v) for k, v in tags.items()},
            save_dir=None,
            log_model=log_model,
            artifact_location=artifact_location,
            run_id=run_id,
        )
        self.attached = run_id is not None
        # the logger's own copy of what it was given (never Lightning's private attributes)
        self._store = {"uri": tracking_uri, "experiment": experiment_name, "artifacts": artifact_location}
        self._reused_run, self._prior_status = run_id, None
        self._prepared = False
        self.flush_every_s = float(flush_every_s)
        self._pending: list = []  # mlflow.entities.Metric, written by flush()
        self._last_flush = -math.inf

    def _prepare_experiment(self) -> None:
        """Create or find and tag the experiment (a reused run: its experiment), once."""
        from mlflow.exceptions import MlflowException

        client = client_for(self._store["uri"])
        if self._reused_run is None:
            ensure_experiment(client, self._store["experiment"], self._store["artifacts"])
            return
        try:
            run = client.get_run(self._reused_run)
        except MlflowException as exc:
            raise InputError(
                f"MLflow run {self._reused_run} (recorded in the checkpoint) is not in the store {self._store['uri']}:"
                " pass --trainer.logger.init_args.tracking_uri of the fit's store, or --trainer.logger null"
            ) from exc
        self._prior_status = run.info.status
        tag_model_training(client, client.get_experiment(run.info.experiment_id))

    def discard_new_store(self) -> None:
        """Remove the SQLite store (and its folder) that building this logger created, if no run was
        ever started in it: a command refused before its first unit of work leaves nothing behind."""
        if self._prepared:
            return
        for path in self._new_store:  # the file first, then its folder if nothing else is in it
            if path.is_file():
                path.unlink()
            elif path.is_dir() and not any(path.iterdir()):
                path.rmdir()

    @property
    @rank_zero_experiment
    def experiment(self):
        """The ``MlflowClient`` (Lightning's); on first use the experiment is prepared first."""
        if not self._prepared:
            self._prepare_experiment()
            self._prepared = True
        return super().experiment

    def log_hyperparams(self, params: Any) -> None:
        """Log hparams on a new run only: a run reused by ``test``/``validate`` keeps the fit's
        parameters (MLflow forbids changing a param; the stage's config is logged as a file)."""
        if not self.attached:
            super().log_hyperparams(params)

    @rank_zero_only
    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Keep ``metrics`` (named and stamped as Lightning's logger does) for the next batch write."""
        if self.flush_every_s == 0:
            super().log_metrics(metrics, step)
            return
        from mlflow.entities import Metric

        timestamp_ms = int(time.time() * 1000)
        for key, value in metrics.items():
            if isinstance(value, str):
                continue  # Lightning's logger discards these too
            name = re.sub("[^a-zA-Z0-9_/. -]+", "", key)  # MLflow's allowed characters, as Lightning's logger
            if name != key:
                rank_zero_warn(
                    "MLFlow only allows '_', '/', '.' and ' ' special characters in metric name."
                    f" Replacing {key} with {name}.",
                    category=RuntimeWarning,
                )
            self._pending.append(Metric(key=name, value=float(value), timestamp=timestamp_ms, step=step or 0))
        if time.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    @rank_zero_only
    def flush(self) -> None:
        """Write the metrics logged since the last write (in batches of MLflow's 1000)."""
        pending, self._pending = self._pending, []
        self._last_flush = time.monotonic()
        if not pending:  # nothing to write: never creates a run
            return
        for i in range(0, len(pending), 1000):
            self.experiment.log_batch(run_id=self.run_id, metrics=pending[i : i + 1000])

    def finalize(self, status: str = "success") -> None:
        """Write the metrics still held, then end the run: Lightning passes ``"failed"`` for any
        exception and for Ctrl-C alike, from inside its ``except`` block; an interrupt
        (``KeyboardInterrupt`` being handled) ends the run ``KILLED``. A reused run gets back the
        status it had before this stage."""
        interrupted = isinstance(sys.exc_info()[1], KeyboardInterrupt)
        if status == "failed":
            held = len(self._pending)
            try:  # the fit's own error is the one to show, not a store that cannot be written
                self.flush()
            except Exception as exc:
                rank_zero_warn(f"MLflow: {held} metric values of the failed run could not be written ({exc})")
            status = KILLED if interrupted else status
        else:
            self.flush()
        if self.attached and self._prior_status in (FINISHED, FAILED, KILLED):
            status = self._prior_status
        super().finalize(status)


def flatten(tree: Any, prefix: str = "") -> dict[str, str]:
    """Nested dicts/lists to ``{"a.b.0": "value"}`` (MLflow params are flat strings)."""
    out: dict[str, str] = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(tree, list) and tree and all(isinstance(v, dict) for v in tree):
        for i, v in enumerate(tree):
            out.update(flatten(v, f"{prefix}{i}."))
    else:
        out[prefix[:-1]] = str(tree)[:6000]
    return out


def _dataset_name(paths: list[Path], given: Any) -> str:
    if isinstance(given, (str, Path)):
        return Path(given).stem or str(given)
    return paths[0].stem if len(paths) == 1 else f"{paths[0].stem}+{len(paths) - 1}"


def dataset_input(dm: Any):
    """The dataset of a DataModule as an MLflow ``DatasetInput`` (context ``training``): name (the
    file or directory stem), digest = the dataset fingerprint, source = its path(s), schema = the
    per-step arrays of an episode (``mlflow_tensorspec``: labels as targets, the rest as features),
    profile = episodes, samples and origins."""
    import numpy as np
    from mlflow.data.schema import TensorDatasetSchema
    from mlflow.entities import Dataset, DatasetInput, InputTag
    from mlflow.types import Schema, TensorSpec

    from mpc_clone.core.dataset import STEP_FIELDS

    info, n = dm.info, int(dm.n_joints)
    given = dm.path
    paths = [Path(p).resolve() for p in info.paths]
    source: dict[str, Any] = {"uri": str(Path(given).resolve()) if isinstance(given, (str, Path)) else str(paths[0])}
    if len(paths) > 1:
        source["files"] = [str(p) for p in paths]

    def spec(key: str) -> TensorSpec:
        dtype, tail = STEP_FIELDS[key]
        return TensorSpec(np.dtype(dtype), (-1, *tail(n)), key)

    schema = TensorDatasetSchema(
        features=Schema([spec(k) for k in STEP_FIELDS if k != "actions"]), targets=Schema([spec("actions")])
    )
    profile = {
        "episodes": info.episodes,
        "samples": info.samples,
        "valid_samples": info.valid_samples,
        "files": len(paths),
        "origins": info.origins,
        "n_joints": n,
    }
    dataset = Dataset(
        name=_dataset_name(paths, given),
        digest=str(dm.fingerprint),
        source_type="local",
        source=json.dumps(source),
        schema=json.dumps(schema.to_dict()),
        profile=json.dumps(profile),
    )
    return DatasetInput(dataset=dataset, tags=[InputTag(key="mlflow.data.context", value="training")])


class MLflowSaveConfigCallback(SaveConfigCallback):
    """Logs the resolved config to the MLflow run instead of a log directory.

    With an SQLite store ``trainer.log_dir`` is None and the stock callback fails (Lightning
    issue #19441). On ``fit`` the full config becomes ``config.yaml`` and flat ``config/...``
    params plus tags (model, view, loss, observation, dataset fingerprint) and the dataset as an
    MLflow input; other subcommands log ``config_<stage>.yaml`` only, so parameters of the ``fit``
    are never overwritten.
    """

    def __init__(
        self,
        parser,
        config,
        config_filename: str = "config.yaml",
        overwrite: bool = False,
        multifile: bool = False,
        save_to_log_dir: bool = False,
    ) -> None:
        super().__init__(parser, config, config_filename, overwrite, multifile, save_to_log_dir=False)

    def save_config(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        logger = trainer.logger
        if not isinstance(logger, MLFlowLogger):
            return
        stage = str(getattr(stage, "value", stage))  # TrainerFn enum -> "fit", "test", ...
        text = self.parser.dump(self.config, skip_unset=False)  # keep explicit nulls (jsonargparse >= 4.49)
        client, run_id = logger.experiment, logger.run_id
        if stage == "fit":
            client.log_text(run_id, text, self.config_filename)
            from mlflow.entities import Param

            params = [Param(f"config/{k}", v) for k, v in flatten(yaml.safe_load(text)).items()]
            for i in range(0, len(params), 100):
                client.log_batch(run_id, params=params[i : i + 100])
        else:
            client.log_text(run_id, text, f"config_{stage}.yaml")
        dm = trainer.datamodule
        resolve = getattr(pl_module, "resolve_goal_anchor", None)  # the default decided now: the run states it
        anchor = resolve(dm) if callable(resolve) else None
        hp = dict(pl_module.hparams)
        if stage == "fit" and getattr(dm, "info", None) is not None:
            retry(client.log_inputs, run_id, datasets=[dataset_input(dm)])  # trials at once: the same row
        tags = {
            # the architecture (the injected net's class: MLP, GRUNet); the view tells flat from window
            "model": getattr(pl_module, "arch", type(pl_module).__name__),
            "loss": hp.get("loss"),
            "observation": hp.get("observation"),
            "goal_anchor": anchor,
            "view": getattr(dm, "view", None),
            "dataset": getattr(dm, "fingerprint", None),
            "dataset_path": str(getattr(dm, "path", "")),
        }
        for key, value in tags.items():
            if value is not None:
                client.set_tag(run_id, key, str(value))
