"""ModelCheckpoint that files checkpoints per MLflow run and records the run in every checkpoint.

With an SQLite MLflow store the logger has no ``save_dir``, so checkpoints get an explicit
directory: ``<root>/<run_id>`` (root ``checkpoints`` by default). Every checkpoint carries a small
``mpc_clone`` section (MLflow run, policy and net classes, observation mode, view, window, dataset
fingerprint) so that ``mpc-clone test --ckpt_path`` logs into the same run as the ``fit`` that
made it, and the evaluator and exporter know what input the policy expects.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import MLFlowLogger

from mpc_clone.core.robot import ROBOT_ALLOW_CONTACT_KEY, ROBOT_HEADER_KEYS
from mpc_clone.lightning_modules.checkpoint_io import CKPT_KEY
from mpc_clone.lightning_modules.injected import class_path


def run_metadata(trainer: L.Trainer, pl_module: L.LightningModule | None = None) -> dict[str, Any]:
    """Plain-type facts about the run that a checkpoint must carry."""
    meta: dict[str, Any] = {}
    if pl_module is not None:
        meta["model_class"] = class_path(type(pl_module))
        net = getattr(pl_module, "net", None)
        if net is not None:
            meta["net_class"] = class_path(type(net))
    logger = trainer.logger
    # the logger's experiment (an MlflowClient) exists on rank 0 only; rank 0 writes the file
    if isinstance(logger, MLFlowLogger) and trainer.is_global_zero:
        client = logger.experiment
        meta.update(
            mlflow_run_id=logger.run_id,
            mlflow_tracking_uri=client.tracking_uri,
            mlflow_experiment=client.get_experiment(logger.experiment_id).name,
        )
    dm = getattr(trainer, "datamodule", None)
    if dm is not None:
        for key in ("view", "window", "observation", "fingerprint", "n_joints", "split_seed"):
            if hasattr(dm, key):
                meta[key] = getattr(dm, key)
        header = getattr(dm, "header", {}) or {}
        # the robot (with its assets and joint selection), the plant, and the expert of the labels
        keys = (*ROBOT_HEADER_KEYS, ROBOT_ALLOW_CONTACT_KEY, "actuation", "control_period", "expert_params")
        for key in (*keys, "split_seed", "perturbation", "task"):
            # the data's plant, when perturbed, and its task, when a moving one
            if key in header and (key not in ("perturbation", "task") or header[key]):
                value = header[key]
                meta[key] = value.item() if hasattr(value, "item") else value
    return meta


class RunCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` with a per-run directory and run metadata in the checkpoint.

    Args:
        root: directory under which each run's checkpoints go (``<root>/<run_id>``); used only
            when ``dirpath`` is not given.
        dirpath: explicit checkpoint directory (overrides ``root``).
        filename: checkpoint file name pattern.
        monitor: metric to select the best checkpoint.
        mode: ``min`` or ``max``.
        save_last: also keep ``last.ckpt``.
        save_top_k: number of best checkpoints to keep.
        every_n_epochs: checkpoint period in epochs.
    """

    def __init__(
        self,
        root: str = "checkpoints",
        dirpath: str | None = None,
        filename: str | None = "best-{epoch:02d}",
        monitor: str | None = "val/loss",
        mode: str = "min",
        save_last: bool | None = True,
        save_top_k: int = 1,
        every_n_epochs: int | None = None,
    ) -> None:
        super().__init__(
            dirpath=dirpath,
            filename=filename,
            monitor=monitor,
            mode=mode,
            save_last=save_last,
            save_top_k=save_top_k,
            every_n_epochs=every_n_epochs,
            auto_insert_metric_name=False,
        )
        self.root = root

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self.dirpath is None:
            if isinstance(trainer.logger, MLFlowLogger):
                run_id = trainer.logger.run_id if trainer.is_global_zero else None
                self.dirpath = str(Path(self.root) / str(trainer.strategy.broadcast(run_id)))
            else:  # no MLflow run (fast_dev_run, logger: false): still under root, never ./checkpoints
                self.dirpath = str(Path(self.root) / "no-run")
        super().setup(trainer, pl_module, stage)

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[CKPT_KEY] = run_metadata(trainer, pl_module)
        super().on_save_checkpoint(trainer, pl_module, checkpoint)
