"""Offline regression metrics for cloned policies (torchmetrics).

``make_metrics(act_dim, prefix)`` builds one ``MetricCollection`` per stage. Every entry computes a
scalar, so the collection object can be passed straight to ``LightningModule.log_dict`` (Lightning
then computes and resets it per epoch). Inputs are ``preds, target`` of shape ``[N, act_dim]`` in raw
action units; sequence outputs must be flattened and masked before they get here.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import ExplainedVariance, MeanAbsoluteError, MeanSquaredError, Metric, MetricCollection


class DirectionAccuracy(Metric):
    """Fraction of action components whose predicted sign matches the expert's (paper Eq. 15).

    All elements of ``preds``/``target`` are pooled (all joints together), as in the paper's
    ``1/(3N) sum_i sum_j``.

    Zero handling: an element whose *target* is exactly 0 has no direction and is excluded from
    both numerator and denominator (the paper's formula would count ``sign(0) == sign(0)`` as a
    hit, which rewards predicting exactly 0 and never happens for a regressor). A prediction of
    exactly 0 against a non-zero target counts as wrong. If no element counts (every target is 0,
    or no update), ``compute()`` returns ``zero_division`` (default 0.0, as torchmetrics'
    classification metrics do) instead of NaN.

    Args:
        zero_division: Value returned when no element has a non-zero target.
        kwargs: Forwarded to ``torchmetrics.Metric``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    correct: Tensor
    total: Tensor

    def __init__(self, zero_division: float = 0.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.zero_division = zero_division
        self.add_state("correct", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("total", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, preds: Tensor, target: Tensor) -> None:
        """Accumulate sign agreement of ``preds`` and ``target`` (same shape)."""
        if preds.shape != target.shape:
            raise ValueError(f"preds {tuple(preds.shape)} and target {tuple(target.shape)} differ in shape")
        valid = target != 0
        hits = (torch.sign(preds) == torch.sign(target)) & valid
        self.correct += hits.sum()
        self.total += valid.sum()

    def compute(self) -> Tensor:
        """Return ``correct / total`` or ``zero_division`` if ``total == 0``."""
        if self.total == 0:
            return torch.tensor(self.zero_division, dtype=torch.float32, device=self.total.device)
        return self.correct.float() / self.total.float()


class JointMeanSquaredError(MeanSquaredError):
    """Mean squared error of one action component (column ``joint`` of ``[N, n]`` inputs).

    Args:
        joint: Column index.
        kwargs: Forwarded to ``MeanSquaredError``.
    """

    def __init__(self, joint: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.joint = joint

    def update(self, preds: Tensor, target: Tensor) -> None:
        super().update(preds[..., self.joint], target[..., self.joint])


class JointExplainedVariance(ExplainedVariance):
    """Explained variance of one action component (column ``joint`` of ``[N, n]`` inputs).

    Args:
        joint: Column index.
        kwargs: Forwarded to ``ExplainedVariance``.
    """

    def __init__(self, joint: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.joint = joint

    def update(self, preds: Tensor, target: Tensor) -> None:
        super().update(preds[..., self.joint], target[..., self.joint])


def make_metrics(act_dim: int, prefix: str) -> MetricCollection:
    """Build the offline metric collection for one stage.

    Keys (after ``prefix``, e.g. ``"val/"``): ``mse``, ``rmse``, ``mae``, ``explained_variance``
    (uniform average over joints), ``direction_accuracy``, and per joint ``j``: ``mse_joint{j}``,
    ``ev_joint{j}``. RMSE is the square root of the epoch MSE (not a mean of batch RMSEs).

    Args:
        act_dim: Number of action components (joints).
        prefix: Prepended to every key, e.g. ``"train/"``.

    Returns:
        A ``MetricCollection`` whose entries all compute scalars.
    """
    metrics: dict[str, Metric] = {
        "mse": MeanSquaredError(),
        "rmse": MeanSquaredError(squared=False),
        "mae": MeanAbsoluteError(),
        "explained_variance": ExplainedVariance(multioutput="uniform_average"),
        "direction_accuracy": DirectionAccuracy(),
    }
    for j in range(act_dim):
        metrics[f"mse_joint{j}"] = JointMeanSquaredError(j)
        metrics[f"ev_joint{j}"] = JointExplainedVariance(j)
    # compute_groups=False: groups are detected by equal states after the first update, which could
    # wrongly merge per-joint metrics whose first batches coincide (e.g. identical columns). The
    # metrics are tiny, so sharing state buys nothing.
    return MetricCollection(metrics, prefix=prefix, compute_groups=False)


class EpochAccumulator:
    """One stage's epoch of a LightningModule: the row-weighted loss sum and the rows for its metrics.

    Updating a ``MetricCollection`` of 11 metrics costs about as much as a third of a whole training
    step of MLP_Deep at batch 64 (forward, backward, AdamW: ``mpc-clone benchmark train``), nearly
    all of it per-call overhead. So the step keeps a reference to its (detached) predictions and
    targets, and the collection is updated once per ``chunk_rows`` rows and at the end of the
    epoch, with the rows concatenated. The metrics are sums over rows, so the epoch's values are
    the ones a per-step update gives (to float rounding): every metric of every stage is still
    computed on every valid row of the epoch.

    Args:
        chunk_rows: rows held before the collection is updated (bounds the memory held: about
            ``chunk_rows * 2 * n`` floats).
    """

    def __init__(self, chunk_rows: int = 65536) -> None:
        self.chunk_rows = chunk_rows
        self.reset()

    def reset(self) -> None:
        """Forget the epoch (its loss and the rows not yet given to a collection)."""
        self.loss_sum: Tensor | None = None
        self.rows = 0
        self._pending: list[tuple[Tensor, Tensor]] = []
        self._pending_rows = 0

    def add(self, loss: Tensor, preds: Tensor, targets: Tensor, metrics: MetricCollection) -> None:
        """One step: ``loss`` (a mean over the step's rows) and its ``[K, n]`` predictions/targets."""
        k = preds.shape[0]
        weighted = loss.detach() * k  # weighted by the valid rows: the epoch loss is a per-row mean
        self.loss_sum = weighted if self.loss_sum is None else self.loss_sum + weighted
        self.rows += k
        self._pending.append((preds.detach(), targets.detach()))
        self._pending_rows += k
        if self._pending_rows >= self.chunk_rows:
            self.flush(metrics)

    def flush(self, metrics: MetricCollection) -> None:
        """Give the rows held so far to ``metrics`` (one update call)."""
        if self._pending:
            preds = torch.cat([p for p, _ in self._pending])
            targets = torch.cat([t for _, t in self._pending])
            metrics.update(preds, targets)
        self._pending, self._pending_rows = [], 0

    def loss_mean(self) -> Tensor | None:
        """The epoch's loss, averaged over rows (None before any step)."""
        return None if self.loss_sum is None else self.loss_sum / max(self.rows, 1)
