"""MLflow wiring of the Lightning wing: a logger with the project's store defaults, and a
config-saving callback (configs name them as ``mpc_clone.callbacks.MpcMLFlowLogger``).

MLflow 3 refuses the plain ``./mlruns`` file store, so runs go to ``sqlite:///mlruns/mlflow.db``
with artifacts under ``mlruns/artifacts`` (both inside the design card's ``mlruns/`` folder).
Browse them with ``mlflow ui --backend-store-uri sqlite:///mlruns/mlflow.db --host 127.0.0.1``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import lightning.pytorch as L
import yaml
from lightning.pytorch.cli import SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger

DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"


def default_tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)


def artifact_location_for(tracking_uri: str) -> str | None:
    """``<dir of the sqlite file>/artifacts`` as an absolute file URI (None for other stores)."""
    if tracking_uri.startswith("sqlite:///"):
        db = Path(tracking_uri[len("sqlite:///") :])
        db.parent.mkdir(parents=True, exist_ok=True)
        return (db.parent.resolve() / "artifacts").as_uri()
    return None


class MpcMLFlowLogger(MLFlowLogger):
    """``MLFlowLogger`` defaulting to the project's SQLite store; checkpoints logged at the end.

    Args:
        experiment_name: MLflow experiment (one per study).
        run_name: run name shown in the UI.
        tracking_uri: MLflow store; ``$MLFLOW_TRACKING_URI`` or ``sqlite:///mlruns/mlflow.db``.
        tags: extra run tags.
        log_model: log checkpoints as artifacts (``True``: best and last at the end of fit).
        artifact_location: artifact root of a new experiment (default beside the SQLite file).
        run_id: log into this existing run (``test`` after ``fit`` does this from the checkpoint).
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
    ) -> None:
        tracking_uri = tracking_uri or default_tracking_uri()
        super().__init__(
            experiment_name=experiment_name,
            run_name=run_name,
            tracking_uri=tracking_uri,
            tags=tags,
            save_dir=None,
            log_model=log_model,
            artifact_location=artifact_location or artifact_location_for(tracking_uri),
            run_id=run_id,
        )
        self.attached = run_id is not None

    def log_hyperparams(self, params: Any) -> None:
        """Log hparams on a new run only: a run reused by ``test``/``validate`` keeps the fit's
        parameters (MLflow forbids changing a param; the stage's config is logged as a file)."""
        if not self.attached:
            super().log_hyperparams(params)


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


class MLflowSaveConfigCallback(SaveConfigCallback):
    """Logs the resolved config to the MLflow run instead of a log directory.

    With an SQLite store ``trainer.log_dir`` is None and the stock callback fails (Lightning
    issue #19441). On ``fit`` the full config becomes ``config.yaml`` and flat ``config/...``
    params plus tags (model, view, loss, observation, dataset fingerprint); other subcommands log
    ``config_<stage>.yaml`` only, so parameters of the ``fit`` are never overwritten.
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
        text = self.parser.dump(self.config, skip_none=False)
        client, run_id = logger.experiment, logger.run_id
        if stage == "fit":
            client.log_text(run_id, text, self.config_filename)
            from mlflow.entities import Param

            params = [Param(f"config/{k}", v) for k, v in flatten(yaml.safe_load(text)).items()]
            for i in range(0, len(params), 100):
                client.log_batch(run_id, params=params[i : i + 100])
        else:
            client.log_text(run_id, text, f"config_{stage}.yaml")
        hp = dict(pl_module.hparams)
        dm = trainer.datamodule
        tags = {
            # the architecture (the injected net's class: MLP, GRUNet); the view tells flat from window
            "model": getattr(pl_module, "arch", type(pl_module).__name__),
            "loss": hp.get("loss"),
            "observation": hp.get("observation"),
            "view": getattr(dm, "view", None),
            "dataset": getattr(dm, "fingerprint", None),
            "dataset_path": str(getattr(dm, "path", "")),
        }
        for key, value in tags.items():
            if value is not None:
                client.set_tag(run_id, key, str(value))
