"""The study report's sections on small hand-made records (no Ray, no MLflow: the reader of MLflow's
runs is tested on stand-ins), numbers asserted in the Markdown; every rate interval inside [0, 100] %.
The sections through a real study and its figures: tests/test_study.py."""

from __future__ import annotations

import json
import re
from itertools import product

import pytest

from mpc_clone import paper
from mpc_clone.workflows.study.collect import Record
from mpc_clone.workflows.study.report import (
    document,
    fidelity,
    fig5,
    fig8,
    fig9,
    headline,
    provenance,
    table1,
    table2,
    table3,
)
from mpc_clone.workflows.study.report.fmt import rate, run_range
from mpc_clone.workflows.study.report.stats import Rate, pooled, summary_rate, wilson
from mpc_clone.workflows.study.settings import ARCHITECTURES, PARTS, Budget

B = Budget(eval_big=50, eval_small=20, eval_fidelity=30)
TOLS = ("0.005", "0.01", "0.02", "0.03", "0.05")


def rec(key: str, metrics: dict[str, float], episodes: int | None = None, tags=None, texts=None) -> Record:
    group, model, variant = key.split("/")[:3]
    seed = int(key.rsplit("/s", 1)[1])
    return Record(key, group, model, variant, seed, f"run-{key}", dict(metrics), tags or {}, episodes, texts or {})


def ev(n: int, counts: dict[str, int], final_m: float = 0.01) -> dict[str, float]:
    """Closed-loop metrics of ``n`` episodes: ``counts`` successes per metric (``success0.02``, ...)."""
    return {f"eval/{k}": v / n for k, v in counts.items()} | {"eval/mean_final_error_m": final_m}


def expert_summary(n: int, rate_: float = 1.0) -> dict:
    tiers = {t: rate_ for t in ("0.01", "0.02", "0.03", "0.05")}
    return {
        "episodes": n,
        "success_rate": tiers,
        "first_passage_rate": tiers,
        "paper_success_rate": tiers,
        "mean_final_error_m": 0.0055,
    }


# ---------------------------------------------------------------------- statistics
def test_wilson_interval_and_pooled_rates():
    # reference values of the two-sided 95 % Wilson score interval
    for (k, n), (lo, hi) in {
        (5, 10): (0.23659, 0.76341),
        (0, 10): (0.0, 0.27753),
        (10, 10): (0.72247, 1.0),
        (70, 100): (0.60415, 0.78105),
    }.items():
        assert wilson(k, n) == pytest.approx((lo, hi), abs=1e-5)
    with pytest.raises(ValueError, match="successes"):
        wilson(3, 2)
    recs = [
        rec("arch/m/cartesian/s0", ev(50, {"success0.02": 30}), 50),
        rec("arch/m/cartesian/s1", ev(50, {"success0.02": 40}), 50),
    ]
    r = pooled(recs, "eval/success0.02")
    assert (r.successes, r.episodes, r.runs, r.value) == (70, 100, 2, 0.7)
    assert r.spread() == (0.6, 0.8) and r.interval() == pytest.approx(wilson(70, 100))
    assert rate(r) == "70.0 [60.4, 78.1]" and run_range(r) == "60.0–80.0"
    # an unknown count: the mean of the runs, no interval
    r = pooled([recs[0], rec("arch/m/cartesian/s1", ev(50, {"success0.02": 40}))], "eval/success0.02")
    assert r.interval() is None and r.value == pytest.approx(0.7) and rate(r) == "70.0"
    # runs without the metric are left out; no runs at all
    assert pooled([*recs, rec("arch/m/cartesian/s2", {})], "eval/success0.02").episodes == 100
    assert rate(pooled([], "eval/success0.02")) == "—" and run_range(Rate()) == "—"
    s = summary_rate(expert_summary(500), "success_rate", "0.02")
    assert (s.successes, s.episodes) == (500, 500) and rate(s) == "100.0 [99.2, 100.0]"
    assert summary_rate({"episodes": 5}, "paper_success_rate", "0.02").runs == 0


