"""Fig. 9: per-decision latency of both MPCs and the exported policy (``study/latency.json``)."""

from __future__ import annotations

from typing import Any

from mpc_clone import paper
from mpc_clone.workflows.study.report.fmt import num, table


def markdown(lat: dict[str, Any] | None) -> str:
    """``lat``: what :func:`mpc_clone.workflows.study.latency.latency_samples` returned."""
    if not lat:
        return ""
    rows = [
        [r["label"], num(r["p50"], 4), num(r["p95"], 4), num(r["p99"], 4), num(r["mean"], 4), num(r["std"], 4)]
        for r in lat["rows"].values()
    ]
    pm, fast = lat["rows"]["paper_mpc"], lat["rows"]["fast_mpc"]
    best = min(("numpy", "onnx", "torchscript"), key=lambda k: lat["rows"][k]["p50"])
    top = lat["rows"][best]
    mpc, mlp = paper.EXPERT.latency_mean_us, paper.MLP_DEEP.latency_mean_us
    return "\n".join(
        [
            "## Fig. 9: per-decision latency distributions",
            "",
            f"{lat['decisions']} decisions per implementation on the states of real expert episodes (validation"
            f" seed), in blocks of {lat.get('block', 1)} decisions per implementation, rotated, in one process on one"
            " thread, batch 1, `perf_counter`, garbage collector off (as `mpc-clone benchmark latency`). The"
            " policy is MLP_Deep (run 0 of Table III), exported.",
            "",
            table(["implementation", "p50 µs", "p95 µs", "p99 µs", "mean µs", "std µs"], rows),
            "",
            f"Paper: MPC {mpc:.0f} ± {paper.LATENCY_STD_US['expert']:.0f} µs, MLP_Deep {mlp:.0f}"
            f" ± {paper.LATENCY_STD_US['mlp_deep']:.0f} µs ({mpc / mlp:.0f}×). Here the paper's MPC formulation takes"
            f" {num(pm['mean'], 4)} µs on average, our fast MPC (the expert) {num(fast['mean'], 4)} µs, the fastest"
            f" export ({best}) {num(top['mean'], 3)} µs: {pm['p50'] / top['p50']:.0f}× the paper's MPC and"
            f" {fast['p50'] / top['p50']:.0f}× our expert's at p50. The paper timed with `time.time()`, the MPC"
            " sequentially and the networks in a process pool with unlimited threads (SPEC 5.10).",
            "",
            "![Fig. 9](figures/fig9_latency.png)",
        ]
    )
