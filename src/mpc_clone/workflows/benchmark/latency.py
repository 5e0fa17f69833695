"""`mpc-clone benchmark latency [CKPT|EXPORT]`: decision latency of the MPCs and of the policy in
every runtime, side by side in one process on one thread.

Every implementation decides on the same states of real expert episodes (the validation seed),
round robin in blocks: each implementation decides ``--block`` consecutive states (default 1000,
warm caches, as a controller alone in its loop), then the next implementation the same states,
and so on, so slow drift of the machine's load reaches every row alike. ``--block 1``
interleaves every decision (each call after the others have evicted its caches: the cold figure).
A decision is, for the MPCs, one solve of the QP the
expert meets at that state (ours with the torque rows; the paper's ``Opti("conic")`` formulation
with box bounds and OSQP's default settings, as it ran); for a policy, one call of the runtime
on a prebuilt observation (``[1, d]`` float32). When the policy was trained against another expert
than the linear one (the NMPC, a user's controller), the states are that expert's episodes and its
row ``expert`` times its whole decision (``act``) at each of them, warm-started from the previous
state of the same episode as in closed loop (the simulation set to the state before the clock
starts); the MPC rows then solve the linear MPC's QPs at those states. ``--batch B`` instead times ``B`` observations
per call and reports decisions per second (evaluation at scale).
"""

from __future__ import annotations

import argparse
import gc
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.markup import escape

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig
from mpc_clone.core.evaluation.latency import LATENCY_KEYS, expert_observations, expert_states, percentiles
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.exported import export_robot, is_exported, load_exported, manifest_expert, read_manifest
from mpc_clone.core.mpc import LinearMPC, MPCParams
from mpc_clone.core.mpc_reference import ReferenceMPC
from mpc_clone.core.robot import Robot
from mpc_clone.workflows import options

ROWS = {
    "paper_mpc": "paper's MPC: Opti('conic'), box bounds, OSQP defaults",
    "fast_mpc": "fast MPC: condensed QP, torque rows (ours)",
    "expert": "the expert trained against",
    "eager": "policy: eager PyTorch (LightningModule.step)",
    "torchscript": "policy: TorchScript (traced, frozen)",
    "onnx": "policy: ONNX Runtime (1 thread, sequential, all optimisations)",
    "numpy": "policy: NumPy (policy.npz)",
    "guarded": "policy: NumPy + the runtime guard's checks (no fallback)",
}


class _ExpertDecisions:
    """The expert's decision at state ``i``: :meth:`prepare` (untimed) sets the simulation to it and
    resets the expert at an episode's first state; the call is ``act``."""

    def __init__(self, robot: Robot, spec: ExpertSpecProtocol, states: list[tuple[Any, np.ndarray, np.ndarray]]):
        self.n, self.expert, self.sim = robot.n, spec.make_expert(robot), spec.make_sim(robot)
        self.rows = [(k, ep.target, x) for k, (ep, xs, _) in enumerate(states) for x in xs]
        self._episode = -1

    def prepare(self, i: int) -> None:
        k, target, x = self.rows[i]
        if k != self._episode:
            self.expert.reset(target)
            self._episode = k
        self.sim.reset(x[: self.n], x[self.n :])

    def __call__(self, i: int):
        return self.expert.act(self.sim)


class _GuardedDecisions:
    """The NumPy policy's decision at state ``i`` followed by the runtime guard's checks of it
    (core/evaluation/guard.py, ``checks``) at batch 1: what the guard adds to a bare exported
    policy when it does not fall back. :meth:`prepare` (untimed) resets the guard at an episode's
    first state and builds the step the guard sees (state, end effector, simulation)."""

    def __init__(self, robot: Robot, spec: ExpertSpecProtocol, states, runtime, obs, checks: tuple[str, ...]):
        from mpc_clone.core.evaluation.controllers import StepBatch
        from mpc_clone.core.evaluation.guard import GuardedController, GuardParams

        class _Idle:  # the guard's policy and expert parts are not called here: the runtime is timed directly
            observation, name = None, "idle"

            def reset(self, episodes):
                pass

        self.guard = GuardedController(_Idle(), _Idle(), GuardParams(checks=checks))
        self.sim, self.n, self.runtime, self.obs = spec.make_sim(robot), robot.n, runtime, obs
        self.rows = [(k, ep, x, p) for k, (ep, xs, ps) in enumerate(states) for x, p in zip(xs, ps, strict=True)]
        self._batch, self._episode, self._step = StepBatch, -1, None

    def prepare(self, i: int) -> None:
        k, ep, x, p = self.rows[i]
        if k != self._episode:
            self.guard.reset([ep])
            self._episode = k
        self.sim.reset(x[: self.n], x[self.n :])
        self._step = self._batch(x[None, :], p[None, :], [self.sim], np.ones(1, dtype=bool))

    def __call__(self, i: int):
        return self.guard.check(self._step, self.runtime(self.obs[i]))


