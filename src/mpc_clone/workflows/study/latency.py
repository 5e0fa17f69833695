"""Fig. 9: per-decision latency *distributions*, measured as ``benchmark latency`` measures them
(one process, one thread, batch 1, round robin on the states of real expert episodes of the
validation seed), keeping every sample instead of only the percentiles."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.workflows.benchmark_latency import ROWS, _percentiles, _problems


def latency_samples(checkpoint: str, decisions: int = 5000, warmup: int = 300) -> dict[str, Any]:
    """Raw decision times (µs) of the paper's MPC, our fast MPC (the expert's solve) and the
    checkpoint as eager PyTorch and exported (TorchScript, ONNX Runtime, NumPy)."""
    import torch

    from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig
    from mpc_clone.core.evaluation.latency import expert_states
    from mpc_clone.core.expert import ExpertSpec
    from mpc_clone.core.exported import load_exported
    from mpc_clone.core.mpc import LinearMPC
    from mpc_clone.core.mpc_reference import ReferenceMPC
    from mpc_clone.core.observation import build_observations
    from mpc_clone.core.robot import Robot
    from mpc_clone.lightning_modules.closed_loop import checkpoint_meta, load_checkpoint_policy
    from mpc_clone.workflows.export import export

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "export"
            manifest = export(checkpoint, out, parity_decisions=1000, log_to_mlflow=False)
            meta = checkpoint_meta(checkpoint)
            robot = Robot.from_header(meta)
            spec = ExpertSpec.from_header(meta)
            cfg = EvalConfig(episodes=1, seed=VALIDATION_SEED, expert=spec)
            states = expert_states(robot, cfg, decisions + warmup)
            problems = _problems(robot, spec, states)[: decisions + warmup]
            fast, paper = LinearMPC(robot.n, spec.mpc), ReferenceMPC(robot.n, spec.mpc, settings="paper")
            rows = [
                build_observations(manifest["observation"], xs, np.tile(ep.target.position, (len(xs), 1)), ee,
                                   ep.target.ik.q, int(manifest["window"]))
                for ep, xs, ee in states
            ]  # fmt: skip
            obs = np.concatenate(rows).astype(np.float32)[: decisions + warmup][:, None, :]
            impls: dict[str, Any] = {
                "paper_mpc": lambda i: paper.solve(problems[i][0], problems[i][1]),
                "fast_mpc": lambda i: fast.solve(*problems[i]),
            }
            policies = {"eager": load_checkpoint_policy(checkpoint)}
            policies |= {fmt: load_exported(out, fmt) for fmt in ("torchscript", "onnx", "numpy")}
            for name, runtime in policies.items():
                runtime.reset(1)
                impls[name] = (lambda r: lambda i: r(obs[i]))(runtime)
            times = {name: np.empty(decisions + warmup) for name in impls}
            for i in range(decisions + warmup):
                for name, fn in impls.items():
                    t0 = time.perf_counter()
                    fn(i)
                    times[name][i] = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    result: dict[str, Any] = {"decisions": decisions, "checkpoint": checkpoint, "rows": {}}
    for name, t in times.items():
        t = t[warmup:]
        result["rows"][name] = _percentiles(t) | {"label": ROWS[name], "std": float(t.std() * 1e6),
                                                  "samples_us": (t * 1e6).round(2).tolist()}  # fmt: skip
    return result
