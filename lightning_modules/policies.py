"""Behaviour-cloning systems (LightningModules) around the plain nets in ``components``.

Every policy takes RAW SI observations and returns RAW actions (the dataset's ``actions`` units):
the normalisation statistics are buffers of the module, so checkpoints are self-contained. The
loss is computed in normalised action space (so large-torque joints do not dominate); metrics
see raw units.

Batches are dicts: ``{"obs": [B, d], "act": [B, n]}`` for the flat and window views,
``{"obs": [B, T, d], "act": [B, T, n], "mask": [B, T] bool}`` for the sequence view (True = the
step counts for loss and metrics: False for the padding at the end of a row and for steps the
expert flagged as failed).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning.pytorch as L
import torch
import torch.nn.functional as F
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor, nn

from .components import MLP, GRUNet
from .metrics import make_metrics
from .normalizer import Normalizer

LOSSES = ("mse", "mae")
SCHEDULERS = ("cosine",)
OBSERVATIONS = ("cartesian", "cartesian_error", "joint_target")
_STAT_KEYS = ("obs_mean", "obs_std", "act_mean", "act_std")


class BCPolicy(L.LightningModule):
    """Base behaviour-cloning system: normalisation, loss, metrics, optimiser.

    Subclasses set ``self.net`` and may override ``net_forward``. Not meant to be used directly.

    Args:
        input_dim: Observation size ``d`` (linked from the datamodule).
        output_dim: Action size ``n`` (linked from the datamodule).
        loss: ``"mse"`` or ``"mae"``, computed on normalised actions.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        scheduler: ``"cosine"`` (annealed over ``trainer.max_epochs``) or ``None`` (constant lr).
        observation: Observation mode the policy expects: ``cartesian``, ``cartesian_error`` or
            ``joint_target`` (stored in the hyperparameters for the evaluator and the exporter).
    """

    net: nn.Module
    expected_view = "flat"

    def __init__(
        self,
        input_dim: int = 9,
        output_dim: int = 3,
        loss: str = "mse",
        lr: float = 1e-3,
        weight_decay: float = 1e-2,
        scheduler: str | None = None,
        observation: str = "cartesian",
    ) -> None:
        super().__init__()
        if loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
        if scheduler is not None and scheduler not in SCHEDULERS:
            raise ValueError(f"scheduler must be one of {SCHEDULERS} or None, got {scheduler!r}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
        # Collects the init args of the whole subclass chain (hidden_dims, window, ...).
        self.save_hyperparameters()
        self.obs_norm = Normalizer(input_dim)
        self.act_norm = Normalizer(output_dim)
        self.register_buffer("stats_set", torch.tensor(False))
        self.train_metrics = make_metrics(output_dim, prefix="train/")
        self.val_metrics = make_metrics(output_dim, prefix="val/")
        self.test_metrics = make_metrics(output_dim, prefix="test/")
        # epoch loss as a plain (sum, rows) pair: a torchmetrics MeanMetric update costs ~0.2 ms a
        # step inside Lightning's loop, more than the rest of the bookkeeping together
        self._loss_acc: dict[str, list] = {stage: [None, 0] for stage in ("train", "val", "test")}

    # ----------------------------------------------------------------- normalisation
    def set_normalization(self, obs_mean: Tensor, obs_std: Tensor, act_mean: Tensor, act_std: Tensor) -> None:
        """Set the observation/action statistics (training split) and mark them as set.

        Args:
            obs_mean: Observation mean ``[d]``.
            obs_std: Observation standard deviation ``[d]``.
            act_mean: Action mean ``[n]``.
            act_std: Action standard deviation ``[n]``.
        """
        self.obs_norm.set_stats(obs_mean, obs_std)
        self.act_norm.set_stats(act_mean, act_std)
        self.stats_set.fill_(True)

    def setup(self, stage: str) -> None:
        """Take the normalisation statistics from the datamodule unless they are already set.

        Statistics restored from a checkpoint (``stats_set`` is a buffer) are never overwritten.
        """
        trainer = self._trainer
        datamodule = getattr(trainer, "datamodule", None) if trainer is not None else None
        self._check_data(datamodule)
        if bool(self.stats_set):
            return
        get_stats = getattr(datamodule, "normalization_stats", None)
        stats = get_stats() if callable(get_stats) else None
        if stats is None:
            rank_zero_warn(
                f"{type(self).__name__}: no normalization statistics (datamodule lacks normalization_stats()"
                " or returned None); using identity normalization."
            )
            return
        missing = [k for k in _STAT_KEYS if k not in stats]
        if missing:
            raise KeyError(f"normalization_stats() is missing {missing}")
        self.set_normalization(**{k: stats[k] for k in _STAT_KEYS})

    def _check_data(self, datamodule: Any) -> None:
        """Refuse a datamodule whose view, window or observation this policy cannot consume."""
        view = getattr(datamodule, "view", None)
        if view is not None and view != self.expected_view:
            raise ValueError(
                f"{type(self).__name__} trains on the {self.expected_view!r} view but the data has "
                f"view={view!r}: set --data.view {self.expected_view}"
            )
        window = self.hparams.get("window")
        if window is not None and getattr(datamodule, "window", window) != window:
            raise ValueError(f"model window={window} but data window={datamodule.window}: they must match")
        observation = getattr(datamodule, "observation", None)
        if observation is not None and observation != self.hparams.observation:
            raise ValueError(f"model observation={self.hparams.observation!r} but data observation={observation!r}")

    # ----------------------------------------------------------------- forward
    def net_forward(self, obs_n: Tensor) -> Tensor:
        """Map normalised observations to normalised actions (same leading shape)."""
        return self.net(obs_n)

    def forward(self, obs: Tensor) -> Tensor:
        """Map raw observations ``[..., d]`` to raw actions ``[..., n]``."""
        return self.act_norm.denormalize(self.net_forward(self.obs_norm.normalize(obs)))

    def reset_state(self, batch_size: int = 1) -> None:
        """Start a new episode (no-op for memoryless policies).

        Args:
            batch_size: Number of episodes run in parallel.
        """

    @torch.no_grad()
    def step(self, obs: Tensor) -> Tensor:
        """Closed-loop control step: raw ``obs [B, d]`` to raw ``act [B, n]`` (no gradients)."""
        return self(obs)

    # ----------------------------------------------------------------- steps
    def _loss(self, pred: Tensor, target: Tensor) -> Tensor:
        if self.hparams.loss == "mae":
            return F.l1_loss(pred, target)
        return F.mse_loss(pred, target)

    def model_step(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Shared step: loss on normalised actions, predictions and targets in raw units.

        Args:
            batch: ``obs``, ``act`` and, for sequences, ``mask`` (True = valid step).

        Returns:
            ``(loss, preds, targets)`` with ``preds``/``targets`` of shape ``[K, n]``: the valid
            rows only (``K = mask.sum()`` for sequences, ``B`` otherwise). ``preds`` is detached.
        """
        obs, act = batch["obs"], batch["act"]
        pred_n = self.net_forward(self.obs_norm.normalize(obs))
        target_n = self.act_norm.normalize(act)
        mask = batch.get("mask")
        if mask is not None:
            mask = mask.bool()
            pred_n, target_n, act = pred_n[mask], target_n[mask], act[mask]
        n = act.shape[-1]
        pred_n, target_n, act = pred_n.reshape(-1, n), target_n.reshape(-1, n), act.reshape(-1, n)
        loss = self._loss(pred_n, target_n)
        preds = self.act_norm.denormalize(pred_n.detach())
        return loss, preds, act

    def _shared_step(self, batch: Mapping[str, Tensor], stage: str, batch_idx: int) -> Tensor:
        """Update the stage's metrics and loss mean; log once per epoch (see ``_log_epoch``).

        ``self.log`` costs ~0.3 ms a call in Lightning 2.6, so logging the 11 metrics and the loss
        every step tripled the epoch time of MLP_Deep (``mpc-clone benchmark train``). Metrics and
        the loss mean are torchmetrics objects updated per step and logged at epoch end; the
        training step loss goes to the progress bar every ``log_every_n_steps`` steps.
        """
        loss, preds, targets = self.model_step(batch)
        getattr(self, f"{stage}_metrics").update(preds, targets)
        # weighted by the number of valid rows, so the epoch loss is a per-step average
        acc, rows = self._loss_acc[stage], preds.shape[0]
        acc[0] = loss.detach() * rows if acc[0] is None else acc[0] + loss.detach() * rows
        acc[1] += rows
        if stage == "train" and batch_idx % self._log_every == 0:
            self.log("train/loss_step", loss.detach(), on_step=True, on_epoch=False, prog_bar=True)
        return loss

    @property
    def _log_every(self) -> int:
        return self._trainer.log_every_n_steps if self._trainer is not None else 50

    def _log_epoch(self, stage: str) -> None:
        acc = self._loss_acc[stage]
        if acc[0] is not None:
            mean = acc[0] / max(acc[1], 1)
            self.log(f"{stage}/loss", mean, on_step=False, on_epoch=True, prog_bar=stage != "test", sync_dist=True)
        self._loss_acc[stage] = [None, 0]
        self.log_dict(getattr(self, f"{stage}_metrics"), on_step=False, on_epoch=True)

    def training_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "train", batch_idx)

    def validation_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "val", batch_idx)

    def test_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "test", batch_idx)

    def on_train_epoch_end(self) -> None:
        self._log_epoch("train")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")

    def predict_step(self, batch: Any, batch_idx: int, dataloader_idx: int = 0) -> Tensor:
        """Return raw actions for ``batch["obs"]`` (a bare tensor or ``(obs, ...)`` also works)."""
        if isinstance(batch, Mapping):
            obs = batch["obs"]
        elif isinstance(batch, (list, tuple)):
            obs = batch[0]
        else:
            obs = batch
        return self(obs)

    # ----------------------------------------------------------------- optim
    def configure_optimizers(self) -> Any:
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        if self.hparams.scheduler is None:
            return optimizer
        max_epochs = self.trainer.max_epochs
        if max_epochs is None or max_epochs < 1:
            raise ValueError("scheduler='cosine' needs a finite trainer.max_epochs")
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max_epochs)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}


