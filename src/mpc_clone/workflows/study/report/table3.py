"""Table III / Fig. 7: the 12 configs offline and in closed loop, the recipe comparison and the
observation modes."""

from __future__ import annotations

from typing import Any

from mpc_clone import paper
from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.plan import OBS_SWEEP
from mpc_clone.workflows.study.report.fmt import NAMES, num, rate, ratio_note, run_range, table
from mpc_clone.workflows.study.report.stats import metric_stat, summary_of
from mpc_clone.workflows.study.settings import ARCHITECTURES, HEADLINE, Budget

HEADER = [
    "config",
    "test MSE (N·m)²",
    "paper",
    "ours/paper",
    "success 2 cm % (final)",
    "first passage 2 cm %",
    "paper-def. 5 cm %",
    "success 2 cm %, per run",
    "mean final error cm",
    "runs",
]
RECIPE_HEADER = [
    "recipe",
    "epochs",
    "test MSE",
    "success 2 cm %",
    "first passage 2 cm %",
    "paper-def. 5 cm %",
    "success 2 cm %, per run",
    "mean final error cm",
    "trial s (fit + test + closed loop)",
    "runs",
]
OBS_HEADER = [
    "config",
    "observation",
    "test MSE",
    "success 1 cm %",
    "success 2 cm %",
    "first passage 2 cm %",
    "mean final error cm",
    "runs",
]


def _configs(recs: list[Record]) -> list[str]:
    return [m for m in ARCHITECTURES if select(recs, "arch", m, "cartesian")]


def fig7(recs: list[Record]) -> dict[str, Any]:
    """Fig. 7's bars: test MSE mean and std per config, the paper's value where it states one."""
    labels, means, errs, marks = [], [], [], {}
    for i, model in enumerate(_configs(recs)):
        mse = metric_stat(select(recs, "arch", model, "cartesian"), "test/mse")
        labels.append(NAMES[model])
        means.append(mse.mean)
        errs.append(mse.std)
        if model in paper.TABLE_III_MSE:
            marks[i] = paper.TABLE_III_MSE[model]
    return {"labels": labels, "means": means, "errs": errs, "paper": marks}


def _main_rows(recs: list[Record]) -> list[list[str]]:
    rows = []
    for model in _configs(recs):
        rs = select(recs, "arch", model, "cartesian")
        mse = metric_stat(rs, "test/mse")
        cl = summary_of(rs)
        p = paper.TABLE_III_MSE.get(model)
        rows.append(
            [
                NAMES[model],
                mse.fmt("std"),
                num(p) if p else "—",
                ratio_note(mse.mean, p) if p else "",
                rate(cl["success0.02"]),
                rate(cl["first0.02"]),
                rate(cl["paper0.05"]),
                run_range(cl["success0.02"]),
                num(100 * cl["final"].mean, 3),
                str(len(rs)),
            ]
        )
    return rows


def _recipe(recs: list[Record], b: Budget) -> list[str]:
    rec = select(recs, "recipe", "mlp_deep")
    if not rec:
        return []
    ours = [r for r in select(recs, "arch", "mlp_deep", "cartesian") if r.seed < max(1, len(rec))]
    rows = []
    for label, rs, epochs in (("study recipe", ours, b.epochs), ("paper recipe", rec, b.paper_epochs)):
        cl = summary_of(rs)
        rows.append(
            [
                label,
                str(epochs),
                metric_stat(rs, "test/mse").fmt("std"),
                rate(cl["success0.02"]),
                rate(cl["first0.02"]),
                rate(cl["paper0.05"]),
                run_range(cl["success0.02"]),
                num(100 * cl["final"].mean, 3),
                num(metric_stat(rs, "trial_seconds").mean, 3),
                str(len(rs)),
            ]
        )
    return [
        "",
        "### The recipe, measured on MLP_Deep (same seeds, same data)",
        "",
        table(RECIPE_HEADER, rows),
        "",
        "The study recipe is what lets 12 configs × the runs fit the time budget on 2 cores; the table shows what it"
        " costs in offline and closed-loop terms on the paper's headline config.",
    ]


def _observations(recs: list[Record], b: Budget) -> list[str]:
    rows = []
    for model in ("mlp_deep", "gru_deep"):
        for obs in ("cartesian", *OBS_SWEEP):
            if obs == "cartesian":  # the sweep's cartesian row: Table III's first runs
                rs = [r for r in select(recs, "arch", model, obs) if r.seed < b.obs_runs]
            else:
                rs = select(recs, "obs", model, obs)
            if not rs:
                continue
            cl = summary_of(rs)
            rows.append(
                [
                    NAMES[model],
                    obs,
                    metric_stat(rs, "test/mse").fmt("std"),
                    rate(cl["success0.01"]),
                    rate(cl["success0.02"]),
                    rate(cl["first0.02"]),
                    num(100 * cl["final"].mean, 3),
                    str(len(rs)),
                ]
            )
    if not rows:
        return []
    return [
        "",
        "### Observation modes (MLP_Deep and GRU_Deep, offline and in closed loop)",
        "",
        table(OBS_HEADER, rows),
        "",
        "The goal part of the input decides the closed-loop precision far more than the architecture: a joint-space"
        " goal (`q_des` from the IK, once per target) gives the network the error the MPC acts on.",
    ]


def markdown(recs: list[Record], b: Budget) -> str:
    text = [
        "## Table III / Fig. 7: the 12 configs (test MSE, mean ± std over runs) and their closed loop",
        "",
        f"Paper setting: paper-profile data, Cartesian input `[q, q̇, p_des]`, the paper's noise (0.01 / 0.005) and"
        f" best-validation-loss checkpoint; **study recipe**: {b.epochs} epochs at batch {b.batch_size} for the"
        f" flat/window views, {b.gru_epochs} epochs of 16-episode batches for the GRUs, cosine decay to the end,"
        f" instead of the paper's 50 epochs at batch 64 (measured comparison below). Closed loop on the paper protocol"
        f" (q = 0 start, 150 steps); headline configs ({', '.join(NAMES[h] for h in HEADLINE)}) on {b.eval_big}"
        f" targets, the others on the first {b.eval_small} of the same targets. Rates pooled over the runs' episodes"
        " with the 95 % Wilson interval in brackets, the lowest–highest run apart.",
        "",
        table(HEADER, _main_rows(recs)),
        "",
        "![Fig. 7](figures/fig7_architectures.png)",
    ]
    return "\n".join(text + _recipe(recs, b) + _observations(recs, b))
