"""Table I: the scikit-learn regression baselines beside the paper's, offline and in closed loop."""

from __future__ import annotations

from mpc_clone import paper
from mpc_clone.workflows.study.baselines import BASELINES, LABELS
from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import num, pct, rate, table
from mpc_clone.workflows.study.report.stats import metric_stat, summary_of

HEADER = [
    "model",
    "MSE ± 95 % CI",
    "paper",
    "MAE ± 95 % CI",
    "paper",
    "expl. var.",
    "paper",
    "dir. acc.",
    "paper",
    "MSE per joint",
    "paper",
    "success 2 cm %",
    "paper-def. 2 cm %",
    "paper-def. 5 cm %",
    "runs",
]


def _row(label: str, rs: list[Record], p: paper.PaperOffline | None, paper_mse: str) -> list[str]:
    cl = summary_of(rs)
    joints = [metric_stat(rs, f"test/mse_joint{j}").mean for j in range(3)]
    return [
        label,
        metric_stat(rs, "test/mse").fmt("ci"),
        paper_mse,
        metric_stat(rs, "test/mae").fmt("ci"),
        f"{p.mae} ± {p.mae_spread}" if p else "—",
        num(metric_stat(rs, "test/explained_variance").mean),
        num(p.explained_variance) if p else "—",
        num(metric_stat(rs, "test/direction_accuracy").mean),
        num(p.direction_accuracy) if p else "—",
        "[" + ", ".join(num(j, 2) for j in joints) + "]",
        "[" + ", ".join(str(v) for v in p.mse_per_joint) + "]" if p and p.mse_per_joint else "—",
        rate(cl["success0.02"]),
        rate(cl["paper0.02"]),
        rate(cl["paper0.05"]),
        str(len(rs)),
    ]


def markdown(recs: list[Record]) -> str:
    """The baselines of ``recs`` (group ``baseline``) and our Lightning MLP_Deep (Table III's runs)."""
    rows = []
    for name in BASELINES:
        rs = select(recs, "baseline", name)
        if rs:
            p = paper.TABLE_I.get(name)
            rows.append(_row(LABELS[name], rs, p, f"{p.mse} ± {p.mse_spread}" if p else "—"))
    ours = select(recs, "arch", "mlp_deep", "cartesian")
    if ours:
        rows.append(_row("ours: MLP_Deep (Lightning)", ours, None, num(paper.TABLE_III_MSE["mlp_deep"])))
    eps = {int(r.get("data/train_samples", 0)) for r in select(recs, "baseline", "ridge")}
    rbf = {int(r.get("data/train_samples", 0)) for r in select(recs, "baseline", "svr_rbf")}
    sk = paper.SKLEARN_MLP.success
    return "\n".join(
        [
            "## Table I: scikit-learn regression baselines (flat view, split by episode)",
            "",
            f"Training rows per run: {sorted(eps)} (a seeded subset of the training episodes' steps; the paper: 35,000"
            f" rows); the RBF SVR is fitted on at most {sorted(rbf)} rows (its O(n²) kernel: the limit of what it"
            " handles here in the budget); test: every step of the held-out test episodes (10 % of the episodes, the"
            " same for every model). MSE in (N·m)², torque labels of the paper profile. Closed loop: the regressor as"
            " a controller through the same evaluator, on the first episodes of the Fig. 8 targets. Offline metrics:"
            " mean over runs ± the 95 % Student-t half-width; closed-loop rates: pooled over the runs' episodes, in"
            " brackets the 95 % Wilson interval (the per-run ranges are in Fig. 8).",
            "",
            table(HEADER, rows),
            "",
            f"The paper's closed loop for its MLPRegressor: {pct(sk['0.02'])} / {pct(sk['0.03'])} / {pct(sk['0.05'])}"
            " % at 2 / 3 / 5 cm. Gradient boosting is scikit-learn's HistGradientBoostingRegressor (one per joint):"
            " the same family as the paper's GradientBoostingRegressor, many times faster on 35k rows.",
            "",
            "Why the numbers differ: the paper split rows inside episodes (SPEC 5.12), so its test rows were"
            " neighbours of training rows (an easy interpolation that favours KNN and forests); here whole episodes"
            " are held out. Its labels were unclipped MPC outputs far beyond the actuators (5.5), and its per-joint"
            " spread follows from that; our paper-profile labels keep the paper's |u| ≤ 50 constraint set too, so"
            " the scales are comparable, but the episodes are shorter (our expert reaches 2 cm faster, 5.6), which"
            " changes the share of large transients.",
        ]
    )