# ---------------------------------------------------------------------- every rate interval in [0, 100]
def _all_records(n: int | None, runs: int, frac: float) -> list[Record]:
    """Every group a section reads, every rate metric at ``frac`` of ``n`` episodes."""
    k = round(frac * (n or 1))
    counts = {f"{m}{t}": k for m, t in product(("success", "first_passage", "paper_success"), TOLS)}
    base = ev(n or 1, counts) | {"test/mse": 0.5, "test/mae": 0.2, "data/train_samples": 1000.0}
    out = []
    for s in range(runs):
        out += [rec(f"arch/{m}/cartesian/s{s}", base, n) for m in ARCHITECTURES]
        out += [rec(f"recipe/mlp_deep/paper-recipe/s{s}", base, n)]
        out += [rec(f"loss/{m}/cartesian-mae/s{s}", base, n) for m in ("mlp_deep", "gru_deep")]
        out += [rec(f"baseline/{m}/cartesian/s{s}", base, n) for m in ("ridge", "mlp_regressor", "svr_rbf")]
    out += [rec(f"obs/mlp_deep/{o}/s0", base, n) for o in ("joint_error", "cartesian_error")]
    out += [rec("fid/bc/joint_error/f1/s0", base, n), rec("fid/dagger/cartesian_error/f1/s0", base, n)]
    return out


def _rate_cells(markdown: str) -> list[str]:
    """The cells of every table column of a rate (a header "... cm %")."""
    cells, header = [], None
    for line in markdown.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        row = [c.strip() for c in line.strip("|").split("|")]
        if header is None:
            header = row
        elif not set(line) <= set("|-"):
            cells += [c for h, c in zip(header, row, strict=True) if "cm %" in h]
    return cells


@pytest.mark.parametrize(
    ("n", "runs", "frac"),
    [(20, 1, 0.0), (20, 1, 1.0), (20, 2, 0.0), (20, 2, 1.0), (1, 1, 0.0), (1, 2, 1.0), (None, 2, 1.0)],
)
def test_every_rate_and_interval_stays_inside_0_100(n, runs, frac):
    recs = _all_records(n, runs, frac)
    ex = expert_summary(n or 1, frac)
    text = "\n\n".join(
        [
            table1.markdown(recs),
            table2.markdown(recs),
            table3.markdown(recs, B),
            fig8.markdown(recs, ex, B, headline.markdown(recs, B)),
            fidelity.markdown(recs, ex, B),
        ]
    )
    intervals = re.findall(r"(\d+\.\d) \[(-?\d+\.\d), (\d+\.\d)\]", text)
    assert (len(intervals) > 50) == (n is not None)  # no counts, no intervals
    for value, lo, hi in intervals:
        assert 0.0 <= float(lo) <= float(value) <= float(hi) <= 100.0, (value, lo, hi)
    cells = _rate_cells(text)
    assert len(cells) > 100
    for cell in cells:
        assert "±" not in cell, cell
        assert all(0.0 <= float(x) <= 100.0 for x in re.findall(r"-?\d+\.\d+|-?\d+", cell)), cell
    assert "Wilson" in text
    gru = headline.markdown(recs, B).split("GRU_Deep, evaluated statefully")[1]
    assert f"{100 * frac:.1f}" + (" [" if n else " %") in gru


