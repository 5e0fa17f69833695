"""The headline: MLP_Deep in the paper's setting and on its success definition, against the
paper's numbers; and the stateful GRU_Deep."""

from __future__ import annotations

from mpc_clone import paper
from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import num, paper_pct, pct
from mpc_clone.workflows.study.report.stats import summary_of
from mpc_clone.workflows.study.settings import Budget


def _verdicts(recs: list[Record], b: Budget) -> list[str]:
    out = []
    ref = paper.MLP_DEEP.success
    for label, rs, episodes in (
        (
            f"the paper's recipe (configs/recipes/paper.yaml, {b.paper_epochs} epochs)",
            select(recs, "recipe", "mlp_deep"),
            b.eval_big,
        ),
        ("the study recipe", select(recs, "arch", "mlp_deep", "cartesian"), b.eval_big),
        ("the study recipe and the MAE loss (Table II)", select(recs, "loss", "mlp_deep"), b.eval_small),
    ):
        mlp = summary_of(rs)
        if not mlp["paper0.02"].n:
            continue
        p2, p5 = mlp["paper0.02"].mean, mlp["paper0.05"].mean
        ok = p2 > ref["0.02"] and p5 > ref["0.05"]
        out.append(
            f"**Headline (the paper's setting and definitions), MLP_Deep with {label}:** {pct(p2)} % at 2 cm and"
            f" {pct(p5)} % at 5 cm over {mlp['paper0.02'].n} runs of {episodes} targets (paper:"
            f" {paper_pct(ref['0.02'])} % and {paper_pct(ref['0.05'])} %):"
            f" {'it beats both' if ok else 'it does NOT beat both'}. On the stricter final-error definition it holds"
            f" {mlp['success0.02'].pct()} % at 2 cm ({mlp['success0.05'].pct()} % at 5 cm)."
        )
    if len(out) > 1:
        out.append(
            "Our reading of the loss gap: the paper's constraint set lets the labels reach |u| = 50 N·m in the first"
            " steps of an episode (the actuators give 5); a squared loss spends the net on those transients, an"
            " absolute one fits the typical action near the target, which is what reaching 2 cm takes."
        )
    return out


def _gru(recs: list[Record]) -> str:
    gru = summary_of(select(recs, "arch", "gru_deep", "cartesian"))
    if not gru["success0.02"].n:
        return ""
    return (
        f"GRU_Deep, evaluated statefully (hidden state carried across control steps, reset per episode):"
        f" {gru['success0.02'].pct()} % at 2 cm (final), {gru['paper0.02'].pct()} % on the paper's definition,"
        f" mean final error {num(100 * gru['final'].mean, 3)} cm (paper: ≈ {paper_pct(paper.GRU.success['0.02'])} %,"
        f" ≈ {100 * paper.GRU.mean_final_error_m:g} cm with a fresh hidden state at every step, SPEC 5.1)."
    )


def markdown(recs: list[Record], b: Budget) -> str:
    return "\n\n".join(["\n\n".join(_verdicts(recs, b)), _gru(recs)])
