"""`mpc-clone benchmark train`: epoch time of Lightning ``fit`` against a bare PyTorch loop.

Both sides run in this process on the same in-memory training tensors, the same MLP architecture
and initial weights, the same batch size, optimiser and augmentation noise, on one thread, so the
ratio measures what the Lightning system (loops, hooks, the DataLoader path, ``self.log``, and the
module's own per-epoch metrics) costs on top of the arithmetic of training.

Equal work on both sides:

* data: one :class:`~mpc_clone.datamodules.mpc_datamodule.MPCDataModule` (flat view, paper noise:
  state 0.01 on the first ``2n`` observation columns, actions 0.005), set up once. Lightning uses
  its ``train_dataloader`` (batches gathered by index) and ``on_after_batch_transfer`` (noise); the
  bare loop shuffles with ``torch.randperm`` each epoch, gathers the same tensors by index and draws
  the same fresh per-batch noise on a copy.
* model: two :class:`~mpc_clone.lightning_modules.policies.BCPolicy` with an ``MLP``, built from the
  same seed (identical weights) with the datamodule's normalisation statistics; the bare loop calls
  ``model.model_step(batch)`` (loss in normalised space, as ``training_step`` does), ``backward``,
  the optimiser from ``model.configure_optimizers()`` (AdamW) and ``zero_grad``, and keeps the
  row-weighted epoch loss (one multiply-add a step).
* metrics: the bare loop computes none. The LightningModule computes its 11 train metrics on every
  row of the epoch (given to the collection in chunks, see
  :class:`~mpc_clone.lightning_modules.metrics.EpochAccumulator`): that cost is the Lightning
  side's, so the ratio answers "what does training through the project's Lightning system cost
  over the plainest loop that trains the same net".

Timing: ``time.perf_counter``. The epochs are interleaved (a bare epoch runs in the timing
callback's ``on_train_epoch_start``, outside the Lightning epoch being timed), so both sides see the
same machine load. The first epoch of each side is a warm-up and is excluded; the reported figure
is the median of the remaining epochs, and ``paired_ratio`` the median of the ratios of each
Lightning epoch to the bare epoch just before it (robust to load that changes during the run). A
Lightning epoch is timed from ``on_train_epoch_start`` to the next ``on_train_epoch_start``
(``on_train_end`` for the last one), so it includes the epoch-end metric computation that
Lightning runs after the ``on_train_epoch_end`` callbacks; the narrower ``on_train_epoch_start`` to
``on_train_epoch_end`` window is reported as well.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
import warnings
from collections.abc import Callable, Sequence
from contextlib import contextmanager

import lightning.pytorch as L
import torch
from rich.console import Console
from rich.table import Table

from mpc_clone.core.errors import InputError
from mpc_clone.datamodules.mpc_datamodule import MPCDataModule
from mpc_clone.lightning_modules import MLP, BCPolicy

_STAT_KEYS = ("obs_mean", "obs_std", "act_mean", "act_std")


class BareLoop:
    """Plain PyTorch training over ``dm.split_tensors("train")``, one :meth:`epoch` at a time.

    Per epoch: ``torch.randperm`` shuffle, index-gathered batches, fresh noise as the datamodule
    draws it, ``model.model_step``, ``backward``, optimiser step, ``zero_grad``; the row-weighted
    epoch loss. No metrics.
    """

    def __init__(self, dm: MPCDataModule, model: BCPolicy, batch_size: int) -> None:
        data = dm.split_tensors("train")
        self.obs, self.act = data["obs"], data["act"]
        self.state_dim = dm.state_dim
        self.state_std, self.action_std = dm.state_noise_std, dm.action_noise_std
        self.model, self.batch_size = model, batch_size
        optimizer = model.configure_optimizers()
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError("the bare loop expects configure_optimizers() to return a bare optimiser")
        self.optimizer = optimizer
        self.loss = float("nan")  # row-weighted mean loss of the last epoch

    def epoch(self) -> float:
        """Run one epoch; returns its wall time in seconds."""
        model, optimizer = self.model, self.optimizer
        obs_all, act_all, s, n_rows = self.obs, self.act, self.state_dim, len(self.obs)
        model.train()
        with torch.enable_grad():
            t0 = time.perf_counter()
            perm = torch.randperm(n_rows)
            loss_sum = torch.zeros(())
            for start in range(0, n_rows, self.batch_size):
                idx = perm[start : start + self.batch_size]
                obs = obs_all[idx]  # advanced indexing copies: the stored tensor never changes
                act = act_all[idx]
                if self.state_std > 0:
                    obs[:, :s] += self.state_std * torch.randn_like(obs[:, :s])
                if self.action_std > 0:
                    act = act + self.action_std * torch.randn_like(act)
                loss, preds, _ = model.model_step({"obs": obs, "act": act})
                loss.backward()
                optimizer.step()
                optimizer.zero_grad()
                loss_sum += loss.detach() * preds.shape[0]
            elapsed = time.perf_counter() - t0
        self.loss = float(loss_sum) / n_rows
        return elapsed


class EpochTimer(L.Callback):
    """Times Lightning train epochs; optionally runs a bare epoch between two Lightning epochs.

    Args:
        between: called at every ``on_train_epoch_start`` before the Lightning epoch's clock starts
            (and after the previous one's stopped); returns the seconds it measured itself.
    """

    def __init__(self, between: Callable[[], float] | None = None) -> None:
        self.between = between
        self.starts: list[float] = []
        self.ends: list[float] = []
        self.period_ends: list[float] = []
        self.between_times: list[float] = []

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.starts:
            self.period_ends.append(time.perf_counter())
        if self.between is not None:
            self.between_times.append(self.between())
        self.starts.append(time.perf_counter())

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.ends.append(time.perf_counter())

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.period_ends.append(time.perf_counter())

    def periods(self) -> list[float]:
        """Seconds from each epoch start to the next one (to ``on_train_end`` for the last)."""
        return [b - a for a, b in zip(self.starts, self.period_ends, strict=True)]

    def windows(self) -> list[float]:
        """Seconds from ``on_train_epoch_start`` to ``on_train_epoch_end`` of each epoch."""
        return [b - a for a, b in zip(self.starts, self.ends, strict=True)]


def median_after_warmup(times: Sequence[float]) -> float:
    """Median of ``times[1:]`` (the first epoch is the warm-up)."""
    if len(times) < 2:
        raise ValueError(f"need a warm-up epoch and at least one timed epoch, got {len(times)} epoch(s)")
    return statistics.median(times[1:])


def paired_ratio(lightning: Sequence[float], bare: Sequence[float]) -> float:
    """Median over the timed epochs of each Lightning epoch over the bare epoch run just before it."""
    pairs = list(zip(lightning[1:], bare[1:], strict=True))
    if not pairs:
        raise ValueError("need a warm-up epoch and at least one timed epoch")
    return statistics.median(a / b for a, b in pairs)


def make_policy(dm: MPCDataModule, hidden_dims: Sequence[int], seed: int) -> BCPolicy:
    """A ``BCPolicy`` with an ``MLP`` for ``dm`` and its normalisation statistics; weights from ``seed``."""
    torch.manual_seed(seed)
    model = BCPolicy(MLP(dm.obs_dim, dm.act_dim, list(hidden_dims)))
    stats = dm.normalization_stats()
    model.set_normalization(**{k: stats[k] for k in _STAT_KEYS})
    return model


@contextmanager
def _quiet_lightning():
    """Silence Lightning's info banners and known-harmless warnings around the benchmark's fits."""
    names = ("lightning.pytorch", "lightning.fabric")
    levels = {n: logging.getLogger(n).level for n in names}
    for n in names:
        logging.getLogger(n).setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            warnings.filterwarnings("ignore", message=".*LeafSpec.*")
            yield
    finally:
        for n, level in levels.items():
            logging.getLogger(n).setLevel(level)


def time_pair(
    dm: MPCDataModule,
    lightning_model: L.LightningModule,
    bare: BareLoop | None,
    epochs: int,
    log_every_n_steps: int = 50,
) -> dict[str, object]:
    """``Trainer.fit`` for ``epochs + 1`` epochs with one ``bare`` epoch before each Lightning epoch.

    Returns per-epoch seconds (warm-up first): ``lightning`` (start to next start), ``windows``
    (start to end hook), ``bare``; and ``loss``, Lightning's last epoch loss.
    """
    timer = EpochTimer(bare.epoch if bare is not None else None)
    with _quiet_lightning():
        trainer = L.Trainer(
            max_epochs=epochs + 1,
            accelerator="cpu",
            devices=1,
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            num_sanity_val_steps=0,
            limit_val_batches=0,
            log_every_n_steps=log_every_n_steps,
            callbacks=[timer],
        )
        trainer.fit(lightning_model, datamodule=dm)
    metrics = trainer.callback_metrics
    loss = metrics.get("train/loss")
    return {
        "lightning": timer.periods(),
        "windows": timer.windows(),
        "bare": timer.between_times,
        "loss": float(loss) if loss is not None else float("nan"),
    }


def bench_train(
    data_path: str,
    epochs: int = 3,
    batch_size: int = 64,
    hidden_dims: list[int] = [256, 128, 64, 32],  # noqa: B006 (copied, never mutated)
    console: Console | None = None,
    threads: int = 1,
    seed: int = 0,
    log_every_n_steps: int = 50,
) -> dict:
    """Time an epoch of Lightning ``fit`` and of a bare PyTorch loop on the same data and model.

    The bare loop is the plainest loop that trains the same net the same way: the same batches
    (index-gathered from the datamodule's train tensors, fresh paper noise per batch), the
    ``model_step`` loss, backward, AdamW step, ``zero_grad``, and no metrics. The Lightning side is
    the project's system: Lightning's loops and hooks, the DataLoader, ``self.log``, and the
    module's 11 train metrics on every row of the epoch.

    Args:
        data_path: HDF5 dataset (file, list or shard directory accepted by ``MPCDataModule``).
        epochs: timed epochs per side; one extra warm-up epoch runs first and is excluded.
        batch_size: samples per batch on both sides.
        hidden_dims: MLP hidden widths (default: the paper's MLP_Deep).
        console: rich console for the table (a fresh one when ``None``).
        threads: ``torch.set_num_threads`` for the run (restored afterwards).
        seed: seed of the initial weights (both sides), shuffles and noise.
        log_every_n_steps: the Trainer's ``log_every_n_steps``.

    Returns:
        ``lightning_ms`` and ``bare_ms`` (median epoch), ``ratio`` (``lightning_ms / bare_ms``),
        ``paired_ratio`` (median of per-epoch pairs), ``lightning_hook_ms`` (start-to-end hook
        window), ``lightning_steps_per_s``, ``bare_steps_per_s``, ``samples``, ``batches``,
        ``batch_size``, ``epochs``, ``threads``, ``log_every_n_steps``, per-epoch lists
        ``lightning_epochs_ms``/``bare_epochs_ms`` (warm-up first) and
        ``lightning_loss``/``bare_loss`` (last epoch).

    Raises:
        InputError: ``epochs`` or ``batch_size`` below 1 (before any work).
    """
    if epochs < 1:
        raise InputError(f"--epochs must be >= 1 (one warm-up epoch runs before the timed ones), got {epochs}")
    if batch_size < 1:
        raise InputError(f"--batch-size must be >= 1, got {batch_size}")
    console = console or Console()
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        dm = MPCDataModule(
            data_path,
            view="flat",
            batch_size=batch_size,
        )
        dm.setup("fit")
        samples = len(dm.split_tensors("train")["obs"])
        batches = math.ceil(samples / batch_size)

        def run() -> tuple[dict[str, object], BareLoop]:
            lit_model = make_policy(dm, hidden_dims, seed)
            bare = BareLoop(dm, make_policy(dm, hidden_dims, seed), batch_size)
            torch.manual_seed(seed + 1)  # shuffles and noise
            return time_pair(dm, lit_model, bare, epochs, log_every_n_steps), bare

        main, bare = run()
    finally:
        torch.set_num_threads(prev_threads)

    lit_s = median_after_warmup(main["lightning"])
    bare_s = median_after_warmup(main["bare"])
    result = {
        "samples": samples,
        "batches": batches,
        "batch_size": batch_size,
        "epochs": epochs,
        "threads": threads,
        "log_every_n_steps": log_every_n_steps,
        "lightning_ms": lit_s * 1e3,
        "lightning_hook_ms": median_after_warmup(main["windows"]) * 1e3,
        "bare_ms": bare_s * 1e3,
        "lightning_steps_per_s": batches / lit_s,
        "bare_steps_per_s": batches / bare_s,
        "ratio": lit_s / bare_s,
        "paired_ratio": paired_ratio(main["lightning"], main["bare"]),
        "lightning_epochs_ms": [t * 1e3 for t in main["lightning"]],
        "bare_epochs_ms": [t * 1e3 for t in main["bare"]],
        "lightning_loss": main["loss"],
        "bare_loss": bare.loss,
    }
    print_result(console, result)
    return result


def print_result(console: Console, r: dict) -> None:
    """Rich table of a :func:`bench_train` result, then the ratio line."""
    table = Table(
        title=(
            f"train epoch, Lightning fit vs bare PyTorch loop: {r['samples']} samples, batch {r['batch_size']},"
            f" {r['batches']} batches/epoch, median of {r['epochs']} epoch(s) after 1 warm-up,"
            f" {r['threads']} thread(s)"
        )
    )
    table.add_column("loop")
    table.add_column("epoch ms", justify="right")
    table.add_column("steps/s", justify="right")
    table.add_column("samples/s", justify="right")
    table.add_column("paired bare ms", justify="right")
    table.add_column("Lightning/bare", justify="right")
    table.add_column("last-epoch loss", justify="right")

    def rate(ms: float, n: int) -> str:
        return f"{n / ms * 1e3:.0f}"

    table.add_row(
        "Lightning fit (the project's system, train metrics included)",
        f"{r['lightning_ms']:.1f}",
        rate(r["lightning_ms"], r["batches"]),
        rate(r["lightning_ms"], r["samples"]),
        f"{r['bare_ms']:.1f}",
        f"{r['ratio']:.3f}",
        f"{r['lightning_loss']:.4f}",
    )
    table.add_row(
        "bare PyTorch loop (no metrics)",
        f"{r['bare_ms']:.1f}",
        rate(r["bare_ms"], r["batches"]),
        rate(r["bare_ms"], r["samples"]),
        "",
        "",
        f"{r['bare_loss']:.4f}",
    )
    console.print(table)
    console.print(
        f"ratio Lightning/bare = {r['ratio']:.3f} (median of per-epoch pairs {r['paired_ratio']:.3f}):"
        f" Lightning {r['lightning_ms']:.1f} ms/epoch (epoch start to next start; hook window"
        f" {r['lightning_hook_ms']:.1f} ms), bare loop without metrics {r['bare_ms']:.1f} ms/epoch;"
        f" log_every_n_steps={r['log_every_n_steps']}"
    )
