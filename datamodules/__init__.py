from .mpc_datamodule import VIEWS, MPCDataModule, split_episodes, split_sizes

__all__ = ["MPCDataModule", "VIEWS", "split_episodes", "split_sizes"]
