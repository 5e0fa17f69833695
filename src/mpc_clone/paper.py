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

# The paper's other closed-loop rows (SPEC section 4): MLP_Deep_Scaled, and the GRUs (about 0 %, 45 cm)
MLP_DEEP_SCALED = PaperResult(
    "paper: MLP_Deep_Scaled", {"0.02": 0.6338, "0.03": 0.7132, "0.05": 0.8718}, 0.0291, 2020.0
)
GRU = PaperResult("paper: GRU variants", {"0.02": 0.0, "0.03": 0.0, "0.05": 0.0}, 0.45, float("nan"))
# MPC expert latency per step: mean 3.16 ms, std 2.66 ms; MLP_Deep 1.10 +- 0.61 ms (paper Fig. 9)
LATENCY_STD_US = {"expert": 2660.0, "mlp_deep": 610.0}


@dataclass(frozen=True)
class PaperOffline:
    """A row of the paper's offline tables: test MSE and MAE (torque units, N*m), their spread
    (95 % CI in Table I, std in Table II), explained variance, direction accuracy, MSE per joint."""

    mse: float
    mae: float | None = None
    mse_spread: float | None = None
    mae_spread: float | None = None
    explained_variance: float | None = None
    direction_accuracy: float | None = None
    mse_per_joint: tuple[float, ...] | None = None


# Table I: scikit-learn regressors, 35,000 rows split 80/20 by row, 5 runs (mean +- 95 % CI)
TABLE_I = {
    "ridge": PaperOffline(8.729, 1.418, 0.098, 0.009, 0.221, 0.681, (4.24, 5.54, 16.41)),
    "random_forest": PaperOffline(0.097, 0.111, 0.003, 0.002, 0.991, 0.999, (0.05, 0.08, 0.16)),
    "mlp_regressor": PaperOffline(0.053, 0.094, 0.013, 0.009, 0.994, 0.938, (0.05, 0.03, 0.07)),
    "gradient_boosting": PaperOffline(1.017, 0.243, 0.059, 0.005, 0.843, 0.996, (2.30, 0.10, 0.65)),
    "knn": PaperOffline(0.237, 0.091, 0.038, 0.002, 0.976, 0.999, (0.20, 0.11, 0.40)),
}
# Table II: the PyTorch MLP and GRU trained with MSE and with MAE (mean +- std over runs)
TABLE_II = {
    ("mlp", "mse"): PaperOffline(0.1460, 0.1474, 0.0522, 0.0126),
    ("mlp", "mae"): PaperOffline(0.2017, 0.0892, 0.0455, 0.0078),
    ("gru", "mse"): PaperOffline(1.1442, 0.2581, 0.1441, 0.0138),
    ("gru", "mae"): PaperOffline(2.1821, 0.3570, 0.1001, 0.0101),
}
# Table III / Fig. 7: test MSE of the configs whose value the paper states (SPEC section 4)
TABLE_III_MSE = {"mlp_deep": 0.064, "gru_deep": 0.48, "gru_shallow": 2.67}
