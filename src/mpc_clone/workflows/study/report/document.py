"""docs/RESULTS.md and docs/figures/*.png: the study's runs read from MLflow, each section rendered
from those plain records, the figures drawn beside them."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from rich.console import Console

from mpc_clone.workflows.study import figures as fg
from mpc_clone.workflows.study.collect import Record, records
from mpc_clone.workflows.study.report import (
    fidelity,
    fig5,
    fig8,
    fig9,
    headline,
    provenance,
    table1,
    table2,
    table3,
    tracking,
)
from mpc_clone.workflows.study.report.notes import LEFT_OUT, NOTES, READING, TRACKING_READING
from mpc_clone.workflows.study.settings import Budget, StudySettings

# the budget fields a tracking study uses (its report's head states these only)
TRACKING_BUDGET = ("track_episodes", "track_epochs", "gru_epochs", "eval_track", "eval_small")


def sections(
    recs: list[Record],
    parts: set[str],
    b: Budget,
    experts: dict[str, dict[int, dict[str, Any]]],
    latency: dict[str, Any] | None,
    task: str = "reach",
    configs: tuple[str, ...] = (),
) -> list[str]:
    """The Markdown of every section the parts ask for, in the report's order (``task`` and
    ``configs``: the tracking part's)."""
    out = []
    if "tracking" in parts:
        out.append(tracking.markdown(recs, experts.get("track", {}).get(b.eval_track), b, task, configs))
    if "baselines" in parts:
        out.append(table1.markdown(recs))
    if "loss" in parts:
        out.append(table2.markdown(recs))
    if "architectures" in parts:
        out.append(table3.markdown(recs, b))
    if "scale" in parts:
        out.append(fig5.markdown(recs))
    if parts & {"online", "architectures", "baselines"}:
        out.append(fig8.markdown(recs, experts.get("paper", {}).get(b.eval_big), b, headline.markdown(recs, b)))
    if "latency" in parts:
        out.append(fig9.markdown(latency))
    if "fidelity" in parts:
        out.append(fidelity.markdown(recs, experts.get("coverage", {}).get(b.eval_fidelity), b))
    return [x for x in out if x]


def figures(
    recs: list[Record],
    parts: set[str],
    b: Budget,
    experts: dict[str, dict[int, dict[str, Any]]],
    latency: dict[str, Any] | None,
    figdir: Path,
    task: str = "reach",
    configs: tuple[str, ...] = (),
) -> None:
    """The PNGs the sections link to."""
    if "tracking" in parts and (rows := tracking.bars(recs, experts.get("track", {}).get(b.eval_track), configs)):
        fg.tracking(figdir / "tracking.png", rows, f"Tracking {task}: clones beside their expert, same episodes")
    if parts & {"architectures", "online", "loss"}:
        bars = table3.fig7(recs)
        if bars["labels"]:
            fg.bars(
                figdir / "fig7_architectures.png",
                bars["labels"],
                bars["means"],
                bars["errs"],
                "Fig. 7: test MSE per config (mean ± std over runs)",
                "test MSE (N·m)²",
                bars["paper"],
                log=True,
            )
    if "scale" in parts and (curves := fig5.curves(recs)):
        fg.scale(figdir / "fig5_scale.png", curves)
    if parts & {"online", "architectures", "baselines"}:
        fg.grouped_success(
            figdir / "fig8_success.png",
            fig8.bars(recs, experts.get("paper", {}).get(b.eval_big)),
            [f"{float(t) * 100:g} cm" for t in fig8.TIERS],
            "Fig. 8: closed-loop success (final error), episodes pooled over runs, 95 % Wilson interval",
        )
    if "latency" in parts and latency:
        fg.latency(figdir / "fig9_latency.png", latency["rows"])
    if "fidelity" in parts and any(r.group == "fid" for r in recs):
        expert = experts.get("coverage", {}).get(b.eval_fidelity)
        fg.label_efficiency(figdir / "label_efficiency.png", fidelity.series(recs), fidelity.expert_rates(expert))


def render(
    p: provenance.Provenance,
    recs: list[Record],
    parts: set[str],
    b: Budget,
    experts: dict[str, dict[int, dict[str, Any]]],
    latency: dict[str, Any] | None,
    configs: tuple[str, ...] = (),
) -> str:
    """RESULTS.md: the head, how to read it, the sections, the closing notes (a tracking study's:
    no deviations from the paper, which has no moving task)."""
    body = sections(recs, parts, b, experts, latency, p.task, configs)
    if "tracking" in parts:
        prose = [TRACKING_READING.strip(), *body]
    else:
        prose = [READING.strip(), *body, LEFT_OUT.strip()]
    return "\n\n".join([*provenance.header(p, recs), *prose, NOTES.strip()]) + "\n"


def write_report(
    s: StudySettings,
    parent: str,
    data: dict,
    experts: dict,
    latency: dict | None,
    elapsed: float,
    failed: list[str],
    console: Console,
    segments: int = 1,
    concurrent: int | None = None,
) -> str:
    """Read the study's finished runs, write ``RESULTS.md`` and its figures into ``s.out_dir``."""
    out = s.out_dir
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    code = provenance.commit()  # before the figures: the report's own files are not "local changes"
    recs = records(s.uri, s.experiment_name, parent)
    parts, b = set(s.parts), s.plan_budget
    task = s.task_spec.label
    figures(recs, parts, b, experts, latency, figdir, task, tuple(s.configs))
    p = provenance.Provenance(
        command=s.command or "mpc-clone study",
        commit=code,
        machine=provenance.machine(),
        elapsed_s=elapsed,
        segments=segments,
        parts=tuple(s.parts),
        runs=s.n_runs,
        quick=s.quick,
        experiment=s.experiment_name,
        parent=parent,
        uri=s.uri,
        data=dict(data),
        budget={k: v for k, v in b.__dict__.items() if k in TRACKING_BUDGET} if s.tracking else dict(b.__dict__),
        concurrent=concurrent or os.cpu_count() or 1,
        failed=tuple(failed),
        task=task,
    )
    text = render(p, recs, parts, b, experts, latency, tuple(s.configs))
    (out / "RESULTS.md").write_text(text)
    console.print(f"wrote {out / 'RESULTS.md'} and {len(list(figdir.glob('*.png')))} figures in {figdir}")
    return text
