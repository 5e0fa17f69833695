from .run_checkpoint import CKPT_KEY, RunCheckpoint, run_metadata

__all__ = ["CKPT_KEY", "RunCheckpoint", "run_metadata"]