class MLPPolicy(BCPolicy):
    """Feed-forward policy on the flat view ``obs [B, d] -> act [B, n]`` (paper's MLP_* configs).

    Args:
        input_dim: Observation size ``d``.
        output_dim: Action size ``n``.
        hidden_dims: Hidden layer widths; default is the paper's MLP_Deep.
        dropout: Dropout after each hidden activation.
        activation: Hidden activation (``relu``, ``tanh``, ``gelu``, ``elu``, ``silu``, ``leaky_relu``).
        loss: ``"mse"`` or ``"mae"``, computed on normalised actions.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        scheduler: ``"cosine"`` or ``None``.
        observation: Observation mode: ``cartesian``, ``cartesian_error`` or ``joint_target``.
    """

    def __init__(
        self,
        input_dim: int = 9,
        output_dim: int = 3,
        hidden_dims: list[int] = [256, 128, 64, 32],  # noqa: B006 (copied below; CLI shows the default)
        dropout: float = 0.0,
        activation: str = "relu",
        loss: str = "mse",
        lr: float = 1e-3,
        weight_decay: float = 1e-2,
        scheduler: str | None = None,
        observation: str = "cartesian",
    ) -> None:
        hidden_dims = [int(h) for h in hidden_dims]
        super().__init__(
            input_dim=input_dim,
            output_dim=output_dim,
            loss=loss,
            lr=lr,
            weight_decay=weight_decay,
            scheduler=scheduler,
            observation=observation,
        )
        self.net = MLP(input_dim, output_dim, hidden_dims, activation=activation, dropout=dropout)


