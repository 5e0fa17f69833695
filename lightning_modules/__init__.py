"""Lightning wing: behaviour-cloning policies (``LightningModule`` systems), nets and metrics."""

from .policies import BCPolicy, GRUPolicy, MLPPolicy, WindowMLPPolicy

__all__ = ["BCPolicy", "MLPPolicy", "WindowMLPPolicy", "GRUPolicy"]
