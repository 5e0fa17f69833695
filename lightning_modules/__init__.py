"""Lightning wing: the behaviour-cloning system (``BCPolicy``), its nets and metrics."""

from .components import MLP, GRUNet
from .policies import BCPolicy

__all__ = ["BCPolicy", "MLP", "GRUNet"]
