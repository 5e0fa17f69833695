from .closed_loop_eval import ClosedLoopEvalCallback, eval_metrics
from .progress import MpcProgressBar
from .run_checkpoint import RunCheckpoint, run_metadata
from .tracking import MLflowSaveConfigCallback, MpcMLFlowLogger
from .warm_start import WarmStart

__all__ = [
    "ClosedLoopEvalCallback",
    "MLflowSaveConfigCallback",
    "MpcMLFlowLogger",
    "MpcProgressBar",
    "RunCheckpoint",
    "WarmStart",
    "eval_metrics",
    "run_metadata",
]
