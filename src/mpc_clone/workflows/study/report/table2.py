"""Table II: MSE vs MAE loss on MLP_Deep and GRU_Deep, offline and in closed loop."""

from __future__ import annotations

from mpc_clone import paper
from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import rate, run_range, table
from mpc_clone.workflows.study.report.stats import metric_stat, summary_of

HEADER = ["config", "test MSE", "paper", "test MAE", "paper", "success 2 cm %", "paper-def. 2 cm %"]
HEADER += ["paper-def. 5 cm %", "success 2 cm %, per run", "runs"]


def markdown(recs: list[Record]) -> str:
    """The MSE rows are Table III's runs (``arch``), the MAE rows the ``loss`` group's."""
    rows = []
    for net, model in (("mlp", "mlp_deep"), ("gru", "gru_deep")):
        for loss in ("mse", "mae"):
            rs = select(recs, "arch", model, "cartesian") if loss == "mse" else select(recs, "loss", model)
            p = paper.TABLE_II[(net, loss)]
            cl = summary_of(rs)
            rows.append(
                [
                    f"{net.upper()}_{loss}",
                    metric_stat(rs, "test/mse").fmt("std"),
                    f"{p.mse} ± {p.mse_spread}",
                    metric_stat(rs, "test/mae").fmt("std"),
                    f"{p.mae} ± {p.mae_spread}",
                    rate(cl["success0.02"]),
                    rate(cl["paper0.02"]),
                    rate(cl["paper0.05"]),
                    run_range(cl["success0.02"]),
                    str(len(rs)),
                ]
            )
    return "\n".join(
        [
            "## Table II: MSE vs MAE loss (MLP_Deep and GRU_Deep; MSE and MAE: mean ± std over runs)",
            "",
            "Closed loop as in Fig. 8 (paper protocol; paper-def. = the paper's own success definition): rates pooled"
            " over the runs' episodes with the 95 % Wilson interval in brackets, the lowest–highest run apart.",
            "",
            table(HEADER, rows),
            "",
            "As in the paper, each loss wins on its own metric (MAE training lowers the MAE and raises the MSE). Our"
            " GRUs are far better than the paper's because the hidden state is carried through whole episodes in"
            " training and in closed loop, inputs and outputs are normalised, and batches are 16 episodes (SPEC 5.1,"
            " 5.4).",
        ]
    )