class WindowMLPPolicy(MLPPolicy):
    """MLP on the window view: ``obs = [s_{t-W+1}, ..., s_t, goal]`` flattened by the datamodule.

    The net is the same MLP; ``window`` is stored in the hyperparameters so the evaluator can
    build the same input in closed loop.

    Args:
        input_dim: Observation size ``window * state_dim + goal_dim`` (33 for the paper: 5*6+3).
        output_dim: Action size ``n``.
        window: Number of stacked states ``W``.
        hidden_dims: Hidden layer widths.
        dropout: Dropout after each hidden activation.
        activation: Hidden activation.
        loss: ``"mse"`` or ``"mae"``, computed on normalised actions.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        scheduler: ``"cosine"`` or ``None``.
        observation: Observation mode of each stacked state/goal.
    """

    expected_view = "window"

    def __init__(
        self,
        input_dim: int = 33,
        output_dim: int = 3,
        window: int = 5,
        hidden_dims: list[int] = [256, 128, 64, 32],  # noqa: B006 (copied in MLPPolicy)
        dropout: float = 0.0,
        activation: str = "relu",
        loss: str = "mse",
        lr: float = 1e-3,
        weight_decay: float = 1e-2,
        scheduler: str | None = None,
        observation: str = "cartesian",
    ) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        super().__init__(
            input_dim=input_dim,
            output_dim=output_dim,
            hidden_dims=hidden_dims,
            dropout=dropout,
            activation=activation,
            loss=loss,
            lr=lr,
            weight_decay=weight_decay,
            scheduler=scheduler,
            observation=observation,
        )


