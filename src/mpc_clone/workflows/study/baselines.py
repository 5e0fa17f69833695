"""Table I: scikit-learn regressors on the flat view, and their policy wrapper for the evaluator.

The split is by episode (:meth:`MPCDataModule.split_tensors`): the training rows are a seeded
subset of the training episodes' steps, the test rows every step of the test episodes, so no test
episode is ever seen in training (the original split rows inside episodes, SPEC section 5.12).

Models (the paper's, with stated deviations):

* ``ridge``: ``Ridge`` (the paper's linear regression);
* ``random_forest``: ``RandomForestRegressor`` (100 trees, one core);
* ``gradient_boosting``: ``HistGradientBoostingRegressor`` per joint (``MultiOutputRegressor``):
  histogram boosting, the same family as the paper's ``GradientBoostingRegressor``, much faster;
* ``knn``: ``KNeighborsRegressor`` (5 neighbours) on standardised inputs;
* ``mlp_regressor``: ``MLPRegressor`` (100 hidden units, adam, early stopping);
* ``svr_linear``: ``LinearSVR`` per joint on standardised inputs;
* ``svr_rbf``: ``SVR(kernel="rbf")`` per joint on standardised inputs, fitted on at most
  ``svr_rbf_rows`` rows (its kernel matrix is O(n^2): the limit is stated in the report).
"""

from __future__ import annotations

from typing import Any

import numpy as np

BASELINES = ("ridge", "random_forest", "gradient_boosting", "knn", "mlp_regressor", "svr_linear", "svr_rbf")
LABELS = {
    "ridge": "Ridge",
    "random_forest": "Random Forest",
    "gradient_boosting": "Gradient Boosting (hist)",
    "knn": "KNN Regressor",
    "mlp_regressor": "MLP Regressor",
    "svr_linear": "SVR (linear)",
    "svr_rbf": "SVR (RBF)",
}


def make_model(name: str, seed: int):
    """The regressor ``name`` with its random state."""
    from sklearn.ensemble import HistGradientBoostingRegressor, RandomForestRegressor
    from sklearn.linear_model import Ridge
    from sklearn.multioutput import MultiOutputRegressor
    from sklearn.neighbors import KNeighborsRegressor
    from sklearn.neural_network import MLPRegressor
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVR, LinearSVR

    if name == "ridge":
        return Ridge(alpha=1.0)
    if name == "random_forest":
        return RandomForestRegressor(n_estimators=100, n_jobs=1, random_state=seed)
    if name == "gradient_boosting":
        return MultiOutputRegressor(HistGradientBoostingRegressor(max_iter=200, random_state=seed))
    if name == "knn":
        return make_pipeline(StandardScaler(), KNeighborsRegressor(n_neighbors=5))
    if name == "mlp_regressor":
        return MLPRegressor(hidden_layer_sizes=(100,), max_iter=200, early_stopping=True, random_state=seed)
    if name == "svr_linear":
        return make_pipeline(StandardScaler(), MultiOutputRegressor(LinearSVR(max_iter=5000, random_state=seed)))
    if name == "svr_rbf":
        return make_pipeline(StandardScaler(), MultiOutputRegressor(SVR(kernel="rbf", C=10.0)))
    raise ValueError(f"unknown baseline {name!r} (known: {BASELINES})")


def flat_split(path: str | list[str], observation: str = "cartesian") -> tuple[dict, dict, Any]:
    """Train and test tensors (flat view, no noise) as NumPy, split by episode, and the DataModule."""
    from mpc_clone.datamodules import MPCDataModule

    dm = MPCDataModule(path, view="flat", observation=observation, state_noise_std=0.0, action_noise_std=0.0)
    train = {k: v.numpy() for k, v in dm.split_tensors("train").items()}
    test = {k: v.numpy() for k, v in dm.split_tensors("test").items()}
    return train, test, dm


def subsample(train: dict, rows: int, seed: int) -> dict:
    """A seeded subset of ``rows`` training rows (all of them when there are fewer)."""
    n = len(train["obs"])
    if rows <= 0 or rows >= n:
        return train
    idx = np.sort(np.random.default_rng(seed).choice(n, rows, replace=False))
    return {k: v[idx] for k, v in train.items()}


def offline_metrics(pred: np.ndarray, target: np.ndarray, prefix: str = "test/") -> dict[str, float]:
    """The project's metric collection (MSE, RMSE, MAE, explained variance, direction accuracy,
    per-joint MSE and EV), the same numbers a Lightning ``test`` logs."""
    import torch

    from mpc_clone.lightning_modules.metrics import make_metrics

    metrics = make_metrics(target.shape[1], prefix)
    pred, target = (torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in (pred, target))
    metrics.update(pred, target)
    return {k: float(v) for k, v in metrics.compute().items()}


class SklearnPolicy:
    """A fitted regressor as a policy of the evaluator (``observation``, ``window``, ``input_dim``,
    ``name``, ``__call__(obs [B, d]) -> actions [B, n]``); picklable, so ``workers > 1`` works.

    Args:
        model: a fitted scikit-learn regressor on the ``observation`` layout.
        observation: the observation mode it was fitted on.
        input_dim: its input width.
        name: name in evaluation summaries.
        action_bounds: ``(low, high)`` clamp of the output (the training labels' range), or None.
    """

    window = 1

    def __init__(self, model: Any, observation: str, input_dim: int, name: str, action_bounds=None):
        self.model, self.observation, self.input_dim, self.name = model, observation, int(input_dim), name
        self.action_bounds = action_bounds

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.nan_to_num(np.asarray(obs, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        y = np.asarray(self.model.predict(x), dtype=np.float64).reshape(len(x), -1)
        if self.action_bounds is not None:
            y = np.clip(y, self.action_bounds[0], self.action_bounds[1])
        bad = ~np.all(np.isfinite(np.asarray(obs, dtype=np.float64)), axis=1)
        y[bad] = np.nan  # a failed episode's state stays failed
        return y


def policy_factory(policy: SklearnPolicy, robot=None) -> SklearnPolicy:
    """Module-level factory (``functools.partial(policy_factory, policy)`` pickles)."""
    return policy
