"""Lightning wing: the behaviour-cloning system (``BCPolicy``), its nets and metrics."""

from .components import MLP, GRUNet
from .policies import BCPolicy
from .schedules import CosineToEnd

__all__ = ["BCPolicy", "MLP", "GRUNet", "CosineToEnd"]
