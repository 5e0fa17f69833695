"""Fig. 8: closed-loop success per tier of every model and the expert on the same targets."""

from __future__ import annotations

from typing import Any

from mpc_clone import paper
from mpc_clone.workflows.study.baselines import BASELINES, LABELS
from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import NAMES, num, pct, rate, run_range, table
from mpc_clone.workflows.study.report.stats import Rate, episodes_per_run, summary_of, summary_rate
from mpc_clone.workflows.study.settings import ARCHITECTURES, Budget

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
    "2 cm %, per run",
    "paper-def. 2 cm %, per run",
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


def expert_rates(expert: dict[str, Any]) -> dict[str, Rate]:
    """The expert's rates, keyed as :func:`~.stats.summary_of` keys a config's."""
    out = {}
    for t in TIERS:
        out[f"success{t}"] = summary_rate(expert, "success_rate", t)
        out[f"first{t}"] = summary_rate(expert, "first_passage_rate", t)
        out[f"paper{t}"] = summary_rate(expert, "paper_success_rate", t)
    return out


Bar = tuple[str, list[float], list[tuple[float, float] | None]]


def bars(recs: list[Record], expert: dict[str, Any] | None) -> list[Bar]:
    """The figure's groups: ``(label, success per tier, its Wilson interval per tier)``."""
    groups = [("expert", expert_rates(expert))] if expert else []
    groups += [(label, summary_of(rs)) for label, rs in models(recs)]
    return [
        (label, [cl[f"success{t}"].value for t in TIERS], [cl[f"success{t}"].interval() for t in TIERS])
        for label, cl in groups
    ]


def _rates(cl: dict[str, Rate]) -> list[str]:
    cells = [rate(cl[f"{kind}{t}"]) for kind in ("success", "first", "paper") for t in TIERS]
    return cells + [run_range(cl["success0.02"]), run_range(cl["paper0.02"])]


def _paper_cell(p: paper.PaperResult | None) -> str:
    return f"{pct(p.success['0.02'])} / {pct(p.success['0.05'])}" if p else "—"


def markdown(recs: list[Record], expert: dict[str, Any] | None, b: Budget, headline: str = "") -> str:
    """``expert``: the expert's evaluation summary on the same targets; ``headline``: the text put
    between the table and the figure (:func:`.headline.markdown`)."""
    rows = []
    if expert:
        rows.append(
            [
                "MPC expert",
                str(expert["episodes"]),
                *_rates(expert_rates(expert)),
                num(100 * expert["mean_final_error_m"], 3),
                "1",
                _paper_cell(paper.EXPERT),
            ]
        )
    for label, rs in models(recs):
        cl = summary_of(rs)
        rows.append(
            [
                label,
                episodes_per_run(rs),
                *_rates(cl),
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
            " prefix of the same targets); **episodes** per run. Rates pool the runs' episodes (runs × episodes:"
            " every run of a config meets the same targets): the value is successes over that count, in brackets"
            " the two-sided 95 % Wilson score interval on it; the per-run columns give the lowest and highest run"
            " (the spread between training seeds, which the pooled interval does not cover). Definitions:"
            " **success** = the error after the last of the 150 steps is below ε (ours, every tier the same event);"
            " **first passage** = inside ε at some step; **paper-def.** = the paper's own (SPEC 5.9): an episode"
            " counts at every tier once it entered 2 cm (its early termination), otherwise when its last error is"
            " below the tier.",
            "",
            table(HEADER, rows),
            "",
            *([headline, ""] if headline else []),
            "![Fig. 8](figures/fig8_success.png)",
        ]
    )
