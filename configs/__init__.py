"""The LightningCLI configs, shipped as package data (``mpc_clone.configs``); see ``base.yaml``."""