# ---------------------------------------------------------------------- one test per section
def test_table1_baselines_beside_the_paper():
    recs = [
        rec(
            "baseline/ridge/cartesian/s0",
            {"test/mse": 1.0, "test/mae": 0.5, "data/train_samples": 35000.0}
            | ev(20, {"success0.02": 6, "paper_success0.02": 10, "paper_success0.05": 20}),
            20,
        ),
        rec(
            "baseline/ridge/cartesian/s1",
            {"test/mse": 3.0, "test/mae": 0.5, "data/train_samples": 35000.0}
            | ev(20, {"success0.02": 10, "paper_success0.02": 10, "paper_success0.05": 20}),
            20,
        ),
        rec("arch/mlp_deep/cartesian/s0", {"test/mse": 0.1} | ev(50, {"success0.02": 50}), 50),
    ]
    md = table1.markdown(recs)
    p = paper.TABLE_I["ridge"]
    # MSE: mean 2, t(0.975, 1) * sd / sqrt(2) = 12.7; success pooled 16 / 40
    row = next(line for line in md.splitlines() if line.startswith("| Ridge |"))
    assert row.startswith(f"| Ridge | 2 ± 13 | {p.mse} ± {p.mse_spread} | 0.5 ± 0 | {p.mae} ± {p.mae_spread} |")
    assert row.endswith("| 40.0 [26.3, 55.4] | 50.0 [35.2, 64.8] | 100.0 [91.2, 100.0] | 2 |")
    ours = next(line for line in md.splitlines() if line.startswith("| ours: MLP_Deep"))
    assert f"| 0.1 | {paper.TABLE_III_MSE['mlp_deep']:g} |" in ours and "| 100.0 [92.9, 100.0] |" in ours
    assert "Training rows per run: [35000]" in md and "SVR (RBF)" not in md


def test_table2_loss_rows_and_the_spread_between_runs():
    recs = [
        rec(f"arch/mlp_deep/cartesian/s{s}", {"test/mse": m} | ev(20, {"success0.02": k}), 20)
        for s, (m, k) in enumerate(((0.1, 6), (0.3, 10)))
    ]
    recs += [rec("loss/mlp_deep/cartesian-mae/s0", {"test/mse": 0.2} | ev(20, {"success0.02": 20}), 20)]
    md = table2.markdown(recs)
    mse = next(line for line in md.splitlines() if line.startswith("| MLP_mse |"))
    p = paper.TABLE_II[("mlp", "mse")]
    assert mse.startswith(f"| MLP_mse | 0.2 ± 0.14 | {p.mse} ± {p.mse_spread} |")
    assert mse.endswith("| 40.0 [26.3, 55.4] | — | — | 30.0–50.0 | 2 |")
    assert "| MLP_mae | 0.2 |" in md and "| 100.0 [83.9, 100.0] | — | — | 100.0 | 1 |" in md
    assert "| GRU_mse | — |" in md and md.count("| 0 |") == 2  # no GRU runs


