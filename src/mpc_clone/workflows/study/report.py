"""docs/RESULTS.md and docs/figures/*.png from the study's MLflow runs, beside the paper's numbers."""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
from pathlib import Path

from rich.console import Console

from mpc_clone import paper
from mpc_clone.tracking import artifact_text
from mpc_clone.workflows.study import figures as fg
from mpc_clone.workflows.study.baselines import BASELINES, LABELS
from mpc_clone.workflows.study.collect import Record, metric_stat, records, select, stat, summary_of
from mpc_clone.workflows.study.plan import OBS_SWEEP
from mpc_clone.workflows.study.settings import ARCHITECTURES, HEADLINE, StudySettings

NAMES = {
    "mlp_small": "MLP_Small",
    "mlp_medium": "MLP_Medium",
    "mlp_deep": "MLP_Deep",
    "mlp_deep_scaled": "MLP_Deep_Scaled",
    "win5_mlp_small": "Win5_MLP_Small",
    "win5_mlp_medium": "Win5_MLP_Medium",
    "win5_mlp_deep": "Win5_MLP_Deep",
    "win5_mlp_deep_scaled": "Win5_MLP_Deep_Scaled",
    "gru_shallow": "GRU_Shallow",
    "gru_medium": "GRU_Medium",
    "gru_deep": "GRU_Deep",
    "gru_wide": "GRU_Wide",
}


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = next(x for x in Path("/proc/meminfo").read_text().splitlines() if x.startswith("MemTotal"))
        ram = f"{int(mem.split()[1]) / 2**20:.0f} GiB RAM"
    except (OSError, StopIteration):
        ram = "RAM unknown"
    import mlflow
    import ray
    import sklearn
    import torch

    return (
        f"{cpu}, {os.cpu_count()} cores, {ram}; {platform.system()} {platform.release()}; Python"
        f" {platform.python_version()}, torch {torch.__version__}, scikit-learn {sklearn.__version__}, Ray"
        f" {ray.__version__}, MLflow {mlflow.__version__}"
    )


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
        return head.stdout.strip() + (" (with local changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _pct(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{100 * x:.1f}"


def _num(x: float | None, digits: int = 3) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}g}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _ratio_note(ours: float, theirs: float) -> str:
    if not (math.isfinite(ours) and theirs and math.isfinite(theirs)) or ours <= 0:
        return ""
    r = ours / theirs
    return f"{r:.2g}×" if r >= 1 else f"1/{1 / r:.2g}"