def _problems(robot: Robot, spec: ExpertSpecProtocol, states: list[tuple[Any, np.ndarray, np.ndarray]]):
    """The QP (x0, x_ref, torque map, lo, hi) the expert meets at each state."""
    sim = spec.make_sim(robot)
    out = []
    for ep, xs, _ in states:
        x_ref = np.concatenate([ep.target.ik.q, np.zeros(robot.n)])
        for x in xs:
            sim.reset(x[: robot.n], x[robot.n :])
            tmap, lo, hi = sim.torque_bounds()
            out.append((x.copy(), x_ref, tmap, lo, hi))
    return out


def bench_latency(
    policy: str | None = None,
    robot: Robot | None = None,
    decisions: int = 5000,
    warmup: int = 300,
    batch: int = 1,
    block: int = 1000,
    samples: bool = False,
    guard: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    """Latencies (µs) and ratios; ``policy`` is a checkpoint or an exported directory (or None).
    ``samples`` also keeps every decision's time (``samples_us``) and the standard deviation;
    ``guard`` (checks) adds the NumPy policy under the runtime guard's checks, at batch 1."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _bench(policy, robot, decisions, warmup, batch, block, samples, guard)
    finally:
        torch.set_num_threads(threads)


def _bench(
    policy: str | None, robot: Robot | None, decisions: int, warmup: int, batch: int, block: int, samples: bool,
    guard: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    export_dir: Path | None = None
    eager = None
    tmp = None
    if policy is not None and is_exported(policy):
        manifest, export_dir = read_manifest(policy)
    elif policy is not None:
        from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
        from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy
        from mpc_clone.workflows.export import export

        tmp = tempfile.TemporaryDirectory()
        export_dir = Path(tmp.name) / "export"
        manifest = export(policy, export_dir, parity_decisions=1000, log_to_mlflow=False)
        eager = load_checkpoint_policy(policy)
        robot = robot or Robot.from_header(checkpoint_meta(policy))
    else:
        manifest = None
    if robot is None and export_dir is not None:
        robot = export_robot(export_dir)
    if robot is None:
        robot = Robot()
    spec = ExpertSpec() if manifest is None else manifest_expert(manifest)  # the expert it was trained against
    cfg = EvalConfig(episodes=1, seed=VALIDATION_SEED, expert=spec)
    states = expert_states(robot, cfg, decisions + warmup)
    impls: dict[str, Any] = {}
    once_per_goal: dict[str, bool] = {}  # a composed policy's runtimes that keep the goal's angles
    labels = dict(ROWS)
    if batch == 1:  # the MPCs decide one state at a time: no rows (and no QPs to build) when batched
        problems = _problems(robot, spec, states)[: decisions + warmup]
        params = spec.mpc if spec.kind == "linear" else MPCParams(dt=spec.control_period)
        fast, paper = LinearMPC(robot.n, params), ReferenceMPC(robot.n, params, settings="paper")
        impls["paper_mpc"] = lambda i: paper.solve(problems[i][0], problems[i][1])
        impls["fast_mpc"] = lambda i: fast.solve(*problems[i])
        if spec.kind != "linear":  # the expert the policy clones, beside the policy
            impls["expert"] = _ExpertDecisions(robot, spec, states)
            labels["expert"] = f"the expert trained against: {spec.label}, one decision (act)"
    obs = None
    if manifest is not None:
        rows = expert_observations(states, manifest["observation"], int(manifest["window"]))
        obs = np.concatenate(rows)[: decisions + warmup]
        if batch > 1:
            obs = np.concatenate([obs] * batch)[: (decisions + warmup) * batch].reshape(-1, batch, obs.shape[1])
        else:
            obs = obs[:, None, :]
        if eager is not None:
            impls["eager"] = eager
        for fmt in ("torchscript", "onnx", "numpy"):
            if (export_dir / manifest["files"].get(fmt, "-")).is_file():
                impls[fmt] = load_exported(export_dir, fmt)
        if guard is not None and batch == 1 and "numpy" in impls:
            guarded = load_exported(export_dir, "numpy")
            guarded.reset(1)
            impls["guarded"] = _GuardedDecisions(robot, spec, states, guarded, obs, guard)
            labels["guarded"] = f"policy: NumPy + the runtime guard's checks ({','.join(guard)}; no fallback)"
        for name in [k for k in impls if k not in ("paper_mpc", "fast_mpc", "expert", "guarded")]:
            runtime = impls[name]
            runtime.reset(batch)
            once_per_goal[name] = name == "numpy" or bool(getattr(runtime, "goal_inputs", False))
            impls[name] = (lambda r: lambda i: r(obs[i]))(runtime)
    composed = manifest is not None and manifest.get("kind") == "composed"
    total = decisions + warmup
    times = {name: np.empty(total) for name in impls}
    # Blocks of ``block`` decisions per implementation, rotated: a controller runs alone in its
    # loop (warm caches, as on a robot) while slow drift of the machine reaches every row alike.
    # ``block=1`` interleaves every decision (each call after the others evicted its caches).
    # The garbage collector is off while timing (as ``timeit`` does, and as a control loop would).
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for start in range(0, total, block):
            for name, fn in impls.items():
                prepare = getattr(fn, "prepare", None)
                for i in range(start, min(start + block, total)):
                    if prepare is not None:
                        prepare(i)
                    t0 = time.perf_counter()
                    fn(i)
                    times[name][i] = time.perf_counter() - t0
    finally:
        if gc_was_enabled:
            gc.enable()
    result: dict[str, Any] = {
        "decisions": decisions,
        "batch": batch,
        "block": block,
        "rows": {},
        "states": f"expert episodes, seed {VALIDATION_SEED}",
        "policy": policy,
        "expert": {"kind": spec.kind, "label": spec.label, "fingerprint": spec.fingerprint()},
    }
    for name, t in times.items():
        t = t[warmup:]
        row = percentiles(t) | {"label": labels[name]}
        if composed and name in ("numpy", "onnx", "torchscript"):  # not the same work per step
            row["label"] += " [IK once per goal]" if once_per_goal.get(name) else " [IK every step]"  # older graphs
        if samples:
            row |= {"std": float(t.std() * 1e6), "samples_us": (t * 1e6).round(2).tolist()}
        if batch > 1:
            row["decisions_per_s"] = float(batch / t.mean())
        result["rows"][name] = row
    base = result["rows"].get("paper_mpc"), result["rows"].get("fast_mpc"), result["rows"].get("expert")
    for row in result["rows"].values():
        if base[0]:
            row["paper_mpc_over_this_p50"] = base[0]["p50"] / row["p50"]
        if base[1]:
            row["fast_mpc_over_this_p50"] = base[1]["p50"] / row["p50"]
        if base[2]:
            row["expert_over_this_p50"] = base[2]["p50"] / row["p50"]
    bare, checked = result["rows"].get("numpy"), result["rows"].get("guarded")
    if bare and checked:  # what the guard adds to the bare exported policy, per decision
        result["guard_overhead_us"] = {k: checked[k] - bare[k] for k in ("p50", "p95", "p99", "mean")}
    policy_rows = {k: v for k, v in result["rows"].items() if k in ("torchscript", "onnx", "numpy")}
    if policy_rows:
        result["fastest_export"] = min(policy_rows, key=lambda k: policy_rows[k]["p50"])
    if tmp is not None:
        tmp.cleanup()
    return result


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "policy",
        nargs="?",
        default=None,
        help="a checkpoint, an exported policy or a registered one (models:/NAME/VERSION, @ALIAS, /latest); optional",
    )
    options.add_tracking_argument(p)
    p.add_argument("--decisions", type=int, default=5000)
    p.add_argument("--batch", type=int, default=1, help="observations per call (> 1: throughput, no MPC rows)")
    p.add_argument(
        "--block", type=int, default=1000, help="consecutive decisions per implementation in the rotation (1: cold)"
    )
    p.add_argument("--out", default=None, help="write the result as JSON")
    p.add_argument(
        "--guard", default=None, metavar="CHECKS",
        help="also time the NumPy policy under the runtime guard's checks (progress,feasible; 'default': progress)",
    )  # fmt: skip
    p.add_argument("--log-to-run", action="store_true", help="log the result to the checkpoint's MLflow run")
    options.add_robot_arguments(p)
    p.add_argument(
        "--force-robot", action="store_true", help="time a policy on a --robot other than the one it was trained on"
    )


def run(args: argparse.Namespace, console) -> None:
    for flag in ("decisions", "batch", "block"):
        options.at_least(getattr(args, flag), 1, f"--{flag}")
    if args.out:
        options.writable_file(args.out, "--out", overwrite=True)
    policy_uri = None
    if args.policy is not None:  # a models:/ URI: its export folder, then the export's path unchanged
        args.policy, policy_uri = options.resolve_policy(args.policy, args.tracking_uri)
    robot = None
    if args.robot is not None:
        robot = options.robot_from_args(args)
        if args.policy is not None:
            trained, sha = policy_robot(args.policy, args.site)
            options.refuse_other_robot(trained, sha, robot, args.policy, args.force_robot)
    elif args.policy is not None:
        policy_robot(args.policy, args.site)  # a missing or unreadable policy fails before the MPC rows
    guard = options.guard_params(args.guard)
    if guard is not None and (args.policy is None or args.batch > 1):
        raise InputError("--guard times a policy under the guard at batch 1: give a policy, and no --batch")
    result = bench_latency(
        args.policy, robot=robot, decisions=args.decisions, batch=args.batch, block=args.block,
        guard=guard.checks if guard is not None else None,
    )  # fmt: skip
    if policy_uri is not None:
        result["policy_uri"] = policy_uri
    render_latency(console, result)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
        console.print(f"wrote {escape(args.out)}")
    if args.log_to_run:
        console.print(log_latency(args.policy, result, args.tracking_uri if policy_uri else None), markup=False)


def policy_robot(policy: str, site: str = "ee_site") -> tuple[Robot | None, str | None]:
    """The robot a checkpoint or an export was trained on (None when it records none) and its hash."""
    if is_exported(policy) or Path(policy).is_dir():
        manifest, folder = read_manifest(policy)
        return export_robot(folder, site), manifest.get("robot_sha256")
    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta

    meta = checkpoint_meta(policy)
    return (Robot.from_header(meta, site=site) if meta.get("robot_mjcf") else None), meta.get("robot_sha256")


def render_latency(console, result: dict[str, Any]) -> None:
    from rich.table import Table

    batch = result["batch"]
    table = Table(
        title=f"decision latency, {result['decisions']} decisions at batch {batch}, 1 thread, one process,"
        f" round robin in blocks of {result.get('block', 1)} on {result['states']}"
    )
    cols = ["implementation", "p50 µs", "p95 µs", "p99 µs", "mean µs"]
    cols += ["decisions/s"] if batch > 1 else ["paper MPC / this (p50)", "fast MPC / this (p50)"]
    versus_expert = any("expert_over_this_p50" in row for row in result["rows"].values())
    cols += ["expert / this (p50)"] if versus_expert else []
    for c in cols:
        table.add_column(c, justify="left" if c == "implementation" else "right")
    for row in result["rows"].values():
        cells = [row["label"], *(f"{row[k]:.1f}" for k in ("p50", "p95", "p99", "mean"))]
        if batch > 1:
            cells.append(f"{row['decisions_per_s']:.0f}")
        else:
            cells += [f"{row.get('paper_mpc_over_this_p50', float('nan')):.1f}x"]
            cells += [f"{row.get('fast_mpc_over_this_p50', float('nan')):.1f}x"]
            cells += [f"{row['expert_over_this_p50']:.1f}x"] if versus_expert else []
        table.add_row(*cells)
    console.print(table)
    over = result.get("guard_overhead_us")
    if over:
        console.print(
            f"the guard's checks over the bare NumPy policy: p50 {over['p50']:+.1f} µs, p99 {over['p99']:+.1f} µs"
            " per decision (no fallback; a fallback costs the expert's decision)"
        )


def log_latency(policy: str | None, result: dict[str, Any], tracking_uri: str | None = None) -> str:
    """Log the result to the MLflow run of the checkpoint ``policy`` (or of the export's run, in
    ``tracking_uri``: the store a ``models:/`` policy came from)."""
    import mlflow

    meta: dict[str, Any] = {}
    if policy is not None and is_exported(policy):
        meta, _ = read_manifest(policy)
    elif policy is not None:
        from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta

        meta = checkpoint_meta(policy)
    run_id = meta.get("mlflow_run_id")
    if not run_id:
        return "no MLflow run recorded for this policy: nothing logged"
    from mpc_clone.tracking import default_tracking_uri

    uri = meta.get("mlflow_tracking_uri") or tracking_uri or default_tracking_uri()
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///") :]).is_file():
        return f"not logged: the policy's MLflow store {uri} does not exist from {Path.cwd()}"
    client = mlflow.MlflowClient(uri)
    for name, row in result["rows"].items():
        for k in LATENCY_KEYS:
            client.log_metric(run_id, f"latency/{name}_{k}_us", row[k])
    client.log_text(run_id, json.dumps(result, indent=2), f"latency/batch{result['batch']}.json")
    return f"logged to MLflow run {run_id}"
