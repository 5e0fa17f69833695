"""The headline: MLP_Deep in the paper's setting and on its success definition, against the
paper's numbers; and the stateful GRU_Deep."""

from __future__ import annotations

from mpc_clone import paper
from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import num, paper_pct, rate, run_range
from mpc_clone.workflows.study.report.stats import Rate, episodes_per_run, summary_of
from mpc_clone.workflows.study.settings import Budget


def verdict(p2: Rate, p5: Rate) -> str:
    """Does a config beat the paper's MLP_Deep at 2 and 5 cm (the paper's definition)? On the point
    estimates, and whether both intervals lie above the paper's values."""
    ref = paper.MLP_DEEP.success
    if not (p2.value > ref["0.02"] and p5.value > ref["0.05"]):
        return "it does NOT beat both"
    ci2, ci5 = p2.interval(), p5.interval()
    if ci2 is None or ci5 is None:
        return "it beats both"
    if ci2[0] > ref["0.02"] and ci5[0] > ref["0.05"]:
        return "it beats both, with both 95 % intervals above the paper's values"
    return "it beats both on the pooled rates, but not with both 95 % intervals above the paper's values"


def _verdicts(recs: list[Record], b: Budget) -> list[str]:
    out = []
    ref = paper.MLP_DEEP.success
    paper_recipe = f"the paper's recipe (configs/recipes/paper.yaml, {b.paper_epochs} epochs)"
    for label, rs in (
        (paper_recipe, select(recs, "recipe", "mlp_deep")),
        ("the study recipe", select(recs, "arch", "mlp_deep", "cartesian")),
        ("the study recipe and the MAE loss (Table II)", select(recs, "loss", "mlp_deep")),
    ):
        mlp = summary_of(rs)
        p2, p5 = mlp["paper0.02"], mlp["paper0.05"]
        if not p2.runs:
            continue
        targets = episodes_per_run(rs)
        over = f"{p2.runs} runs" + (f" of {targets} targets ({p2.episodes} episodes pooled)" if p2.episodes else "")
        out.append(
            f"**Headline (the paper's setting and definitions), MLP_Deep with {label}:** {rate(p2)} % at 2 cm and"
            f" {rate(p5)} % at 5 cm over {over}, per run {run_range(p2)} % at 2 cm (paper:"
            f" {paper_pct(ref['0.02'])} % and {paper_pct(ref['0.05'])} %): {verdict(p2, p5)}. On the stricter"
            f" final-error definition it holds {rate(mlp['success0.02'])} % at 2 cm ({rate(mlp['success0.05'])} %"
            " at 5 cm)."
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
    if not gru["success0.02"].runs:
        return ""
    return (
        f"GRU_Deep, evaluated statefully (hidden state carried across control steps, reset per episode):"
        f" {rate(gru['success0.02'])} % at 2 cm (final), {rate(gru['paper0.02'])} % on the paper's definition,"
        f" mean final error {num(100 * gru['final'].mean, 3)} cm (paper: ≈ {paper_pct(paper.GRU.success['0.02'])} %,"
        f" ≈ {100 * paper.GRU.mean_final_error_m:g} cm with a fresh hidden state at every step, SPEC 5.1)."
    )


def markdown(recs: list[Record], b: Budget) -> str:
    """The verdicts for the paper recipe, the study recipe and the MAE loss, then the GRU."""
    return "\n\n".join(x for x in [*_verdicts(recs, b), _gru(recs)] if x)