# ---------------------------------------------------------------------- sections
def section_baselines(recs: list[Record], ours_mlp: list[Record]) -> str:
    rows = []
    for name in BASELINES:
        rs = select(recs, "baseline", name)
        if not rs:
            continue
        p = paper.TABLE_I.get(name)
        joints = [metric_stat(rs, f"test/mse_joint{j}").mean for j in range(3)]
        cl = summary_of(rs)
        rows.append(
            [
                LABELS[name],
                metric_stat(rs, "test/mse").fmt("ci"),
                f"{p.mse} ± {p.mse_spread}" if p else "—",
                metric_stat(rs, "test/mae").fmt("ci"),
                f"{p.mae} ± {p.mae_spread}" if p else "—",
                _num(metric_stat(rs, "test/explained_variance").mean),
                _num(p.explained_variance) if p else "—",
                _num(metric_stat(rs, "test/direction_accuracy").mean),
                _num(p.direction_accuracy) if p else "—",
                "[" + ", ".join(_num(j, 2) for j in joints) + "]",
                "[" + ", ".join(str(v) for v in p.mse_per_joint) + "]" if p else "—",
                cl["success0.02"].pct(),
                cl["paper0.02"].pct(),
                cl["paper0.05"].pct(),
                str(len(rs)),
            ]
        )
    if ours_mlp:
        cl = summary_of(ours_mlp)
        rows.append(
            [
                "ours: MLP_Deep (Lightning)",
                metric_stat(ours_mlp, "test/mse").fmt("ci"),
                "0.064",
                metric_stat(ours_mlp, "test/mae").fmt("ci"),
                "—",
                _num(metric_stat(ours_mlp, "test/explained_variance").mean),
                "—",
                _num(metric_stat(ours_mlp, "test/direction_accuracy").mean),
                "—",
                "[" + ", ".join(_num(metric_stat(ours_mlp, f"test/mse_joint{j}").mean, 2) for j in range(3)) + "]",
                "—",
                cl["success0.02"].pct(),
                cl["paper0.02"].pct(),
                cl["paper0.05"].pct(),
                str(len(ours_mlp)),
            ]
        )
    eps = {int(r.get("data/train_samples", 0)) for r in select(recs, "baseline", "ridge")}
    rbf = {int(r.get("data/train_samples", 0)) for r in select(recs, "baseline", "svr_rbf")}
    head = [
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
    sk = paper.SKLEARN_MLP.success
    return "\n".join(
        [
            "## Table I: scikit-learn regression baselines (flat view, split by episode)",
            "",
            f"Training rows per run: {sorted(eps)} (a seeded subset of the training episodes' steps; the paper: 35,000"
            f" rows); the RBF SVR is fitted on at most {sorted(rbf)} rows (its O(n²) kernel: the limit of what it"
            " handles here in the budget); test: every step of the held-out test episodes (10 % of the episodes, the same"  # noqa: E501
            " for every model). MSE in (N·m)², torque labels of the paper profile. Closed loop: the regressor as a"
            " controller through the same evaluator, on the first episodes of the Fig. 8 targets.",
            "",
            _table(head, rows),
            "",
            f"The paper's closed loop for its MLPRegressor: {_pct(sk['0.02'])} / {_pct(sk['0.03'])} / {_pct(sk['0.05'])} %"  # noqa: E501
            " at 2 / 3 / 5 cm. Gradient boosting is scikit-learn's HistGradientBoostingRegressor (one per joint): the same"  # noqa: E501
            " family as the paper's GradientBoostingRegressor, many times faster on 35k rows.",
            "",
            "Why the numbers differ: the paper split rows inside episodes (SPEC 5.12), so its test rows were neighbours of"  # noqa: E501
            " training rows (an easy interpolation that favours KNN and forests); here whole episodes are held out. Its"
            " labels were unclipped MPC outputs far beyond the actuators (5.5), and its per-joint spread follows from that;"  # noqa: E501
            " our paper-profile labels keep the paper's |u| ≤ 50 constraint set too, so the scales are comparable, but the"  # noqa: E501
            " episodes are shorter (our expert reaches 2 cm faster, 5.6), which changes the share of large transients.",
        ]
    )


def section_loss(recs: list[Record]) -> str:
    rows = []
    for net, model in (("mlp", "mlp_deep"), ("gru", "gru_deep")):
        for loss in ("mse", "mae"):
            rs = select(recs, "arch", model, "cartesian") if loss == "mse" else select(recs, "loss", model)
            p = paper.TABLE_II[(net, loss)]
            rows.append(
                [
                    f"{net.upper()}_{loss}",
                    metric_stat(rs, "test/mse").fmt("std"),
                    f"{p.mse} ± {p.mse_spread}",
                    metric_stat(rs, "test/mae").fmt("std"),
                    f"{p.mae} ± {p.mae_spread}",
                    summary_of(rs)["success0.02"].pct("std"),
                    summary_of(rs)["paper0.02"].pct("std"),
                    summary_of(rs)["paper0.05"].pct("std"),
                    str(len(rs)),
                ]
            )
    head = ["config", "test MSE", "paper", "test MAE", "paper", "success 2 cm %", "paper-def. 2 cm %"]
    head += ["paper-def. 5 cm %", "runs"]
    return "\n".join(
        [
            "## Table II: MSE vs MAE loss (MLP_Deep and GRU_Deep, mean ± std over runs)",
            "",
            "Closed loop as in Fig. 8 (paper protocol; paper-def. = the paper's own success definition).",
            "",
            _table(head, rows),
            "",
            "As in the paper, each loss wins on its own metric (MAE training lowers the MAE and raises the MSE). Our"
            " GRUs are far better than the paper's because the hidden state is carried through whole episodes in training"  # noqa: E501
            " and in closed loop, inputs and outputs are normalised, and batches are 16 episodes (SPEC 5.1, 5.4).",
        ]
    )


def section_architectures(recs: list[Record], s: StudySettings) -> tuple[str, dict]:
    rows, labels, means, errs, pmark = [], [], [], [], {}
    for i, model in enumerate(m for m in ARCHITECTURES if select(recs, "arch", m, "cartesian")):
        rs = select(recs, "arch", model, "cartesian")
        mse = metric_stat(rs, "test/mse")
        cl = summary_of(rs)
        p = paper.TABLE_III_MSE.get(model)
        rows.append(
            [
                NAMES[model],
                mse.fmt("std"),
                _num(p) if p else "—",
                _ratio_note(mse.mean, p) if p else "",
                cl["success0.02"].pct("std"),
                cl["first0.02"].pct("std"),
                cl["paper0.05"].pct("std"),
                _num(100 * cl["final"].mean, 3),
                str(len(rs)),
            ]
        )
        labels.append(NAMES[model])
        means.append(mse.mean)
        errs.append(mse.std)
        if p:
            pmark[i] = p
    b = s.plan_budget
    text = [
        "## Table III / Fig. 7: the 12 configs (test MSE, mean ± std over runs) and their closed loop",
        "",
        f"Paper setting: paper-profile data, Cartesian input `[q, q̇, p_des]`, the paper's noise (0.01 / 0.005) and"
        f" best-validation-loss checkpoint; **study recipe**: {b.epochs} epochs at batch {b.batch_size} for the"
        f" flat/window views, {b.gru_epochs} epochs of 16-episode batches for the GRUs, cosine decay to the end,"
        f" instead of the paper's 50 epochs at"
        f" batch 64 (measured comparison below). Closed loop on the paper protocol (q = 0 start, 150 steps); headline"
        f" configs ({', '.join(NAMES[h] for h in HEADLINE)}) on {b.eval_big} targets, the others on the first"
        f" {b.eval_small} of the same targets.",
        "",
        _table(
            [
                "config",
                "test MSE (N·m)²",
                "paper",
                "ours/paper",
                "success 2 cm % (final)",
                "first passage 2 cm %",
                "paper-def. 5 cm %",
                "mean final error cm",
                "runs",
            ],
            rows,
        ),
        "",
        "![Fig. 7](figures/fig7_architectures.png)",
    ]
    # the recipe comparison
    rec = select(recs, "recipe", "mlp_deep")
    ours = [r for r in select(recs, "arch", "mlp_deep", "cartesian") if r.seed < max(1, len(rec))]
    if rec:
        rows = []
        for label, rs, epochs in (("study recipe", ours, b.epochs), ("paper recipe", rec, b.paper_epochs)):
            cl = summary_of(rs)
            rows.append(
                [
                    label,
                    str(epochs),
                    metric_stat(rs, "test/mse").fmt("std"),
                    cl["success0.02"].pct("std"),
                    cl["first0.02"].pct("std"),
                    cl["paper0.05"].pct("std"),
                    _num(100 * cl["final"].mean, 3),
                    _num(metric_stat(rs, "trial_seconds").mean, 3),
                    str(len(rs)),
                ]
            )
        text += [
            "",
            "### The recipe, measured on MLP_Deep (same seeds, same data)",
            "",
            _table(
                [
                    "recipe",
                    "epochs",
                    "test MSE",
                    "success 2 cm %",
                    "first passage 2 cm %",
                    "paper-def. 5 cm %",
                    "mean final error cm",
                    "trial s (fit + test + closed loop)",
                    "runs",
                ],
                rows,
            ),
            "",
            "The study recipe is what lets 12 configs × the runs fit the time budget on 2 cores; the table shows what it"  # noqa: E501
            " costs in offline and closed-loop terms on the paper's headline config.",
        ]
    # observation modes
    rows = []
    for model in ("mlp_deep", "gru_deep"):
        for obs in ("cartesian", *OBS_SWEEP):
            rs = select(recs, "arch", model, obs) if obs == "cartesian" else select(recs, "obs", model, obs)
            if obs == "cartesian":
                rs = [r for r in rs if r.seed < b.obs_runs]
            if not rs:
                continue
            cl = summary_of(rs)
            rows.append(
                [
                    NAMES[model],
                    obs,
                    metric_stat(rs, "test/mse").fmt("std"),
                    cl["success0.01"].pct("std"),
                    cl["success0.02"].pct("std"),
                    cl["first0.02"].pct("std"),
                    _num(100 * cl["final"].mean, 3),
                    str(len(rs)),
                ]
            )
    if rows:
        text += [
            "",
            "### Observation modes (MLP_Deep and GRU_Deep, offline and in closed loop)",
            "",
            _table(
                [
                    "config",
                    "observation",
                    "test MSE",
                    "success 1 cm %",
                    "success 2 cm %",
                    "first passage 2 cm %",
                    "mean final error cm",
                    "runs",
                ],
                rows,
            ),
            "",
            "The goal part of the input decides the closed-loop precision far more than the architecture: a joint-space"
            " goal (`q_des` from the IK, once per target) gives the network the error the MPC acts on.",
        ]
    return "\n".join(text), {"labels": labels, "means": means, "errs": errs, "paper": pmark}


def section_scale(recs: list[Record], figdir: Path) -> str:
    curves = {}
    for model, label in (
        ("mlp_deep", "our MLP_Deep (Lightning)"),
        ("mlp_regressor", "MLPRegressor"),
        ("svr_linear", "SVR (linear)"),
        ("svr_rbf", "SVR (RBF)"),
    ):
        rs = select(recs, "scale", model)
        by: dict[int, list[float]] = {}
        for r in rs:
            by.setdefault(int(r.get("data/train_samples", 0)), []).append(r.get("test/mse"))
        if by:
            xs = sorted(by)
            curves[label] = (xs, [stat(by[x]).mean for x in xs], [stat(by[x]).std for x in xs])
    if not curves:
        return ""
    fg.scale(figdir / "fig5_scale.png", curves)
    rows = [
        [name, ", ".join(f"{x}: {_num(m)}" for x, m in zip(xs, ms, strict=True))]
        for name, (xs, ms, _) in curves.items()
    ]
    return "\n".join(
        [
            "## Fig. 5: test MSE against training samples",
            "",
            "Our MLP takes whole training episodes up to the sample count (`--data.max_samples`); the scikit-learn models"  # noqa: E501
            " a seeded row subset of the training episodes; the RBF SVR only up to its row limit. Test set: the held-out"  # noqa: E501
            " episodes.",
            "",
            _table(["model", "training samples: test MSE (mean over runs)"], rows),
            "",
            "![Fig. 5](figures/fig5_scale.png)",
            "",
            "The paper saw a plateau after about 30,000 samples for its scikit-learn models; the curves above say whether"  # noqa: E501
            " that holds when the test episodes are truly unseen.",
        ]
    )


def section_online(recs: list[Record], experts: dict, s: StudySettings, figdir: Path) -> str:
    b = s.plan_budget
    ex = experts.get("paper", {}).get(b.eval_big)
    models: list[tuple[str, list[Record]]] = []
    rec = select(recs, "recipe", "mlp_deep")
    if rec:
        models.append(("MLP_Deep, paper recipe", rec))
    for m in ARCHITECTURES:
        rs = select(recs, "arch", m, "cartesian")
        if rs:
            models.append((NAMES[m], rs))
    for name in BASELINES:
        rs = select(recs, "baseline", name)
        if rs:
            models.append((LABELS[name], rs))
    tiers = ("0.02", "0.03", "0.05")
    fig_rows = []
    if ex:
        fig_rows.append(("expert", [ex["success_rate"][t] for t in tiers], [0.0] * 3))
    rows = []
    if ex:
        pt = ex.get("paper_tiers", {})
        rows.append(
            [
                "MPC expert",
                str(ex["episodes"]),
                *(_pct(ex["success_rate"][t]) for t in tiers),
                *(_pct(ex["first_passage_rate"][t]) for t in tiers),
                *(_pct(pt.get(f"eval/paper_success{t}")) for t in tiers),
                _num(100 * ex["mean_final_error_m"], 3),
                "1",
                f"{_pct(paper.EXPERT.success['0.02'])} / {_pct(paper.EXPERT.success['0.05'])}",
            ]
        )
    ref = {
        "MLP_Deep": paper.MLP_DEEP,
        "MLP_Deep_Scaled": paper.MLP_DEEP_SCALED,
        "MLP Regressor": paper.SKLEARN_MLP,
        "GRU_Deep": paper.GRU,
        "GRU_Shallow": paper.GRU,
        "GRU_Medium": paper.GRU,
        "GRU_Wide": paper.GRU,
    }
    big = {NAMES[m] for m in HEADLINE} | {LABELS["mlp_regressor"], "MLP_Deep, paper recipe"}
    for label, rs in models:
        cl = summary_of(rs)
        p = ref.get(label)
        rows.append(
            [
                label,
                str(b.eval_big if label in big else b.eval_small),
                *(cl[f"success{t}"].pct() for t in tiers),
                *(cl[f"first{t}"].pct() for t in tiers),
                *(cl[f"paper{t}"].pct() for t in tiers),
                _num(100 * cl["final"].mean, 3),
                str(len(rs)),
                f"{_pct(p.success['0.02'])} / {_pct(p.success['0.05'])}" if p else "—",
            ]
        )
        fig_rows.append((label, [cl[f"success{t}"].mean for t in tiers], [cl[f"success{t}"].ci95 for t in tiers]))
    fg.grouped_success(
        figdir / "fig8_success.png",
        fig_rows,
        [f"{float(t) * 100:g} cm" for t in tiers],
        "Fig. 8: closed-loop success (final error), mean ± 95 % CI over runs",
    )
    head = [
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
    verdict = []
    for label, rs, episodes in (
        ("the paper's recipe (configs/recipes/paper.yaml, 50 epochs)", rec, b.eval_big),
        ("the study recipe", select(recs, "arch", "mlp_deep", "cartesian"), b.eval_big),
        ("the study recipe and the MAE loss (Table II)", select(recs, "loss", "mlp_deep"), b.eval_small),
    ):
        mlp = summary_of(rs)
        if not mlp["paper0.02"].n:
            continue
        p2, p5 = mlp["paper0.02"].mean, mlp["paper0.05"].mean
        ok = p2 > paper.MLP_DEEP.success["0.02"] and p5 > paper.MLP_DEEP.success["0.05"]
        verdict.append(
            f"**Headline (the paper's setting and definitions), MLP_Deep with {label}:** {_pct(p2)} % at 2 cm and"
            f" {_pct(p5)} % at 5 cm over {mlp['paper0.02'].n} runs of {episodes} targets (paper: 64.16 % and 84.98 %):"
            f" {'it beats both' if ok else 'it does NOT beat both'}. On the stricter final-error definition it holds"
            f" {mlp['success0.02'].pct()} % at 2 cm ({mlp['success0.05'].pct()} % at 5 cm)."
        )
    if len(verdict) > 1:
        verdict.append(
            "Our reading of the loss gap: the paper's constraint set lets the labels reach |u| = 50 N·m in the first"
            " steps of an episode (the actuators give 5); a squared loss spends the net on those transients, an"
            " absolute one fits the typical action near the target, which is what reaching 2 cm takes."
        )
    verdict = "\n\n".join(verdict)
    gru = summary_of(select(recs, "arch", "gru_deep", "cartesian"))
    gru_text = ""
    if gru["success0.02"].n:
        gru_text = (
            f"GRU_Deep, evaluated statefully (hidden state carried across control steps, reset per episode):"
            f" {gru['success0.02'].pct()} % at 2 cm (final), {gru['paper0.02'].pct()} % on the paper's definition,"
            f" mean final error {_num(100 * gru['final'].mean, 3)} cm (paper: ≈ 0 %, ≈ 45 cm with a fresh hidden state"
            " at every step, SPEC 5.1)."
        )
    return "\n".join(
        [
            "## Fig. 8: closed-loop success per tier, every model and the expert on the same targets",
            "",
            f"Targets: seed 0 of the evaluation stream, paper protocol (q = 0 start, 150 steps, bias actuation); the expert"  # noqa: E501
            f" and the headline models on all {b.eval_big}, the other models on the first {b.eval_small} (a prefix of the same"  # noqa: E501
            " targets). Mean over runs ± 95 % CI (Student t). Definitions: **success** = the error after the last of the"  # noqa: E501
            " 150 steps is below ε (ours, every tier the same event); **first passage** = inside ε at some step;"
            " **paper-def.** = the paper's own (SPEC 5.9): an episode counts at every tier once it entered 2 cm (its early"  # noqa: E501
            " termination), otherwise when its last error is below the tier.",
            "",
            _table(head, rows),
            "",
            verdict,
            "",
            gru_text,
            "",
            "![Fig. 8](figures/fig8_success.png)",
        ]
    )


def section_latency(lat: dict | None, figdir: Path) -> str:
    if not lat:
        return ""
    fg.latency(figdir / "fig9_latency.png", lat["rows"])
    rows = [
        [r["label"], _num(r["p50"], 4), _num(r["p95"], 4), _num(r["p99"], 4), _num(r["mean"], 4), _num(r["std"], 4)]
        for r in lat["rows"].values()
    ]
    pm, fast = lat["rows"]["paper_mpc"], lat["rows"]["fast_mpc"]
    best = min(("numpy", "onnx", "torchscript"), key=lambda k: lat["rows"][k]["p50"])
    return "\n".join(
        [
            "## Fig. 9: per-decision latency distributions",
            "",
            f"{lat['decisions']} decisions per implementation on the states of real expert episodes (validation seed),"
            f" in blocks of {lat.get('block', 1)} decisions per implementation, rotated, in one process on one thread,"
            " batch 1, `perf_counter`, garbage collector off (as `mpc-clone benchmark latency`). The"
            " policy is MLP_Deep (run 0 of Table III), exported.",
            "",
            _table(["implementation", "p50 µs", "p95 µs", "p99 µs", "mean µs", "std µs"], rows),
            "",
            f"Paper: MPC 3160 ± 2660 µs, MLP_Deep 1102 ± 614 µs (3×). Here the paper's MPC formulation takes"
            f" {_num(pm['mean'], 4)} µs on average, our fast MPC (the expert) {_num(fast['mean'], 4)} µs, the fastest export"  # noqa: E501
            f" ({best}) {_num(lat['rows'][best]['mean'], 3)} µs: {pm['p50'] / lat['rows'][best]['p50']:.0f}× the paper's MPC"  # noqa: E501
            f" and {fast['p50'] / lat['rows'][best]['p50']:.0f}× our expert's at p50. The paper timed with `time.time()`, the"  # noqa: E501
            " MPC sequentially and the networks in a process pool with unlimited threads (SPEC 5.10).",
            "",
            "![Fig. 9](figures/fig9_latency.png)",
        ]
    )


def section_fidelity(recs: list[Record], experts: dict, s: StudySettings, figdir: Path) -> str:
    fid = [r for r in recs if r.group == "fid"]
    if not fid:
        return ""
    b = s.plan_budget
    ex = experts.get("coverage", {}).get(b.eval_fidelity)
    series: dict[str, list[tuple[float, float, float]]] = {}
    rows = []
    order = [
        ("bc", "joint_error", "BC (plain expert data)"),
        ("dart", "joint_error", "DART (σ = 1)"),
        ("bc", "cartesian_error", "BC, cartesian_error (DAgger's start)"),
        ("dagger", "cartesian_error", "DAgger (selected round)"),
        ("compose", "joint_error", "composed: learned IK + DART joint_error"),
    ]
    for method, obs, label in order:
        rs = select([r for r in fid if r.model == method], "fid", method, obs)
        for r in sorted(rs, key=lambda r: r.get("data/train_samples", 0)):
            frac = r.tags.get("fraction", "1")
            ik = r.get("ik/solves")
            rows.append(
                [
                    label + (f", {frac} of the data" if frac != "1" else ""),
                    obs,
                    _num(r.get("data/train_samples"), 6),
                    _num(ik, 5) if math.isfinite(ik) else "—",
                    _pct(r.get("eval/success0.01")),
                    _pct(r.get("eval/success0.02")),
                    _pct(r.get("eval/first_passage0.02")),
                    _num(100 * r.get("eval/mean_final_error_m"), 3),
                    _num(r.get("eval/cost_ratio_median"), 3),
                ]
            )
            name = {"bc": "BC", "dart": "DART", "compose": "composed (+ IK solves)"}.get(method)
            if method == "bc" and obs == "cartesian_error":
                continue
            if name:
                labels = r.get("data/train_samples") + (ik if math.isfinite(ik) else 0)
                series.setdefault(name, []).append((labels, r.get("eval/success0.01"), r.get("eval/success0.02")))
        if method == "dagger":
            for r in rs:
                text = artifact_text(r.run_id, "study/dagger_curve.json", s.uri)
                for c in json.loads(text) if text else []:
                    series.setdefault("DAgger (cartesian_error, per round)", []).append(
                        (c["labels"], c.get("eval/success0.01", math.nan), c.get("eval/success0.02", math.nan))
                    )
    expert_rates = {}
    if ex:
        expert_rates = {"1 cm": ex["success_rate"]["0.01"], "2 cm": ex["success_rate"]["0.02"]}
        rows.insert(
            0,
            [
                "MPC expert (the labeller)",
                "—",
                "—",
                "—",
                _pct(ex["success_rate"]["0.01"]),
                _pct(ex["success_rate"]["0.02"]),
                _pct(ex["first_passage_rate"]["0.02"]),
                _num(100 * ex["mean_final_error_m"], 3),
                "1",
            ],
        )
    fg.label_efficiency(figdir / "label_efficiency.png", series, expert_rates)
    return "\n".join(
        [
            "## Fidelity: BC vs DART vs DAgger vs the composed Cartesian-goal policy",
            "",
            f"Coverage data (random starts, full 150 steps, computed-torque plant), MLP_Deep with the measured recipe"
            f" (configs/base.yaml: 15 epochs, cosine decay, checkpoint by closed-loop final error on the validation seed);"  # noqa: E501
            f" evaluated on {b.eval_fidelity} paper-protocol episodes against the expert on the same episodes. **Expert"
            " labels** = the training split's valid steps, plus every DAgger round's labels; the composed policy also spends"  # noqa: E501
            " IK solutions to train its learned IK (reported apart). Cost ratio: closed-loop cost on the MPC's own"
            " objective over the expert's, median over episodes.",
            "",
            _table(
                [
                    "policy",
                    "input",
                    "expert labels",
                    "IK solves",
                    "success 1 cm %",
                    "success 2 cm %",
                    "first passage 2 cm %",
                    "mean final error cm",
                    "cost ratio (median)",
                ],
                rows,
            ),
            "",
            "![label efficiency](figures/label_efficiency.png)",
        ]
    )


LEFT_OUT = """## Deviations from the paper's protocol, and what is left out

* **Splits**: by episode everywhere (the paper split Table I's rows inside episodes, SPEC 5.12), seeded and the same
  test episodes for every model of the paper setting; validation and test are not swapped (5.3).
* **Recipe**: Table III runs the study recipe (fewer epochs, cosine decay, larger flat batches) so that 12 configs ×
  runs fit the time budget; the paper's own recipe runs on MLP_Deep beside it (the headline states both, and
  the study recipe with Table II's MAE loss).
* **Gradient boosting** is HistGradientBoostingRegressor (per joint), the **RBF SVR** is fitted on a row subsample
  (stated in Table I), **SVR (linear)** is LinearSVR on standardised inputs: the paper gave no SVR numbers.
* **Runs**: the fidelity part, the observation sweep and the scale curve use fewer runs than the tables (stated in
  each); CPU percentages (the paper's "25 % less CPU") are not reproduced: on one thread every controller is at
  ~100 % of a core while it decides, which says nothing (the evaluation JSON keeps `cpu_percent`).
* **Latency**: batch 1, one thread, one process, the same states for every implementation, blocks rotated
  (not the paper's process pool).
"""

NOTES = """## How this was run, and how to run it bigger

* Every (config, seed) training is a Ray Tune trial (`tune.with_resources`: one CPU per trial, the trial's
  closed-loop evaluator runs one worker inside it, so trials never oversubscribe the machine) that runs
  `mpc-clone fit` through `cli_main` and logs its own MLflow run through the project's logger (tags
  `mlflow.parentRunId`, `study_key`); the scikit-learn baselines, DAgger and the composed policy are trials too.
  Per-epoch metrics go to Tune from a Lightning callback (`ray.tune.report`).
* Trials stay in the driver's working directory (`RAY_CHDIR_TO_TRIAL_DIR=0`) and get absolute paths only (data,
  checkpoints, `sqlite:////abs/...`): a relative `sqlite:///mlruns/...` would otherwise land in a trial folder.
* SQLite takes one writer at a time: on one machine the study bounds concurrent trials (at most 4, the CPUs by
  default) and retries on a lock. On a cluster, start a tracking server with a database backend and point the
  study at it, with the project installed on every node:

  ```bash
  mlflow server --backend-store-uri postgresql://USER@DBHOST/mlflow --artifacts-destination s3://BUCKET/mlflow \\
      --host 0.0.0.0 --port 5000
  ray start --head            # then `ray start --address HEAD:6379` on each worker node
  mpc-clone study --address HEAD:6379 --tracking-uri http://MLFLOW_HOST:5000 --runs 10
  ```

  (`--max-concurrent` then defaults to the cluster's CPUs; the expert's cached evaluation is per node.)
* `--resume` continues a killed study from its work directory: Tune's `Tuner.restore` re-runs unfinished and
  errored trials, and each trial first looks for a finished MLflow child run of its key (`study_done`): a finished
  trial is never run twice, a killed attempt's run is deleted before its trial runs again.
* `generate --backend ray --out DIR [--address A] [--tasks N] [--resume]` splits the episodes into N Ray tasks,
  each writing one shard with `generate(shard=(i, N))` and its own expert; the per-step arrays equal a local run's
  of the same seed (tested), and `mpc-clone check DIR` reads the directory as one dataset.
"""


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
    out = s.out_dir
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    recs = records(s.uri, s.experiment_name, parent)
    parts = set(s.parts)
    arch_text, fig7 = section_architectures(recs, s) if parts & {"architectures", "online", "loss"} else ("", None)
    if fig7 and fig7["labels"]:
        fg.bars(
            figdir / "fig7_architectures.png",
            fig7["labels"],
            fig7["means"],
            fig7["errs"],
            "Fig. 7: test MSE per config (mean ± std over runs)",
            "test MSE (N·m)²",
            fig7["paper"],
            log=True,
        )
    sections = []
    if "baselines" in parts:
        sections.append(section_baselines(recs, select(recs, "arch", "mlp_deep", "cartesian")))
    if "loss" in parts:
        sections.append(section_loss(recs))
    if "architectures" in parts:
        sections.append(arch_text)
    if "scale" in parts:
        sections.append(section_scale(recs, figdir))
    if parts & {"online", "architectures", "baselines"}:
        sections.append(section_online(recs, experts, s, figdir))
    if "latency" in parts:
        sections.append(section_latency(latency, figdir))
    if "fidelity" in parts:
        sections.append(section_fidelity(recs, experts, s, figdir))
    b = s.plan_budget
    head = [
        "# Results: the paper's study, regenerated",
        "",
        f"Written by `{s.command or 'mpc-clone study'}` (code at commit {_commit()}) on {_machine()}.",
        "",
        f"**Wall time: {elapsed / 60:.1f} min**"
        + (f" (in {segments} segments: the study was resumed {segments - 1} times)" if segments > 1 else "")
        + f" for parts {', '.join(s.parts)} with {s.n_runs} runs per config"
        f" ({'quick budget' if s.quick else 'full budget'}); trials on Ray Tune, a local Ray sized to the machine,"
        f" one CPU per trial. MLflow: experiment `{s.experiment_name}`, parent run `{parent}` (every training and"
        f" evaluation is a child run): `mlflow ui --backend-store-uri {s.uri} --host 127.0.0.1`.",
        "",
        "Datasets (generated on Ray, `generate --backend ray`): "
        + ", ".join(f"`{k}` {v}" for k, v in data.items())
        + f". Budget: {json.dumps({k: v for k, v in b.__dict__.items()})}.",
    ]
    trial_s = sum(r.get("trial_seconds", 0.0) for r in recs if math.isfinite(r.get("trial_seconds", 0.0)))
    scaled = sum(
        r.get("trial_seconds", 0.0)
        for r in recs
        if r.group in ("arch", "loss", "baseline") and math.isfinite(r.get("trial_seconds", 0.0))
    )
    if recs and s.n_runs < 5:
        # the extra CPU-minutes spread over the trials that run at once (not the machine's CPUs)
        extra = scaled * (5 / s.n_runs - 1) / max(1, concurrent or os.cpu_count() or 1) / 60
        head += [
            f"Trials took {trial_s / 60:.0f} CPU-minutes in all. With the default `--runs 5`, the run-proportional"
            f" trials (Tables I-III: {scaled / 60:.0f} CPU-minutes here) grow by 5/{s.n_runs}: about"
            f" {elapsed / 60 + extra:.0f} min of wall time on this machine (measured per-trial times, extrapolated)."
        ]
    if failed:
        head += ["", f"**Failed trials ({len(failed)}):** {', '.join(failed)} (their rows are missing or partial)."]
    text = "\n\n".join([*[h for h in head if h], *[x for x in sections if x], LEFT_OUT.strip(), NOTES.strip()]) + "\n"
    (out / "RESULTS.md").write_text(text)
    console.print(f"wrote {out / 'RESULTS.md'} and {len(list(figdir.glob('*.png')))} figures in {figdir}")
    return text
