"""The behaviour-cloning system (a LightningModule) around an injected net from ``components``.

One class serves every variant; what differs follows from the injected net and ``input_window``:

* a feed-forward net (``MLP``) with ``input_window == 1``: the ``flat`` view, ``obs [B, d] -> act [B, n]``;
* the same net with ``input_window > 1``: the ``window`` view (``W`` stacked states and the goal);
* a recurrent net (``net.recurrent = True``, e.g. ``GRUNet``): the ``sequence`` view,
  ``obs [B, T, d] -> act [B, T, n]``, and a hidden state carried by ``step`` in closed loop.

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
from typing import Any, Literal

import lightning.pytorch as L
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor, nn

from mpc_clone.core.errors import InputError
from mpc_clone.core.observation import OBS_MODES, OBSERVER_MODES
from mpc_clone.core.observer import ObserverParams

from .injected import describe
from .metrics import EpochAccumulator, make_metrics
from .normalizer import Normalizer

LOSSES = ("mse", "mae")
# observations from which the expert's action at rest on its goal is known, so that a policy may be
# anchored there: joint_error (0 on the nominal plant for the plain linear MPC: both actuation modes
# compensate gravity and bias) and joint_error_observer (-d_hat: the offset-free MPC's steady-state
# control, whatever the plant; its data are always the offset-free expert's)
ANCHOR_MODES = ("joint_error", "joint_error_observer")
_STAT_KEYS = ("obs_mean", "obs_std", "act_mean", "act_std")


def anchor_arrays(observation: str, input_dim: int, output_dim: int) -> tuple[Tensor, Tensor]:
    """The goal anchor's input mask (the columns the anchor keeps: the joint angles, and the
    disturbance estimate in the observer mode) and its rest matrix ``R`` (raw action at rest on
    the goal = raw observation @ R: 0, or ``-d_hat`` in the observer mode)."""
    n, col = output_dim, torch.arange(input_dim)
    rest = torch.zeros(input_dim, output_dim)
    if observation in OBSERVER_MODES:
        rest[input_dim - n :] = -torch.eye(n)
        return (col < n) | (col >= input_dim - n), rest
    return col < n, rest


class BCPolicy(L.LightningModule):
    """Behaviour cloning of the expert with an injected net: normalisation, loss, metrics, optimiser.

    Attributes (read by the evaluator and the exporter): ``input_dim`` and ``output_dim`` (the
    net's), ``window`` (``input_window``: 1 unless the window view), ``view`` (``flat``,
    ``window`` or ``sequence``), ``recurrent``, ``arch`` (the net's class name);
    ``hparams.observation``.

    Args:
        net: The network, normalised observations to normalised actions. It must expose
            ``input_dim`` and ``output_dim`` (the CLI links them from ``data.obs_dim`` and
            ``data.act_dim``); ``recurrent = True`` marks a net called as ``net(x, h) -> (y, h)``.
        optimizer: Optimiser factory, called with the parameters (config: ``class_path`` and
            ``init_args`` of any ``torch.optim`` optimiser).
        lr_scheduler: Scheduler factory called with the optimiser, or ``None`` for a constant
            learning rate; ``ReduceLROnPlateau`` monitors ``val/loss``.
        lr_interval: Step the scheduler every ``epoch`` or every ``step``.
        loss: ``"mse"`` or ``"mae"``, computed on normalised actions.
        observation: Observation mode the policy expects (one of ``core.observation.OBS_MODES``);
            the CLI links it from ``data.observation``.
        input_window: States stacked in each observation (oldest first, then the goal), 1 for
            none; the CLI links it from the data (``data.window`` in the window view, 1 otherwise).
            Named apart from ``data.window``, which stays 5 in the other views: Lightning refuses
            to start when module and datamodule hparams share a key with different values.
        observer: The ``joint_error_observer`` mode's disturbance observer ``{gain, delay, dt}``
            (the offset-free expert's, which every runner of the policy must run); the CLI links
            it from ``data.observer_params``; None for every other mode.
        goal_anchor: Anchor the policy at the goal: ``u = f(q, qd, e) - f(q, 0, 0)`` (``e = q_des
            - q``), so that at rest on the goal it commands exactly the expert's 0 whatever the
            posture, instead of the small offset a regression leaves there (a steady-state error
            of millimetres at the hand on a long arm); in the ``joint_error_observer`` mode
            ``u = f(q, qd, e, d) - f(q, 0, 0, d) - d``, the offset-free expert's rest ``-d_hat``.
            Flat policies of those two modes only; trained and run anchored (two passes of the
            net), and exported so. ``None`` (the default): decided when fit attaches the data,
            anchored where it can be and the data's expert's rest is known (``joint_error``: the
            linear MPC without a disturbance estimate), and recorded as true or false in the
            checkpoint; a module never attached to data stays unanchored.
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        lr_scheduler: LRSchedulerCallable | None = None,
        lr_interval: Literal["epoch", "step"] = "epoch",
        loss: str = "mse",
        observation: str = "cartesian",
        input_window: int = 1,
        observer: dict | None = None,
        goal_anchor: bool | None = None,
    ) -> None:
        super().__init__()
        if loss not in LOSSES:
            raise InputError(f"--model.loss must be one of {', '.join(LOSSES)}, got {loss!r}")
        if observation not in OBS_MODES:
            raise InputError(f"--model.observation must be one of {', '.join(OBS_MODES)}, got {observation!r}")
        if input_window < 1:
            raise InputError(f"input_window must be >= 1, got {input_window}")
        if observer is not None and observation not in OBSERVER_MODES:
            raise InputError(
                f"--model.observer: only the {', '.join(OBSERVER_MODES)} observation takes an observer, not"
                f" {observation!r}"
            )
        if observer is not None:
            observer = ObserverParams.from_dict(dict(observer), "--model.observer").to_dict()
        try:
            self.input_dim, self.output_dim = int(net.input_dim), int(net.output_dim)
        except AttributeError as exc:
            raise TypeError(f"the net ({type(net).__name__}) must expose input_dim and output_dim") from exc
        self.recurrent = bool(getattr(net, "recurrent", False))
        if self.recurrent and input_window != 1:
            raise InputError(f"a recurrent net takes the sequence view: input_window must be 1, got {input_window}")
        self.window = int(input_window)
        self.anchorable = observation in ANCHOR_MODES and not self.recurrent and self.window == 1
        if goal_anchor and not self.anchorable:
            raise InputError(
                f"--model.goal_anchor needs a flat {' or '.join(ANCHOR_MODES)} policy, not {observation!r}"
                f" ({'recurrent' if self.recurrent else f'window {self.window}'})"
            )
        self.goal_anchor = bool(goal_anchor)  # None: decided in setup, from the data
        self.view = "sequence" if self.recurrent else ("window" if self.window > 1 else "flat")
        self.net = net
        self._make_optimizer, self._make_scheduler = optimizer, lr_scheduler
        # hparams hold plain types. Built by LightningCLI, save_hyperparameters takes the parsed
        # config (the net as class_path/init_args, which is how a checkpoint rebuilds it); built in
        # Python, it reads these locals, so the injected objects are replaced by the same records.
        net, optimizer, lr_scheduler = describe(net), describe(optimizer), describe(lr_scheduler)
        if isinstance(net, str):
            rank_zero_warn(
                f"{type(self.net).__name__} keeps no attribute per constructor argument: a checkpoint of this"
                " module cannot rebuild its net (load_module will refuse it)"
            )
        self.save_hyperparameters()
        self.obs_norm = Normalizer(self.input_dim)
        self.act_norm = Normalizer(self.output_dim)
        self.register_buffer("stats_set", torch.tensor(False))
        # the output clamp of closed-loop control (step) and of every exported runtime: the range of
        # the expert's labels in the training split, which the MPC kept feasible for the actuators
        self.register_buffer("act_low", torch.full((self.output_dim,), -torch.inf))
        self.register_buffer("act_high", torch.full((self.output_dim,), torch.inf))
        # the anchor's input [q, 0, 0] ([q, 0, 0, d_hat]): velocity and goal error set to zero, and
        # the expert's rest at the goal, raw action = raw observation @ anchor_rest (0, or -d_hat)
        keep, rest = anchor_arrays(observation, self.input_dim, self.output_dim)
        self.register_buffer("anchor_keep", keep, persistent=False)
        self.register_buffer("anchor_rest", rest, persistent=False)
        self._rest_term = bool(rest.any())  # joint_error rests at 0: no term to add
        self.train_metrics = make_metrics(self.output_dim, prefix="train/")
        self.val_metrics = make_metrics(self.output_dim, prefix="val/")
        self.test_metrics = make_metrics(self.output_dim, prefix="test/")
        # the epoch loss (a plain row-weighted sum: a torchmetrics MeanMetric update costs ~0.2 ms a
        # step) and the rows for the metrics, given to the collection in chunks (see EpochAccumulator)
        self._epoch = {stage: EpochAccumulator() for stage in ("train", "val", "test")}
        self._h: Tensor | None = None  # closed-loop hidden state of a recurrent net
        self._batch_size: int | None = None

    @property
    def arch(self) -> str:
        """The net's class name (``MLP``, ``GRUNet``): the run tag ``model`` and the default policy name."""
        return type(self.net).__name__

    # ----------------------------------------------------------------- normalisation
    def set_normalization(
        self,
        obs_mean: Tensor,
        obs_std: Tensor,
        act_mean: Tensor,
        act_std: Tensor,
        act_min: Tensor | None = None,
        act_max: Tensor | None = None,
    ) -> None:
        """Set the observation/action statistics (training split) and mark them as set.

        Args:
            obs_mean: Observation mean ``[d]``.
            obs_std: Observation standard deviation ``[d]``.
            act_mean: Action mean ``[n]``.
            act_std: Action standard deviation ``[n]``.
            act_min: Smallest label per joint ``[n]``: the lower output clamp of ``step``.
            act_max: Largest label per joint ``[n]``: the upper output clamp of ``step``.
        """
        self.obs_norm.set_stats(obs_mean, obs_std)
        self.act_norm.set_stats(act_mean, act_std)
        if act_min is not None and act_max is not None:
            self.act_low.copy_(torch.as_tensor(act_min).reshape(-1).to(self.act_low))
            self.act_high.copy_(torch.as_tensor(act_max).reshape(-1).to(self.act_high))
        self.stats_set.fill_(True)

    @property
    def action_bounds(self) -> tuple[Tensor, Tensor] | None:
        """``(low, high)`` of the output clamp, or ``None`` when no bounds were set."""
        if not (torch.isfinite(self.act_low).all() and torch.isfinite(self.act_high).all()):
            return None
        return self.act_low, self.act_high

    def setup(self, stage: str) -> None:
        """Take the normalisation statistics from the datamodule unless they are already set.

        Statistics restored from a checkpoint (``stats_set`` is a buffer) are never overwritten.
        """
        trainer = self._attached_trainer()
        datamodule = getattr(trainer, "datamodule", None) if trainer is not None else None
        self._check_data(datamodule)
        self.resolve_goal_anchor(datamodule)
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
        bounds = {k: stats[k] for k in ("act_min", "act_max") if k in stats}
        self.set_normalization(**{k: stats[k] for k in _STAT_KEYS}, **bounds)

    def resolve_goal_anchor(self, datamodule: Any) -> bool:
        """Decide the default ``goal_anchor=None`` from the data (once: the answer is kept in the
        hyperparameters, so the checkpoint records true or false): anchored where it can be and
        the data's expert's rest on its goal is known (0, or the observer mode's -d_hat). Returns
        the anchor in force."""
        if self.hparams.get("goal_anchor", False) is None and datamodule is not None:
            # the observer mode's data are the offset-free expert's, whose rest is -d_hat
            observer = self.hparams.observation in OBSERVER_MODES
            self.goal_anchor = self.anchorable and bool(observer or getattr(datamodule, "expert_rests_at_zero", False))
            self.hparams["goal_anchor"] = self.goal_anchor
        return self.goal_anchor

    def _check_data(self, datamodule: Any) -> None:
        """Refuse a datamodule whose view, window or observation this policy cannot consume."""
        view = getattr(datamodule, "view", None)
        if view is not None and view != self.view:
            raise InputError(
                f"{self.arch} (window={self.window}) trains on the {self.view!r} view but the data has"
                f" view={view!r}: set --data.view {self.view}"
            )
        window = getattr(datamodule, "window", self.window)
        if window != self.window:
            raise InputError(f"model input_window={self.window} but data window={window}: they must match")
        observation = getattr(datamodule, "observation", None)
        if observation is not None and observation != self.hparams.observation:
            raise InputError(f"model observation={self.hparams.observation!r} but data observation={observation!r}")
        observer = getattr(datamodule, "observer_params", None)
        if observer is not None and observer != self.hparams.get("observer"):
            raise InputError(
                f"model observer={self.hparams.get('observer')!r} but the data's expert runs {observer!r}:"
                " they must match"
            )

    # ----------------------------------------------------------------- forward
    def net_forward(self, obs_n: Tensor) -> Tensor:
        """Normalised observations to normalised actions (same leading shape); a recurrent net
        runs over whole sequences ``[B, T, d]`` from a zero hidden state."""
        if not self.recurrent:
            if self.goal_anchor:
                return self._anchored(obs_n)
            return self.net(obs_n)
        if obs_n.dim() != 3:
            raise ValueError(
                f"{self.arch} expects sequences [B, T, d], got {tuple(obs_n.shape)};"
                " use reset_state() + step() for one control step at a time"
            )
        return self.net(obs_n)[0]

    def _anchored(self, obs_n: Tensor) -> Tensor:
        """``f(x) - f(anchor(x)) + rest(x)`` in raw action units, returned normalised: both passes in one call."""
        zero_obs = -self.obs_norm.mean / self.obs_norm.std
        y = self.net(torch.cat([obs_n, torch.where(self.anchor_keep, obs_n, zero_obs)], 0))
        if not self._rest_term:
            return y[: len(obs_n)] - y[len(obs_n) :] - self.act_norm.mean / self.act_norm.std
        rest = self.obs_norm.denormalize(obs_n) @ self.anchor_rest
        return y[: len(obs_n)] - y[len(obs_n) :] + self.act_norm.normalize(rest)

    def forward(self, obs: Tensor) -> Tensor:
        """Map raw observations ``[..., d]`` to raw actions ``[..., n]``."""
        return self.act_norm.denormalize(self.net_forward(self.obs_norm.normalize(obs)))

    def reset_state(self, batch_size: int = 1) -> None:
        """Start a new batch of episodes: clears the hidden state of a recurrent net.

        Args:
            batch_size: Number of episodes that ``step`` will receive in parallel.
        """
        self._h = None
        self._batch_size = batch_size

    @torch.no_grad()
    def step(self, obs: Tensor) -> Tensor:
        """One closed-loop control step: raw ``obs [B, d]`` to raw ``act [B, n]`` (no gradients),
        clamped to the training labels' range (:attr:`action_bounds`), as every exported runtime
        clamps; a recurrent net carries its hidden state from one call to the next."""
        return torch.maximum(torch.minimum(self._step(obs), self.act_high), self.act_low)

    def _step(self, obs: Tensor) -> Tensor:
        if not self.recurrent:
            return self(obs)
        if obs.dim() != 2:
            raise ValueError(f"step expects [B, d], got {tuple(obs.shape)}")
        if self._batch_size is not None and obs.shape[0] != self._batch_size:
            raise ValueError(f"step got batch {obs.shape[0]} but reset_state({self._batch_size}) was called")
        out, self._h = self.net(self.obs_norm.normalize(obs).unsqueeze(1), self._h)
        return self.act_norm.denormalize(out.squeeze(1))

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
        """One step of a stage: its loss for the optimiser; the loss and rows kept for the epoch.

        What is computed on what: ``<stage>/loss`` is the row-weighted mean of every step's loss
        (on normalised actions), and every metric of the stage's collection is computed on every
        valid row of the epoch, in raw units, logged once at the epoch's end. The collection is
        updated in chunks of rows rather than every step (:class:`EpochAccumulator`: the same
        values, without the per-call cost of 11 metric updates each step), and ``self.log`` is
        called once per epoch (~0.3 ms a call in Lightning 2.6). The training step loss goes to the
        progress bar and the logger every ``log_every_n_steps`` steps as ``train/loss_step``.
        """
        loss, preds, targets = self.model_step(batch)
        self._epoch[stage].add(loss, preds, targets, getattr(self, f"{stage}_metrics"))
        if stage == "train" and batch_idx % self._log_every == 0:
            self.log("train/loss_step", loss.detach(), on_step=True, on_epoch=False, prog_bar=True)
        return loss

    def _attached_trainer(self) -> L.Trainer | None:
        """The Trainer, or None for a module used outside one (``self.trainer`` raises then)."""
        try:
            return self.trainer
        except RuntimeError:
            return None

    @property
    def _log_every(self) -> int:
        trainer = self._attached_trainer()
        return trainer.log_every_n_steps if trainer is not None else 50

    def _log_epoch(self, stage: str) -> None:
        epoch, metrics = self._epoch[stage], getattr(self, f"{stage}_metrics")
        epoch.flush(metrics)
        mean = epoch.loss_mean()
        if mean is not None:
            self.log(f"{stage}/loss", mean, on_step=False, on_epoch=True, prog_bar=stage != "test", sync_dist=True)
        epoch.reset()
        self.log_dict(metrics, on_step=False, on_epoch=True)

    def training_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "train", batch_idx)

    def validation_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "val", batch_idx)

    def test_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "test", batch_idx)

    # an epoch that an exception cut short leaves nothing for the next one
    def on_train_epoch_start(self) -> None:
        self._epoch["train"].reset()

    def on_validation_epoch_start(self) -> None:
        self._epoch["val"].reset()

    def on_test_epoch_start(self) -> None:
        self._epoch["test"].reset()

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
        optimizer = self._make_optimizer(self.parameters())
        if self._make_scheduler is None:
            return optimizer
        scheduler = self._make_scheduler(optimizer)
        if getattr(scheduler, "follows_trainer", False):  # e.g. CosineToEnd: its length is the fit's
            per_epoch = self.hparams.lr_interval == "epoch"
            length = self.trainer.max_epochs if per_epoch else self.trainer.estimated_stepping_batches
            if length is None or length < 1:
                raise InputError(f"{type(scheduler).__name__} needs a finite --trainer.max_epochs")
            scheduler.set_length(length)
        config: dict[str, Any] = {"scheduler": scheduler, "interval": self.hparams.lr_interval}
        if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
            config["monitor"] = "val/loss"
        return {"optimizer": optimizer, "lr_scheduler": config}
