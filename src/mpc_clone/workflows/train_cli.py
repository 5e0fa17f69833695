"""`mpc-clone fit | validate | test | predict`: LightningCLI with data -> model links and MLflow."""

from __future__ import annotations

from lightning.pytorch.callbacks import RichModelSummary, RichProgressBar
from lightning.pytorch.cli import ArgsType, LightningCLI

from mpc_clone.callbacks import RunCheckpoint
from mpc_clone.datamodules import MPCDataModule
from mpc_clone.lightning_modules import BCPolicy
from mpc_clone.lightning_modules.closed_loop import checkpoint_meta
from mpc_clone.workflows.tracking import MLflowSaveConfigCallback

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


class MpcCLI(LightningCLI):
    """LightningCLI of the project: links, forced checkpointing, the fit's MLflow run reused."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.link_arguments("data.obs_dim", "model.init_args.input_dim", apply_on="instantiate")
        parser.link_arguments("data.act_dim", "model.init_args.output_dim", apply_on="instantiate")
        parser.link_arguments("data.observation", "model.init_args.observation", apply_on="parse")
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")

    def before_instantiate_classes(self) -> None:
        sub = self.subcommand
        if sub is None or sub == "fit":
            cfg = self.config.get(sub, self.config) if sub else self.config
            if sub == "fit" and cfg.get("ckpt_path"):
                checkpoint_meta(cfg["ckpt_path"])  # resuming: fail early on a bad path
            return
        cfg = self.config[sub]
        ckpt_path = cfg.get("ckpt_path")
        if not ckpt_path or ckpt_path in ("best", "last"):
            return
        meta = checkpoint_meta(ckpt_path)
        logger = cfg.get("trainer", {}).get("logger")
        run_id = meta.get("mlflow_run_id")
        if run_id and logger is not None and hasattr(logger, "init_args"):
            # log test/validate metrics into the run of the fit that made this checkpoint
            logger.init_args.run_id = run_id
            if meta.get("mlflow_tracking_uri") and not logger.init_args.get("tracking_uri"):
                logger.init_args.tracking_uri = meta["mlflow_tracking_uri"]

    def _instantiate_trainer(self, config: dict, callbacks: list):
        # the rich bar is a default, not a requirement: --trainer.enable_progress_bar false wins
        if config.get("enable_progress_bar") is False:
            self.trainer_defaults["callbacks"] = [
                c for c in self.trainer_defaults.get("callbacks", []) if not isinstance(c, RichProgressBar)
            ]
        return super()._instantiate_trainer(config, callbacks)


def cli_main(args: ArgsType = None, run: bool = True) -> MpcCLI:
    return MpcCLI(
        BCPolicy,
        MPCDataModule,
        subclass_mode_model=True,
        save_config_callback=MLflowSaveConfigCallback,
        trainer_defaults={"callbacks": [RichProgressBar(), RichModelSummary(max_depth=1)]},
        seed_everything_default=0,
        args=args,
        run=run,
        parser_kwargs={"prog": "mpc-clone"},
    )
