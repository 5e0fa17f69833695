"""`mpc-clone fit | validate | test | predict`: LightningCLI with data -> model links and MLflow.

Configs compose left to right (``--config a.yaml --config b.yaml``: b overrides a), and the
packaged ``configs/base.yaml`` (trainer, logger, closed-loop callback, data, optimiser) is always
loaded first, as the parser's default config: ``--config configs/mlp_deep.yaml`` alone is
``--config configs/base.yaml --config configs/mlp_deep.yaml``.
"""

from __future__ import annotations

from importlib.resources import files

from lightning.pytorch.callbacks import RichModelSummary, RichProgressBar
from lightning.pytorch.cli import ArgsType, LightningCLI

from mpc_clone.callbacks import MLflowSaveConfigCallback, RunCheckpoint
from mpc_clone.datamodules import MPCDataModule
from mpc_clone.lightning_modules import BCPolicy
from mpc_clone.lightning_modules.closed_loop import checkpoint_meta

SUBCOMMANDS = ("fit", "validate", "test", "predict")


def config_path(name: str) -> str:
    """A config shipped with the package (``configs/<name>.yaml`` of the checkout, package data
    ``mpc_clone.configs`` of an installed wheel)."""
    path = files("mpc_clone.configs") / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no packaged config {name!r} ({path})")
    return str(path)


class MpcCLI(LightningCLI):
    """LightningCLI of the project: links, forced checkpointing, the fit's MLflow run reused."""

    def add_arguments_to_parser(self, parser) -> None:
        net = "model.init_args.net.init_args"
        parser.link_arguments("data.obs_dim", f"{net}.input_dim", apply_on="instantiate")
        parser.link_arguments("data.act_dim", f"{net}.output_dim", apply_on="instantiate")
        parser.link_arguments("data.window", "model.init_args.input_window", apply_on="instantiate")
        parser.link_arguments("data.observation", "model.init_args.observation", apply_on="parse")
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")

    def before_instantiate_classes(self) -> None:
        sub = self.subcommand
        cfg = self.config.get(sub, self.config) if sub else self.config
        if cfg.get("trainer", {}).get("enable_progress_bar") is False:
            # the rich bar is a default, not a requirement: --trainer.enable_progress_bar false wins
            self.trainer_defaults["callbacks"] = [
                c for c in self.trainer_defaults.get("callbacks", []) if not isinstance(c, RichProgressBar)
            ]
        ckpt_path = cfg.get("ckpt_path")
        if sub is None or not ckpt_path or ckpt_path in ("best", "last"):
            return
        meta = checkpoint_meta(ckpt_path)  # a bad path fails here, before a Trainer or a run exists
        logger = cfg.get("trainer", {}).get("logger")
        run_id = meta.get("mlflow_run_id")
        if sub != "fit" and run_id and logger is not None and hasattr(logger, "init_args"):
            # log test/validate metrics into the run of the fit that made this checkpoint
            logger.init_args.run_id = run_id
            if meta.get("mlflow_tracking_uri") and not logger.init_args.get("tracking_uri"):
                logger.init_args.tracking_uri = meta["mlflow_tracking_uri"]


def cli_main(args: ArgsType = None, run: bool = True) -> MpcCLI:
    """Build (and by default run) the CLI; ``args`` as a list for Python callers and tests."""
    base = {"default_config_files": [config_path("base")]}
    # run=False has no subcommand: the main parser then holds the trainer/model/data arguments
    parser_kwargs = {"prog": "mpc-clone", **(base if not run else {sub: dict(base) for sub in SUBCOMMANDS})}
    return MpcCLI(
        BCPolicy,
        MPCDataModule,
        subclass_mode_model=True,
        auto_configure_optimizers=False,  # the optimiser and scheduler are the model's own arguments
        save_config_callback=MLflowSaveConfigCallback,
        trainer_defaults={"callbacks": [RichProgressBar(), RichModelSummary(max_depth=1)]},
        seed_everything_default=0,
        args=args,
        run=run,
        parser_kwargs=parser_kwargs,
    )