class GRUPolicy(BCPolicy):
    """Recurrent policy on the sequence view ``obs [B, T, d] -> act [B, T, n]``.

    For closed-loop control use ``reset_state(batch_size)`` at the start of each episode and
    ``step(obs [B, d])`` at every control step: the hidden state is carried between calls (the
    original implementation reset it every step).

    Args:
        input_dim: Observation size ``d``.
        output_dim: Action size ``n``.
        hidden: GRU hidden width (paper's GRU_Medium: 128).
        layers: Number of stacked GRU layers (paper's GRU_Medium: 2).
        dropout: Dropout between GRU layers.
        loss: ``"mse"`` or ``"mae"``, computed on normalised actions.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        scheduler: ``"cosine"`` or ``None``.
        observation: Observation mode: ``cartesian``, ``cartesian_error`` or ``joint_target``.
    """

    expected_view = "sequence"

    def __init__(
        self,
        input_dim: int = 9,
        output_dim: int = 3,
        hidden: int = 128,
        layers: int = 2,
        dropout: float = 0.0,
        loss: str = "mse",
        lr: float = 1e-3,
        weight_decay: float = 1e-2,
        scheduler: str | None = None,
        observation: str = "cartesian",
    ) -> None:
        super().__init__(
            input_dim=input_dim,
            output_dim=output_dim,
            loss=loss,
            lr=lr,
            weight_decay=weight_decay,
            scheduler=scheduler,
            observation=observation,
        )
        self.net = GRUNet(input_dim, output_dim, hidden=hidden, layers=layers, dropout=dropout)
        self._h: Tensor | None = None
        self._batch_size: int | None = None

    def net_forward(self, obs_n: Tensor) -> Tensor:
        """Normalised ``[B, T, d]`` to normalised ``[B, T, n]``, starting from a zero hidden state."""
        if obs_n.dim() != 3:
            raise ValueError(
                f"GRUPolicy.forward expects sequences [B, T, d], got {tuple(obs_n.shape)};"
                " use reset_state() + step() for one control step at a time"
            )
        out, _ = self.net(obs_n)
        return out

    def reset_state(self, batch_size: int = 1) -> None:
        """Clear the hidden state before a new episode.

        Args:
            batch_size: Number of episodes that ``step`` will receive in parallel.
        """
        self._h = None
        self._batch_size = batch_size

    @torch.no_grad()
    def step(self, obs: Tensor) -> Tensor:
        """One control step: raw ``obs [B, d]`` to raw ``act [B, n]``, carrying the hidden state."""
        if obs.dim() != 2:
            raise ValueError(f"step expects [B, d], got {tuple(obs.shape)}")
        if self._batch_size is not None and obs.shape[0] != self._batch_size:
            raise ValueError(f"step got batch {obs.shape[0]} but reset_state({self._batch_size}) was called")
        x = self.obs_norm.normalize(obs).unsqueeze(1)
        out, self._h = self.net(x, self._h)
        return self.act_norm.denormalize(out.squeeze(1))
