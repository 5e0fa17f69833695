"""Start a fit from the weights (and normalisation) of an earlier checkpoint, with a fresh optimiser.

``--ckpt_path`` resumes a run (epochs, optimiser state, schedule); this starts a *new* run from
old weights, as DAgger's warm-started rounds do.
"""

from __future__ import annotations

import lightning.pytorch as L
from lightning.pytorch.callbacks import Callback

from mpc_clone.lightning_modules.checkpoint_io import read_checkpoint


class WarmStart(Callback):
    """Load ``checkpoint``'s state dict into the module at the start of fit.

    The normalisation buffers come with the weights (they were trained together), so statistics
    of the new data do not replace them.

    Args:
        checkpoint: a checkpoint of the same architecture.
    """

    def __init__(self, checkpoint: str) -> None:
        super().__init__()
        self.checkpoint = checkpoint
        read_checkpoint(checkpoint)  # a bad path fails before training starts

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        state = read_checkpoint(self.checkpoint)["state_dict"]
        pl_module.load_state_dict(state)
