"""Fidelity: BC vs DART vs DAgger vs the composed Cartesian-goal policy, on the coverage data."""

from __future__ import annotations

import json
import math
from typing import Any

from mpc_clone.workflows.study.collect import Record, select
from mpc_clone.workflows.study.report.fmt import num, rate, table
from mpc_clone.workflows.study.report.stats import pooled, summary_rate
from mpc_clone.workflows.study.settings import Budget

CURVE = "study/dagger_curve.json"  # DAgger's per-round labels and closed loop (a text of its record)
ORDER = (
    ("bc", "joint_error", "BC (plain expert data)"),
    ("dart", "joint_error", "DART (σ = 1)"),
    ("bc", "cartesian_error", "BC, cartesian_error (DAgger's start)"),
    ("dagger", "cartesian_error", "DAgger (selected round)"),
    ("compose", "joint_error", "composed: learned IK + DART joint_error"),
)
HEADER = [
    "policy",
    "input",
    "expert labels",
    "IK solves",
    "success 1 cm %",
    "success 2 cm %",
    "first passage 2 cm %",
    "mean final error cm",
    "cost ratio (median)",
]
SERIES = {"bc": "BC", "dart": "DART", "compose": "composed (+ IK solves)"}


def _runs(recs: list[Record], method: str, obs: str) -> list[Record]:
    rs = select([r for r in recs if r.model == method], "fid", method, obs)
    return sorted(rs, key=lambda r: r.get("data/train_samples", 0))


def series(recs: list[Record]) -> dict[str, list[tuple[float, float, float]]]:
    """The label-efficiency figure: ``{name: [(expert labels, success 1 cm, success 2 cm), ...]}``."""
    out: dict[str, list[tuple[float, float, float]]] = {}
    for method, obs, _ in ORDER:
        for r in _runs(recs, method, obs):
            name = SERIES.get(method)
            if name and not (method == "bc" and obs == "cartesian_error"):
                ik = r.get("ik/solves")
                labels = r.get("data/train_samples") + (ik if math.isfinite(ik) else 0)
                out.setdefault(name, []).append((labels, r.get("eval/success0.01"), r.get("eval/success0.02")))
            if method == "dagger":
                for c in json.loads(r.texts[CURVE]) if CURVE in r.texts else []:
                    out.setdefault("DAgger (cartesian_error, per round)", []).append(
                        (c["labels"], c.get("eval/success0.01", math.nan), c.get("eval/success0.02", math.nan))
                    )
    return out


def expert_rates(expert: dict[str, Any] | None) -> dict[str, float]:
    """The expert's line in the figure."""
    if not expert:
        return {}
    return {"1 cm": expert["success_rate"]["0.01"], "2 cm": expert["success_rate"]["0.02"]}


def markdown(recs: list[Record], expert: dict[str, Any] | None, b: Budget) -> str:
    """``expert``: the expert's summary on the fidelity episodes (coverage plant)."""
    if not any(r.group == "fid" for r in recs):
        return ""
    rows = []
    if expert:
        rows.append(
            [
                "MPC expert (the labeller)",
                "—",
                "—",
                "—",
                rate(summary_rate(expert, "success_rate", "0.01")),
                rate(summary_rate(expert, "success_rate", "0.02")),
                rate(summary_rate(expert, "first_passage_rate", "0.02")),
                num(100 * expert["mean_final_error_m"], 3),
                "1",
            ]
        )
    for method, obs, label in ORDER:
        for r in _runs(recs, method, obs):
            frac = r.tags.get("fraction", "1")
            ik = r.get("ik/solves")
            rows.append(
                [
                    label + (f", {frac} of the data" if frac != "1" else ""),
                    obs,
                    num(r.get("data/train_samples"), 6),
                    num(ik, 5) if math.isfinite(ik) else "—",
                    rate(pooled([r], "eval/success0.01")),
                    rate(pooled([r], "eval/success0.02")),
                    rate(pooled([r], "eval/first_passage0.02")),
                    num(100 * r.get("eval/mean_final_error_m"), 3),
                    num(r.get("eval/cost_ratio_median"), 3),
                ]
            )
    return "\n".join(
        [
            "## Fidelity: BC vs DART vs DAgger vs the composed Cartesian-goal policy",
            "",
            f"Coverage data (random starts, full 150 steps, computed-torque plant), MLP_Deep with the measured recipe"
            f" (configs/base.yaml: 15 epochs, cosine decay, checkpoint by closed-loop final error on the validation"
            f" seed); evaluated on {b.eval_fidelity} paper-protocol episodes against the expert on the same episodes."
            " **Expert labels** = the training split's valid steps, plus every DAgger round's labels; the composed"
            " policy also spends IK solutions to train its learned IK (reported apart). Cost ratio: closed-loop cost"
            " on the MPC's own objective over the expert's, median over episodes. One run per row: its rates on its"
            " episodes, in brackets the two-sided 95 % Wilson interval.",
            "",
            table(HEADER, rows),
            "",
            "![label efficiency](figures/label_efficiency.png)",
        ]
    )