def test_table3_configs_recipe_observations_and_fig7():
    recs = [
        rec(
            f"arch/mlp_deep/cartesian/s{s}",
            {"test/mse": m, "trial_seconds": 60.0}
            | ev(50, {"success0.02": k, "first_passage0.02": 50, "success0.01": 0}, final_m=0.02),
            50,
        )
        for s, (m, k) in enumerate(((0.1, 20), (0.2, 30)))
    ]
    recs += [rec("arch/gru_shallow/cartesian/s0", {"test/mse": 5.34} | ev(20, {"success0.02": 0}), 20)]
    recs += [
        rec(
            "recipe/mlp_deep/paper-recipe/s0",
            {"test/mse": 0.05, "trial_seconds": 300.0} | ev(50, {"success0.02": 5}),
            50,
        )
    ]
    recs += [
        rec("obs/mlp_deep/joint_error/s0", {"test/mse": 0.001} | ev(20, {"success0.01": 20, "success0.02": 20}), 20)
    ]
    md = table3.markdown(recs, B)
    rows: dict[str, str] = {}
    for line in md.splitlines():  # the first row of each config: Table III's
        if line.startswith("| "):
            rows.setdefault(line.split(" | ")[0][2:], line)
    assert rows["MLP_Deep"].startswith(
        "| MLP_Deep | 0.15 ± 0.071 | 0.064 | 2.3× | 50.0 [40.4, 59.6] | 100.0 [96.3, 100.0] |"
    )
    assert rows["MLP_Deep"].endswith("| 40.0–60.0 | 2 | 2 |")
    assert rows["GRU_Shallow"].startswith(
        f"| GRU_Shallow | 5.34 | {paper.TABLE_III_MSE['gru_shallow']:g} | 2× | 0.0 [0.0, 16.1] |"
    )
    # the recipe table: the study recipe on as many seeds as the paper recipe ran
    assert f"| study recipe | {B.epochs} | 0.1 | 40.0 [27.6, 53.8] |" in md
    assert f"| paper recipe | {B.paper_epochs} | 0.05 | 10.0 [4.3, 21.4] |" in md and "| 300 | 1 |" in md
    # the observation sweep: the cartesian row is Table III's first runs (obs_runs = 1)
    assert "| MLP_Deep | cartesian | 0.1 | 0.0 [0.0, 7.1] | 40.0 [27.6, 53.8] |" in md
    assert "| MLP_Deep | joint_error | 0.001 | 100.0 [83.9, 100.0] | 100.0 [83.9, 100.0] |" in md
    bars = table3.fig7(recs)
    assert bars["labels"] == ["MLP_Deep", "GRU_Shallow"] and bars["means"] == pytest.approx([0.15, 5.34])
    assert bars["paper"] == {0: paper.TABLE_III_MSE["mlp_deep"], 1: paper.TABLE_III_MSE["gru_shallow"]}


def test_fig5_scale_curves():
    recs = [
        rec(f"scale/mlp_deep/n{n}/s{s}", {"data/train_samples": float(n), "test/mse": m})
        for n, s, m in ((1000, 0, 2.0), (1000, 1, 4.0), (5000, 0, 1.0))
    ]
    recs += [rec("scale/svr_rbf/n1000/s0", {"data/train_samples": 1000.0, "test/mse": 7.5})]
    assert fig5.curves(recs)["our MLP_Deep (Lightning)"][:2] == ([1000, 5000], [3.0, 1.0])
    md = fig5.markdown(recs)
    assert "| our MLP_Deep (Lightning) | 1000: 3, 5000: 1 |" in md and "| SVR (RBF) | 1000: 7.5 |" in md
    assert "MLPRegressor" not in md.split("|---|---|")[1] and fig5.markdown([]) == ""


def test_fig8_rows_expert_and_bars():
    recs = [
        rec(f"arch/mlp_deep/cartesian/s{s}", ev(50, {"success0.02": k, "paper_success0.02": 50}), 50)
        for s, k in enumerate((10, 30))
    ]
    recs += [rec("baseline/mlp_regressor/cartesian/s0", ev(50, {"success0.02": 0}), 50)]
    md = fig8.markdown(recs, expert_summary(50), B, "HEADLINE")
    rows = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| controller")]
    assert [r.split(" | ")[0][2:] for r in rows] == ["MPC expert", "MLP_Deep", "MLP Regressor"]
    ref = paper.MLP_DEEP.success
    assert rows[1].startswith("| MLP_Deep | 50 | 40.0 [30.9, 49.8] | — |")
    assert f"| 100.0 [96.3, 100.0] | — | — | 20.0–60.0 | 100.0–100.0 | 1 | 2 | {100 * ref['0.02']:.1f} /" in rows[1]
    assert rows[0].startswith("| MPC expert | 50 | 100.0 [92.9, 100.0] |") and "| 0.55 | 1 |" in rows[0]
    assert md.index("HEADLINE") > md.index(rows[-1]) and "Wilson" in md
    bars = fig8.bars(recs, expert_summary(50))
    assert [b[0] for b in bars] == ["expert", "MLP_Deep", "MLP Regressor"]
    assert bars[1][1][0] == 0.4 and bars[1][2][0] == pytest.approx(wilson(40, 100))
    assert fig8.markdown([], None, B).count("\n| ") == 1  # the header only


