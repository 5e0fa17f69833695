"""Fig. 8: closed-loop success per tier of every model and the expert on the same targets."""

from __future__ import annotations

from typing import Any

from mpc_clone import paper
from mpc_clone.workflows.study.baselines import BASELINES, LABELS
from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import NAMES, num, pct, table
from mpc_clone.workflows.study.report.stats import summary_of
from mpc_clone.workflows.study.settings import ARCHITECTURES, HEADLINE, Budget

TIERS = ("0.02", "0.03", "0.05")
HEADER = [
    "controller",
    "episodes",
    "2 cm %",
    "3 cm %",
    "5 cm %",
    "first 2 cm %",
    "first 3 cm %",
    "first 5 cm %",
    "paper-def. 2 cm %",
    "paper-def. 3 cm %",
    "paper-def. 5 cm %",
    "mean final error cm",
    "runs",
    "paper 2 / 5 cm %",
]
# the paper's closed-loop row of each of our rows, where it reports one
REFERENCE = {
    "MLP_Deep": paper.MLP_DEEP,
    "MLP_Deep_Scaled": paper.MLP_DEEP_SCALED,
    "MLP Regressor": paper.SKLEARN_MLP,
    "GRU_Deep": paper.GRU,
    "GRU_Shallow": paper.GRU,
    "GRU_Medium": paper.GRU,
    "GRU_Wide": paper.GRU,
}


def models(recs: list[Record]) -> list[tuple[str, list[Record]]]:
    """Fig. 8's rows after the expert: the paper recipe, Table III's configs, the baselines."""
    out: list[tuple[str, list[Record]]] = []
    rec = select(recs, "recipe", "mlp_deep")
    if rec:
        out.append(("MLP_Deep, paper recipe", rec))
    for m in ARCHITECTURES:
        rs = select(recs, "arch", m, "cartesian")
        if rs:
            out.append((NAMES[m], rs))
    for name in BASELINES:
        rs = select(recs, "baseline", name)
        if rs:
            out.append((LABELS[name], rs))
    return out


def bars(recs: list[Record], expert: dict[str, Any] | None) -> list[tuple[str, list[float], list[float]]]:
    """The figure's groups: ``(label, success per tier, error bar per tier)``."""
    rows = []
    if expert:
        rows.append(("expert", [expert["success_rate"][t] for t in TIERS], [0.0] * 3))
    for label, rs in models(recs):
        cl = summary_of(rs)
        rows.append((label, [cl[f"success{t}"].mean for t in TIERS], [cl[f"success{t}"].ci95 for t in TIERS]))
    return rows


def _paper_cell(p: paper.PaperResult | None) -> str:
    return f"{pct(p.success['0.02'])} / {pct(p.success['0.05'])}" if p else "—"


def markdown(recs: list[Record], expert: dict[str, Any] | None, b: Budget, headline: str = "") -> str:
    """``expert``: the expert's evaluation summary on the same targets; ``headline``: the text put
    between the table and the figure (:func:`.headline.markdown`)."""
    rows = []
    if expert:
        pt = expert.get("paper_tiers", {})
        rows.append(
            [
                "MPC expert",
                str(expert["episodes"]),
                *(pct(expert["success_rate"][t]) for t in TIERS),
                *(pct(expert["first_passage_rate"][t]) for t in TIERS),
                *(pct(pt.get(f"eval/paper_success{t}")) for t in TIERS),
                num(100 * expert["mean_final_error_m"], 3),
                "1",
                _paper_cell(paper.EXPERT),
            ]
        )
    big = {NAMES[m] for m in HEADLINE} | {LABELS["mlp_regressor"], "MLP_Deep, paper recipe"}
    for label, rs in models(recs):
        cl = summary_of(rs)
        rows.append(
            [
                label,
                str(b.eval_big if label in big else b.eval_small),
                *(cl[f"success{t}"].pct() for t in TIERS),
                *(cl[f"first{t}"].pct() for t in TIERS),
                *(cl[f"paper{t}"].pct() for t in TIERS),
                num(100 * cl["final"].mean, 3),
                str(len(rs)),
                _paper_cell(REFERENCE.get(label)),
            ]
        )
    return "\n".join(
        [
            "## Fig. 8: closed-loop success per tier, every model and the expert on the same targets",
            "",
            f"Targets: seed 0 of the evaluation stream, paper protocol (q = 0 start, 150 steps, bias actuation); the"
            f" expert and the headline models on all {b.eval_big}, the other models on the first {b.eval_small} (a"
            " prefix of the same targets). Mean over runs ± 95 % CI (Student t). Definitions: **success** = the error"
            " after the last of the 150 steps is below ε (ours, every tier the same event); **first passage** = inside"
            " ε at some step; **paper-def.** = the paper's own (SPEC 5.9): an episode counts at every tier once it"
            " entered 2 cm (its early termination), otherwise when its last error is below the tier.",
            "",
            table(HEADER, rows),
            "",
            headline,
            "",
            "![Fig. 8](figures/fig8_success.png)",
        ]
    )
