"""Plain ``nn.Module`` networks used by the policies (no Lightning here)."""

from .gru import GRUNet
from .mlp import MLP

__all__ = ["MLP", "GRUNet"]
