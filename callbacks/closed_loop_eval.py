"""Closed-loop MuJoCo evaluation of the policy being trained, through the shared core evaluator.

At the end of ``fit`` the best checkpoint is evaluated on seeded episodes of the data's robot and
plant, next to the expert on the same episodes (cached; ``evaluate_with_expert``), and the run gets
``eval/success@<eps>``, ``eval/paper_success@<eps>`` (the paper's definition), errors, the cost
ratio, latencies, the per-episode JSON and four figures.

With ``every_n_epochs`` a smaller evaluation also runs during training, on the *validation seed*
(never the final one, so that selection does not see the reported episodes), logged as
``val/success@<eps>`` and ``val/mean_final_error_m`` from ``on_validation_epoch_end``:
``--checkpoint.monitor val/success@0.01 --checkpoint.mode max`` selects the checkpoint by closed
loop. Between evaluations the last values are carried in the callback metrics (not logged again),
so a checkpoint monitor sees a value every epoch and saves only when an evaluation improved.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import replace
from functools import partial
from typing import Any

import lightning.pytorch as L
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_info

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import (
    TOLERANCES,
    VALIDATION_SEED,
    EvalConfig,
    EvalResult,
    evaluate,
    evaluate_with_expert,
)
from mpc_clone.core.evaluation.cache import ExpertAhead
from mpc_clone.core.evaluation.config import eval_config_from_header
from mpc_clone.core.robot import Robot
from mpc_clone.lightning_modules.module_policy import ModulePolicy, load_checkpoint_policy

PERIODIC_PREFIX = "val/"


def eval_metrics(summary: dict[str, Any], prefix: str = "eval/") -> dict[str, float]:
    """Flat scalar metrics of an evaluation summary (``eval/success@0.02``, ``eval/paper_success@0.02``, ...)."""
    out = {f"{prefix}success@{k}": v for k, v in summary["success_rate"].items()}
    out.update({f"{prefix}success_lower95@{k}": v for k, v in (summary.get("success_lower95") or {}).items()})
    out.update({f"{prefix}first_passage@{k}": v for k, v in summary["first_passage_rate"].items()})
    # the paper's definition (SPEC section 5.9); MLflow stores it as eval/paper_success0.02 (no "@")
    out.update({f"{prefix}paper_success@{k}": v for k, v in (summary.get("paper_success_rate") or {}).items()})
    ratio = summary.get("cost_ratio")
    if ratio:
        out[f"{prefix}cost_ratio_median"] = ratio["median"]
        out[f"{prefix}cost_ratio_p95"] = ratio["p95"]
    out[f"{prefix}mean_final_error_m"] = summary["mean_final_error_m"]
    out[f"{prefix}mean_tracking_error_m"] = summary["mean_tracking_error_m"]
    out[f"{prefix}failed_episodes"] = float(summary["failed_episodes"])
    out[f"{prefix}episodes"] = float(summary["episodes"])  # what the rates are counted on
    out.update(tracking_metrics(summary, prefix))
    for k, v in (summary.get("latency_us") or {}).items():
        out[f"{prefix}latency_us_{k}"] = v
    return {k: float(v) for k, v in out.items() if v is not None}


def tracking_metrics(summary: dict[str, Any], prefix: str = "eval/") -> dict[str, float]:
    """A moving task's tracking metrics (the summary's ``tracking`` block; none for reach):
    ``eval/tracking_rmse_m`` (mean over episodes), ``eval/tracking_max_error_m`` (mean) and
    ``..._worst``, ``eval/time_within@<eps>``, ``eval/torque_limit_steps``, ``eval/transient_steps``
    and, for jump/waypoints, ``eval/settle@<eps>`` (fraction of held segments settled) and
    ``eval/segments`` (the held segments they are counted on)."""
    track = summary.get("tracking")
    if not track:
        return {}
    out = {
        f"{prefix}tracking_rmse_m": track["rmse_m"]["mean"],
        f"{prefix}tracking_rmse_p95_m": track["rmse_m"]["p95"],
        f"{prefix}tracking_max_error_m": track["max_error_m"]["mean"],
        f"{prefix}tracking_max_error_worst_m": track["max_error_m"]["max"],
        f"{prefix}torque_limit_steps": track["torque_limit_steps"],
    }
    if isinstance(track["transient_steps"], int):
        out[f"{prefix}transient_steps"] = track["transient_steps"]
    out.update({f"{prefix}time_within@{k}": v for k, v in track["time_within"].items()})
    out.update({f"{prefix}settle@{k}": v for k, v in (track.get("settle_rate") or {}).items()})
    if "segments" in track:  # what the settle rates are counted on
        out[f"{prefix}segments"] = track["segments"]
    return {k: v for k, v in out.items() if v is not None}


class ClosedLoopEvalCallback(Callback):
    """Evaluate the policy in closed loop at the end of fit (and every ``every_n_epochs``).

    Args:
        episodes: episodes of the final evaluation.
        steps: control steps per episode.
        seed: seed of the final evaluation (targets and starts; the same for the expert).
        protocol: ``paper`` (q = 0 start) or ``random-start``.
        tolerances: success tolerances in m.
        every_n_epochs: also evaluate every this many epochs (``None``: only at the end).
        periodic_episodes: episodes of each periodic evaluation.
        validation_seed: seed of the periodic evaluations (model selection); must differ from
            ``seed``.
        workers: evaluation worker processes.
        latency_decisions: batch-1 decisions timed at the end of fit (0 to skip).
        figures: log the figures to the run.
        render: episodes to render into a GIF artifact when an off-screen backend exists.
        expert_ahead: compute the final evaluation's expert (the same episodes, cached) in one
            background process while the model trains, so that the end of fit does not wait for
            it: one more CPU during training (the demo's default; off where trials share CPUs).
    """

    def __init__(
        self,
        episodes: int = 200,
        steps: int = 150,
        seed: int = 0,
        protocol: str = "paper",
        tolerances: list[float] = list(TOLERANCES),  # noqa: B006 (copied)
        every_n_epochs: int | None = None,
        periodic_episodes: int = 50,
        validation_seed: int = VALIDATION_SEED,
        workers: int = 2,
        latency_decisions: int = 2000,
        figures: bool = True,
        render: int = 0,
        expert_ahead: bool = False,
    ) -> None:
        super().__init__()
        if every_n_epochs and validation_seed == seed:
            raise InputError(
                f"validation_seed ({validation_seed}) equals the final evaluation's seed: model selection would see"
                " the reported episodes; choose another validation_seed"
            )
        self.episodes, self.steps, self.seed, self.protocol = episodes, steps, seed, protocol
        self.validation_seed = validation_seed
        self.tolerances = [float(t) for t in tolerances]
        self.every_n_epochs, self.periodic_episodes = every_n_epochs, periodic_episodes
        self.workers, self.latency_decisions = workers, latency_decisions
        self.figures, self.render = figures, render
        self.expert_ahead = expert_ahead
        self._ahead: ExpertAhead | None = None  # the final evaluation's expert, computed while it trains
        self.result: EvalResult | None = None
        self.expert: dict[str, Any] | None = None
        self._last: dict[str, float] | None = None  # the latest periodic evaluation

    # ------------------------------------------------------------------ helpers
    def _robot_and_config(self, trainer: L.Trainer, episodes: int, seed: int) -> tuple[Robot, EvalConfig]:
        header = getattr(trainer.datamodule, "header", None)
        if not header:
            raise RuntimeError("ClosedLoopEvalCallback needs an MPCDataModule (robot and plant come from the data)")
        return eval_config_from_header(
            header, episodes=episodes, steps=self.steps, seed=seed, protocol=self.protocol,
            tolerances=self.tolerances, workers=self.workers, record_qpos=self.render,
        )  # fmt: skip

    def _periodic_keys(self) -> list[str]:
        return [f"{PERIODIC_PREFIX}success@{t}" for t in self.tolerances] + [f"{PERIODIC_PREFIX}mean_final_error_m"]

    # ------------------------------------------------------------------ periodic
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """A checkpoint monitor on the periodic evaluation needs one."""
        for cb in trainer.checkpoint_callbacks:
            monitor = str(getattr(cb, "monitor", None) or "")
            if monitor in self._periodic_keys() and not self.every_n_epochs:
                raise InputError(
                    f"the checkpoint monitors {monitor!r} but ClosedLoopEvalCallback.every_n_epochs is not set:"
                    " set --trainer.callbacks.every_n_epochs (or monitor val/loss)"
                )
            if monitor.startswith("eval/"):
                raise InputError(
                    f"the checkpoint monitors {monitor!r}, a metric of the final evaluation (report seed): select on"
                    f" the periodic evaluation's {PERIODIC_PREFIX}success@... (validation seed) instead"
                )

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self.every_n_epochs or trainer.sanity_checking or trainer.fast_dev_run:
            return
        fresh = (trainer.current_epoch + 1) % self.every_n_epochs == 0
        if fresh:
            value = None
            if trainer.is_global_zero:
                robot, cfg = self._robot_and_config(trainer, self.periodic_episodes, self.validation_seed)
                cfg = replace(cfg, workers=1, record_qpos=0)  # the module in memory: in this process
                was_training, device = pl_module.training, pl_module.device
                try:
                    policy = ModulePolicy(pl_module, name=getattr(pl_module, "arch", type(pl_module).__name__))
                    res = evaluate(robot, lambda _r: policy, cfg, name=policy.name, latency_decisions=0)
                finally:  # ModulePolicy moved it to the CPU in eval mode: put it back for training
                    pl_module.to(device)
                    pl_module.train(was_training)
                value = {
                    k: v for k, v in eval_metrics(res.summary, PERIODIC_PREFIX).items() if k in self._periodic_keys()
                }
            self._last = trainer.strategy.broadcast(value)
        if self._last is None:  # before the first evaluation: the worst values, never sent to the logger
            last = {k: (math.inf if k.endswith("_m") else -math.inf) for k in self._periodic_keys()}
        else:
            last = self._last
        for key, v in last.items():  # for checkpoint monitors and the progress bar, every epoch
            pl_module.log(key, v, on_epoch=True, sync_dist=False, logger=False)
        if fresh and trainer.logger is not None and trainer.is_global_zero:  # the logger: evaluations only
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*special characters in metric name.*")
                trainer.logger.log_metrics(dict(last), step=trainer.global_step)

    # ------------------------------------------------------------------ end of fit
    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """With ``expert_ahead``: the final evaluation's expert starts now, in a background process
        (its cache file is what :func:`evaluate_with_expert` reads at the end of fit)."""
        if not (self.expert_ahead and trainer.is_global_zero) or trainer.fast_dev_run:
            return
        robot, cfg = self._robot_and_config(trainer, self.episodes, self.seed)
        self._ahead = ExpertAhead(robot, cfg, self.latency_decisions)

    def _join_ahead(self) -> None:
        """End the background process (done by now, or not needed: its file is read under a lock)."""
        if self._ahead is not None:
            self._ahead.close()
            self._ahead = None

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        self._join_ahead()

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        if trainer.fast_dev_run:
            rank_zero_info("ClosedLoopEvalCallback: fast_dev_run, no closed-loop evaluation")
            return
        best = getattr(trainer.checkpoint_callback, "best_model_path", "") if trainer.checkpoint_callback else ""
        was_training, device = pl_module.training, pl_module.device
        robot, cfg = self._robot_and_config(trainer, self.episodes, self.seed)
        name = getattr(pl_module, "arch", type(pl_module).__name__)
        if best:  # workers load the best checkpoint themselves
            factory = partial(load_checkpoint_policy, best, name=name)
        else:  # no checkpoint: the module in memory, in this process
            cfg = replace(cfg, workers=1)
            policy = ModulePolicy(pl_module, name=name)
            factory = lambda _r: policy  # noqa: E731
        try:  # the expert's part waits on the cache lock of the one computed ahead, if any
            self.result, self.expert = evaluate_with_expert(robot, factory, cfg, name, self.latency_decisions)
        finally:
            self._join_ahead()
            pl_module.to(device)
            pl_module.train(was_training)
        summary = self.result.summary
        metrics = eval_metrics(summary)
        metrics.update({f"expert/success@{k}": v for k, v in self.expert["success_rate"].items()})
        rank_zero_info(
            "closed-loop: "
            + ", ".join(f"success@{k} {100 * v:.1f}%" for k, v in summary["success_rate"].items())
            + f", mean final error {100 * summary['mean_final_error_m']:.2f} cm"
        )
        logger = trainer.logger
        if logger is None:
            return
        with warnings.catch_warnings():
            # MLflow forbids "@" in metric names; Lightning stores eval/success@0.02 as
            # eval/success0.02 (documented in the README) and warns on every call
            warnings.filterwarnings("ignore", message=".*special characters in metric name.*")
            logger.log_metrics(metrics, step=trainer.global_step)
        if isinstance(logger, MLFlowLogger):
            self._log_artifacts(logger, robot)

    def _log_artifacts(self, logger: MLFlowLogger, robot: Robot) -> None:
        assert self.result is not None and self.expert is not None
        client, run_id = logger.experiment, logger.run_id
        client.log_text(run_id, self.result.to_json(), "eval/policy.json")
        expert_summary = {k: v for k, v in self.expert.items() if k != "per_episode"}
        client.log_text(run_id, json.dumps(expert_summary, indent=2), "eval/expert.json")
        if self.figures:
            from mpc_clone.callbacks.eval_figures import evaluation_figures

            for name, fig in evaluation_figures(self.result, self.expert).items():
                client.log_figure(run_id, fig, f"eval/{name}")
        if self.render:
            self._log_render(client, run_id, robot)

    def _log_render(self, client, run_id: str, robot: Robot) -> None:
        import tempfile
        from pathlib import Path

        from mpc_clone.core.render import render_episodes

        assert self.result is not None
        import numpy as np

        episodes = [(np.array(e.qpos), np.array(e.target)) for e in self.result.episodes if e.qpos]
        with tempfile.TemporaryDirectory() as tmp:
            path = render_episodes(robot, episodes[: self.render], Path(tmp) / "episodes.gif")
            if path is not None:
                client.log_artifact(run_id, str(path), "eval")