def _mlp(group: str, variant: str, n: int, p2: int, p5: int, runs: int = 2) -> list[Record]:
    counts = {"paper_success0.02": p2, "paper_success0.05": p5, "success0.02": p2 // 2, "success0.05": p5 // 2}
    return [rec(f"{group}/mlp_deep/{variant}/s{s}", ev(n, counts), n) for s in range(runs)]


def test_headline_verdicts_against_the_paper():
    ref = paper.MLP_DEEP.success
    paper_text = f"(paper: {100 * ref['0.02']:g} % and {100 * ref['0.05']:g} %)"
    # 490 / 500 at 2 and 5 cm: above the paper with both intervals
    md = headline.markdown(_mlp("arch", "cartesian", 500, 490, 495), B)
    assert "MLP_Deep with the study recipe:** 98.0 [96.9, 98.7] % at 2 cm and 99.0 [98.2, 99.5] % at 5 cm" in md
    assert "over 2 runs of 500 targets (1000 episodes pooled), per run 98.0–98.0 % at 2 cm" in md
    assert paper_text in md and "it beats both, with both 95 % intervals above the paper's values" in md
    # above the paper on the pooled rates, but 5 of 6 episodes cannot certify it
    md = headline.markdown(_mlp("loss", "cartesian-mae", 3, 2, 3, runs=2), B)
    assert "it beats both on the pooled rates, but not with both 95 % intervals" in md
    # the paper recipe below the paper at 5 cm; its epochs from the budget
    md = headline.markdown(_mlp("recipe", "paper-recipe", 100, 70, 80), B)
    assert f"configs/recipes/paper.yaml, {B.paper_epochs} epochs" in md and "it does NOT beat both" in md
    both = headline.markdown(_mlp("recipe", "paper-recipe", 100, 70, 80) + _mlp("arch", "cartesian", 100, 70, 90), B)
    assert "Our reading of the loss gap" in both and "Our reading" not in md
    gru = headline.markdown(
        [rec("arch/gru_deep/cartesian/s0", ev(20, {"success0.02": 1, "paper_success0.02": 4}), 20)], B
    )
    assert gru.strip().startswith("GRU_Deep, evaluated statefully") and "5.0 [0.9, 23.6] % at 2 cm (final)" in gru
    assert f"≈ {100 * paper.GRU.mean_final_error_m:g} cm" in gru and headline.markdown([], B) == ""


def test_fig9_latency_beside_the_paper():
    rows = {
        k: {"label": k, "p50": p, "p95": p, "p99": p, "mean": p, "std": 1.0, "samples_us": [p]}
        for k, p in (("paper_mpc", 1000.0), ("fast_mpc", 100.0), ("numpy", 5.0), ("onnx", 10.0), ("torchscript", 20.0))
    }
    md = fig9.markdown({"decisions": 3000, "block": 1000, "rows": rows})
    mpc, mlp = paper.EXPERT.latency_mean_us, paper.MLP_DEEP.latency_mean_us
    assert f"Paper: MPC {mpc:.0f} ± {paper.LATENCY_STD_US['expert']:.0f} µs, MLP_Deep {mlp:.0f} ±" in md
    assert f"{paper.LATENCY_STD_US['mlp_deep']:.0f} µs ({mpc / mlp:.0f}×)" in md
    assert "the fastest export (numpy) 5 µs: 200× the paper's MPC and 20× our expert's at p50" in md
    assert "| paper_mpc | 1000 | 1000 | 1000 | 1000 | 1 |" in md and fig9.markdown(None) == ""


def test_fidelity_rows_and_label_efficiency():
    curve = [{"round": 0, "labels": 100, "eval/success0.01": 0.5}, {"round": 1, "labels": 150, "eval/success0.01": 0.9}]
    recs = [
        rec(
            "fid/bc/joint_error/f0.25/s0",
            {"data/train_samples": 250.0} | ev(30, {"success0.01": 3}),
            30,
            {"fraction": "0.25"},
        ),
        rec("fid/bc/joint_error/f1/s0", {"data/train_samples": 1000.0} | ev(30, {"success0.01": 30}), 30),
        rec(
            "fid/dagger/cartesian_error/f1/s0",
            {"data/train_samples": 150.0} | ev(30, {"success0.01": 27}),
            30,
            texts={fidelity.CURVE: json.dumps(curve)},
        ),
        rec(
            "fid/compose/joint_error/f1/s0",
            {"data/train_samples": 1000.0, "ik/solves": 500.0} | ev(30, {"success0.01": 29}),
            30,
        ),
    ]
    md = fidelity.markdown(recs, expert_summary(30), B)
    rows = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| policy")]
    assert [r.split(" | ")[0][2:] for r in rows] == [
        "MPC expert (the labeller)",
        "BC (plain expert data), 0.25 of the data",
        "BC (plain expert data)",
        "DAgger (selected round)",
        "composed: learned IK + DART joint_error",
    ]
    assert rows[1].startswith("| BC (plain expert data), 0.25 of the data | joint_error | 250 | — | 10.0 [3.5, 25.6] |")
    assert rows[4].startswith(
        "| composed: learned IK + DART joint_error | joint_error | 1000 | 500 | 96.7 [83.3, 99.4] |"
    )
    assert rows[0].startswith("| MPC expert (the labeller) | — | — | — | 100.0 [88.6, 100.0] |")
    series = fidelity.series(recs)
    assert [p[0] for p in series["BC"]] == [250.0, 1000.0] and series["composed (+ IK solves)"][0][0] == 1500.0
    assert series["DAgger (cartesian_error, per round)"][1][:2] == (150, 0.9)
    assert fidelity.expert_rates(expert_summary(30, 0.5)) == {"1 cm": 0.5, "2 cm": 0.5}
    assert fidelity.markdown([r for r in recs if r.group != "fid"], None, B) == ""


def _provenance(runs: int, **kw) -> provenance.Provenance:
    fields = dict(
        command="mpc-clone study --runs 2",
        commit="abc1234",
        machine="a test machine",
        elapsed_s=1800.0,
        segments=1,
        parts=("architectures",),
        runs=runs,
        quick=False,
        experiment="study",
        parent="p0",
        uri="sqlite:////tmp/x.db",
        data={"paper": "/d/paper"},
        budget={"epochs": 15},
        concurrent=2,
    )
    return provenance.Provenance(**(fields | kw))


def test_provenance_head_and_the_runs_5_estimate():
    recs = [rec(f"arch/m/cartesian/s{s}", {"trial_seconds": 600.0}) for s in range(2)]
    recs += [rec("fid/bc/joint_error/f1/s0", {"trial_seconds": 300.0})]
    head = "\n\n".join(provenance.header(_provenance(2, segments=3, failed=("arch/x/s1",)), recs))
    assert "Written by `mpc-clone study --runs 2` (code at commit abc1234) on a test machine." in head
    assert "**Wall time: 30.0 min** (in 3 segments: the study was resumed 2 times)" in head
    assert 'Budget: {"epochs": 15}.' in head and "**Failed trials (1):** arch/x/s1" in head
    # 20 CPU-minutes of run-proportional trials grow by 5/2 over 2 trials at once: 30 + 20 * 1.5 / 2 = 45 min
    assert "Trials took 25 CPU-minutes in all" in head and "(Tables I-III: 20 CPU-minutes here) grow by 5/2" in head
    assert "about 45 min of wall time" in head
    assert not any("CPU-minutes" in h for h in provenance.header(_provenance(5), recs))


def test_the_document_in_order():
    recs = _all_records(20, 2, 0.5)
    experts = {"paper": {B.eval_big: expert_summary(B.eval_big)}}
    text = document.render(_provenance(2), recs, {"architectures", "loss"}, B, experts, None)
    order = [
        "# Results",
        "**How to read the numbers.**",
        "## Table II",
        "## Table III",
        "## Fig. 8",
        "## Deviations",
        "## How this was run",
    ]
    assert [text.index(h) for h in order] == sorted(text.index(h) for h in order)
    assert "## Table I:" not in text and "## Fig. 9" not in text and "## Fidelity" not in text
    assert "| MPC expert | 50 | 100.0 [92.9, 100.0] |" in text and text.endswith("one dataset.\n")
    everything = document.render(_provenance(2), recs, set(PARTS), B, experts, None)
    assert "## Table I:" in everything and "## Fidelity" in everything and "## Fig. 9" not in everything  # no latency


def test_records_from_the_study_runs(monkeypatch):
    """The MLflow boundary, on stand-ins of MLflow's runs: finished runs only, one record per key,
    the episodes from the metric or else from the run's evaluation JSON, the DAgger curve as a text."""
    from types import SimpleNamespace

    from mpc_clone.workflows.study import collect

    tr = collect.tr  # the tracking module the reader uses

    def run(rid: str, key: str, metrics: dict, done: bool = True):
        tags = {tr.KEY: key} | ({tr.DONE: "1"} if done else {})
        return SimpleNamespace(info=SimpleNamespace(run_id=rid), data=SimpleNamespace(tags=tags, metrics=metrics))

    runs = [
        run("r1", "arch/mlp_deep/cartesian/s1", {"eval/success0.02": 0.5, "eval/episodes": 40.0}),
        run("r2", "baseline/ridge/cartesian/s0", {"eval/success0.02": 0.25}),
        run("r3", "fid/dagger/cartesian_error/f1/s0", {"test/mse": 1.0}),
        run("r4", "arch/mlp_small/cartesian/s0", {"eval/success0.02": 1.0}, done=False),  # killed mid-way
        run("r5", "arch/mlp_deep/cartesian/s1", {"eval/success0.02": 0.9}),  # a duplicate: the first one counts
        run("r6", "baseline/knn/cartesian/s0", {"eval/success0.02": 0.1}),  # no count anywhere
    ]
    texts = {
        ("r2", "eval/policy.json"): json.dumps({"episodes": 20, "per_episode": []}),
        ("r3", "study/dagger_curve.json"): "[]",
    }
    asked = []
    monkeypatch.setattr(tr, "children", lambda uri, experiment, parent: runs)
    monkeypatch.setattr(
        tr, "artifact_text", lambda rid, path, uri: asked.append((rid, path)) or texts.get((rid, path))
    )
    got = {r.key: r for r in collect.records("sqlite:///x.db", "e", "p")}
    assert sorted(got) == [
        "arch/mlp_deep/cartesian/s1",
        "baseline/knn/cartesian/s0",
        "baseline/ridge/cartesian/s0",
        "fid/dagger/cartesian_error/f1/s0",
    ]
    deep = got["arch/mlp_deep/cartesian/s1"]
    assert (deep.run_id, deep.group, deep.model, deep.variant, deep.seed, deep.episodes) == (
        "r1",
        "arch",
        "mlp_deep",
        "cartesian",
        1,
        40,
    )
    assert got["baseline/ridge/cartesian/s0"].episodes == 20 and got["baseline/knn/cartesian/s0"].episodes is None
    dagger = got["fid/dagger/cartesian_error/f1/s0"]
    assert dagger.episodes is None and dagger.texts == {"study/dagger_curve.json": "[]"}
    # the evaluation JSON is read only where the metric is missing, never for a run without closed loop
    assert sorted(asked) == [("r2", "eval/policy.json"), ("r3", "study/dagger_curve.json"), ("r6", "eval/policy.json")]


def _track_expert(segments: int | None = None) -> dict:
    track = {
        "transient_steps": 0 if segments else 50,
        "rmse_m": {"mean": 0.004},
        "max_error_m": {"mean": 0.006},
        "time_within": {"0.005": 0.8, "0.01": 1.0},
        "torque_limit_steps": 2,
    }
    if segments:
        track |= {"segments": segments, "settle_rate": {"0.01": 0.9}}
    return {"episodes": 10, "tracking": track}


def _track_rec(model: str, seed: int, rmse: float, mx: float, settle: float | None = None, segments: int = 20):
    metrics = {
        "eval/tracking_rmse_m": rmse,
        "eval/tracking_max_error_m": mx,
        "eval/time_within0.005": 0.5,
        "eval/time_within0.01": 0.9,
        "eval/torque_limit_steps": float(seed),
        "eval/cost_ratio_median": 1.01,
    }
    if settle is not None:
        metrics |= {"eval/settle0.01": settle, "eval/segments": float(segments)}
    return rec(f"track/{model}/joint_track/s{seed}", metrics, 10)


def test_tracking_rows_ratios_to_the_expert_and_settle_rates_pooled_over_segments():
    from mpc_clone.workflows.study.report import tracking

    recs = [_track_rec("mlp_deep", 0, 0.0040, 0.0066), _track_rec("mlp_deep", 1, 0.0044, 0.0072)]
    recs += [_track_rec("gru_deep", 0, 0.008, 0.012)]
    md = tracking.markdown(recs, _track_expert(), B, "circle", ("mlp_deep", "win5_mlp_deep", "gru_deep"))
    rows = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| controller")]
    assert rows[0] == "| MPC expert (the labeller) | — | 4 | 1 | 6 | 1 | 80.0 | 100.0 | 2 | 1 |"
    # the mean over runs ± their std, its ratio to the expert's, in brackets the lowest-highest run
    assert rows[1].startswith(
        "| MLP_Deep | 2 | 4.2 ± 0.28 | 1.05 (1–1.1) | 6.9 ± 0.42 | 1.15 (1.1–1.2) | 50.0 | 90.0 | 0–1 |"
    )
    assert rows[2].startswith("| GRU_Deep | 1 | 8 | 2 | 12 | 2 |") and len(rows) == 3  # no Win5 runs: no row
    assert "after the first 50 steps" in md and "settled" not in md.split("| controller")[1]
    assert [b[0] for b in tracking.bars(recs, _track_expert(), ("mlp_deep", "gru_deep"))] == [
        "expert", "MLP_Deep", "GRU_Deep"
    ]  # fmt: skip
    # a held task: the settle rate pooled over the runs' segments, Wilson interval, ratio to the expert's
    held = [_track_rec("mlp_deep", 0, 0.004, 0.006, 0.85, 20), _track_rec("mlp_deep", 1, 0.004, 0.006, 0.95, 20)]
    md = tracking.markdown(held, _track_expert(segments=20), B, "jump", ("mlp_deep",))
    rows = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| controller")]
    assert rows[0].endswith("| 90.0 [69.9, 97.2] | 1 |")  # 18 of 20 segments
    assert rows[1].endswith("| 90.0 [76.9, 96.0] | 1 |")  # 36 of 40
    assert tracking.markdown([], None, B, "circle", ("mlp_deep",)) == ""


def test_a_tracking_document_has_no_paper_sections():
    from mpc_clone.workflows.study.report import document

    recs = [_track_rec("mlp_deep", 0, 0.004, 0.006)]
    b = Budget(eval_track=10)
    text = document.render(
        _provenance(1, task="circle", parts=("tracking",)), recs, {"tracking"}, b, {"track": {10: _track_expert()}},
        None, ("mlp_deep",),
    )  # fmt: skip
    assert text.startswith("# Results: the tracking study, circle")
    order = ["**How to read the numbers.** A tracking study", "## Tracking: circle", "## How this was run"]
    assert [text.index(h) for h in order] == sorted(text.index(h) for h in order)
    assert "## Deviations" not in text and "## Table" not in text and "(every trial:" in text
