from .mpc_datamodule import VIEWS, MPCDataModule, split_episodes

__all__ = ["MPCDataModule", "VIEWS", "split_episodes"]
