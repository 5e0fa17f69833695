from .closed_loop_eval import ClosedLoopEvalCallback, eval_metrics
from .run_checkpoint import RunCheckpoint, run_metadata

__all__ = ["ClosedLoopEvalCallback", "RunCheckpoint", "eval_metrics", "run_metadata"]
