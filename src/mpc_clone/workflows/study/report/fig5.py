"""Fig. 5: test MSE against training samples (our MLP and the scikit-learn models)."""

from __future__ import annotations

from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import num, table
from mpc_clone.workflows.study.report.stats import stat

MODELS = (
    ("mlp_deep", "our MLP_Deep (Lightning)"),
    ("mlp_regressor", "MLPRegressor"),
    ("svr_linear", "SVR (linear)"),
    ("svr_rbf", "SVR (RBF)"),
)


def curves(recs: list[Record]) -> dict[str, tuple[list[int], list[float], list[float]]]:
    """``{label: (training samples, test MSE mean, std)}`` over the runs of each size (group ``scale``)."""
    out = {}
    for model, label in MODELS:
        by: dict[int, list[float]] = {}
        for r in select(recs, "scale", model):
            by.setdefault(int(r.get("data/train_samples", 0)), []).append(r.get("test/mse"))
        if by:
            xs = sorted(by)
            out[label] = (xs, [stat(by[x]).mean for x in xs], [stat(by[x]).std for x in xs])
    return out


def markdown(recs: list[Record]) -> str:
    found = curves(recs)
    if not found:
        return ""
    rows = [
        [name, ", ".join(f"{x}: {num(m)}" for x, m in zip(xs, ms, strict=True))] for name, (xs, ms, _) in found.items()
    ]
    return "\n".join(
        [
            "## Fig. 5: test MSE against training samples",
            "",
            "Our MLP takes whole training episodes up to the sample count (`--data.max_samples`); the scikit-learn"
            " models a seeded row subset of the training episodes; the RBF SVR only up to its row limit. Test set:"
            " the held-out episodes.",
            "",
            table(["model", "training samples: test MSE (mean over runs)"], rows),
            "",
            "![Fig. 5](figures/fig5_scale.png)",
            "",
            "The paper saw a plateau after about 30,000 samples for its scikit-learn models; the curves above say"
            " whether that holds when the test episodes are truly unseen.",
        ]
    )
