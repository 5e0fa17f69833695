"""The paper's reported closed-loop numbers (SPEC section 4), in one place for every table and figure.

1000 episodes, 150 steps; success keyed by tolerance in m as a string, as in the evaluation JSON.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperResult:
    label: str
    success: dict[str, float]
    mean_final_error_m: float
    latency_mean_us: float


EXPERT = PaperResult("paper: MPC expert", {"0.02": 0.903, "0.03": 0.945, "0.05": 0.995}, 0.0208, 3160.0)
MLP_DEEP = PaperResult("paper: MLP_Deep (5 runs)", {"0.02": 0.6416, "0.03": 0.7048, "0.05": 0.8498}, 0.0306, 1100.0)
SKLEARN_MLP = PaperResult("paper: sklearn MLPRegressor", {"0.02": 0.228, "0.03": 0.331, "0.05": 0.574}, 0.091, 180.0)
CLOSED_LOOP = (EXPERT, MLP_DEEP, SKLEARN_MLP)
