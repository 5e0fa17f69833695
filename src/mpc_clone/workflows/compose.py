"""`mpc-clone compose CKPT --out DIR`: a Cartesian-goal policy that needs no IK at run time.

A learned IK (:class:`~mpc_clone.lightning_modules.components.ik_head.BranchIK`, trained here on
IK solutions of sampled targets, which cost about a millisecond each) turns ``p_des`` into
``q_hat``; the checkpoint's joint-space policy (``joint_error`` or ``joint_target``) runs on
``[q, qd, q_hat - q]``. The two are exported as **one** policy taking the paper's Cartesian input
``[q, qd, p_des]``, in the three formats of ``mpc-clone export`` (same files, same manifest,
parity checked against the PyTorch composition), so ``mpc-clone evaluate --policy DIR`` and every
runtime treat it like any exported policy.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpc_clone import __version__
from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig
from mpc_clone.core.evaluation.latency import expert_states
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.exported import FILES, MANIFEST, ExportError, load_exported, write_formats
from mpc_clone.core.ik_data import ik_pairs
from mpc_clone.core.observation import JOINT_GOAL_MODES, build_observations
from mpc_clone.core.robot import Robot
from mpc_clone.lightning_modules import BCPolicy
from mpc_clone.lightning_modules.closed_loop import checkpoint_meta, load_module
from mpc_clone.lightning_modules.components.ik_head import BranchIK, fit_branch_ik
from mpc_clone.workflows.export import PARITY_TOLERANCE, ROBOT_FILE, input_layout, log_export, module_arrays


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def ik_arrays(ik: BranchIK) -> dict[str, Any]:
    """The learned IK as folded arrays: ``(p - m) / s`` into the first layers, each head's
    ``y * std + mean`` into its last layer."""
    m, s = _np(ik.p_mean), _np(ik.p_std)
    out: dict[str, Any] = {}

    def mlp(prefix: str, net, y_mean=None, y_std=None) -> None:
        linears = [layer for layer in net.layers if isinstance(layer, torch.nn.Linear)]
        for i, lin in enumerate(linears):
            w, b = _np(lin.weight), _np(lin.bias)
            if i == 0:
                b = b - w @ (m / s)
                w = w / s[None, :]
            if i == len(linears) - 1 and y_mean is not None:
                w, b = w * y_std[:, None], b * y_std + y_mean
            out[f"{prefix}w{i}"], out[f"{prefix}b{i}"] = w.T, b

    mlp("ik_gate_", ik.gate)
    for k, head in enumerate(ik.heads):
        mlp(f"ik_head{k}_", head, _np(ik.y_mean[k]), _np(ik.y_std[k]))
    out.update(
        ik_cols=np.array(ik.cols, dtype=np.int64),
        ik_wrap=_np(ik.wrap).astype(bool),
        ik_lower=_np(ik.lower),
        ik_upper=_np(ik.upper),
        ik_activation=np.array(ik.activation),
    )
    return out


class Composition(torch.nn.Module):
    """The PyTorch reference of a composed policy: the learned IK, then ``BCPolicy.step``."""

    def __init__(self, ik: BranchIK, policy: BCPolicy):
        super().__init__()
        self.ik, self.policy = ik.eval(), policy.eval()
        self.n = policy.output_dim
        self.joint_error = str(policy.hparams.observation) == "joint_error"

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        n = self.n
        q, qd, p = obs[:, :n], obs[:, n : 2 * n], obs[:, 2 * n : 2 * n + 3]
        q_hat = self.ik(p)
        return self.policy.step(torch.cat([q, qd, q_hat - q if self.joint_error else q_hat], 1))


def compose(
    checkpoint: str | Path,
    out: str | Path,
    ik_samples: int = 20_000,
    ik_epochs: int = 60,
    seed: int = 0,
    workers: int = 2,
    formats: tuple[str, ...] = tuple(FILES),
    parity_decisions: int = 3000,
    log_to_mlflow: bool = True,
    console=None,
) -> dict[str, Any]:
    """Train the learned IK for the checkpoint's arm and export the composed policy into ``out``."""
    t0 = time.perf_counter()
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ExportError(f"{out} exists and is not empty: choose another --out")
    meta = checkpoint_meta(checkpoint)
    module = load_module(checkpoint).eval()
    observation = str(module.hparams.observation)
    if observation not in JOINT_GOAL_MODES or module.recurrent or module.window != 1:
        raise ExportError(
            f"compose needs a memoryless joint-goal policy ({', '.join(JOINT_GOAL_MODES)}, flat view); {checkpoint}"
            f" takes {observation!r} ({module.view} view)"
        )
    robot = Robot.from_header(meta)
    spec = ExpertSpec.from_header(meta)
    t_data = time.perf_counter()
    targets, solutions, solves = ik_pairs(robot, ik_samples, seed=seed, params=spec.ik, workers=workers)
    held_p, _, _ = ik_pairs(robot, 2000, seed=seed + 1, params=spec.ik, workers=workers)
    t_data = time.perf_counter() - t_data
    t_fit = time.perf_counter()
    def log(epoch: int, loss: float) -> None:
        if console is not None and (epoch + 1) % 10 == 0:
            console.print(f"learned IK, epoch {epoch + 1}/{ik_epochs}: loss {loss:.2e}")

    ik, info = fit_branch_ik(targets, solutions, robot.lower, robot.upper, epochs=ik_epochs, seed=seed, log=log)
    t_fit = time.perf_counter() - t_fit
    with torch.no_grad():
        q_hat = ik(torch.as_tensor(held_p, dtype=torch.float32)).numpy().astype(float)
    err = np.array([np.linalg.norm(robot.fk(q) - p) for q, p in zip(q_hat, held_p, strict=True)])
    arrays = module_arrays(module) | ik_arrays(ik)
    arrays.update(kind=np.array("composed"), goal=np.array(observation))
    arrays = {
        k: (v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v) for k, v in arrays.items()
    }
    write_formats(arrays, out, formats)
    (out / ROBOT_FILE).write_text(json.dumps(robot.header_attrs()))
    joints = [j.name for j in robot.joints]
    manifest: dict[str, Any] = {
        "name": f"{Path(checkpoint).stem}+ik",
        "kind": "composed",
        "activation": str(arrays["activation"]),
        "observation": "cartesian",
        "window": 1,
        "input_dim": 2 * robot.n + 3,
        "output_dim": robot.n,
        "input_names": input_layout("cartesian", joints, 1),
        "output_names": [f"u[{j}]" for j in joints],
        "action_units": "rad/s^2 (joint acceleration)"
        if spec.actuation == "computed_torque"
        else "N*m (beyond qfrc_bias)",
        "needs_ik_target": False,
        "composition": f"learned IK p_des -> q_hat, then the {observation} policy on [q, qd, "
        + ("q_hat - q]" if observation == "joint_error" else "q_hat]"),
        "ik": {
            "samples": int(ik_samples),
            "ik_solves": int(solves),
            "epochs": int(ik_epochs),
            "branches": info["branches"],
            "branch_sizes": info["branch_sizes"],
            "held_out_targets": len(held_p),
            "held_out_fk_error_m": {
                "median": float(np.median(err)),
                "p95": float(np.percentile(err, 95)),
                "max": float(err.max()),
                "within_0.01": float(np.mean(err < 0.01)),
            },
            "data_seconds": t_data,
            "train_seconds": t_fit,
        },
        "normalisation": "folded into the first and last layers: inputs raw SI, outputs raw action units",
        "action_bounds": {"low": arrays["action_low"].tolist(), "high": arrays["action_high"].tolist()},
        "clamp": "y = max(min(y, high), low), the same in every runtime and in BCPolicy.step",
        "files": {f: FILES[f] for f in formats}
        | ({"numpy_loader": "numpy_policy.py"} if "numpy" in formats else {})
        | {"robot": ROBOT_FILE},
        "robot_sha256": robot.sha256,
        "site": robot.site_name,
        "joints": joints,
        "actuation": spec.actuation,
        "control_period": spec.control_period,
        "mlflow_run_id": meta.get("mlflow_run_id"),
        "dataset": meta.get("fingerprint"),
        "checkpoint": str(checkpoint),
        "package_version": __version__,
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2))
    reference = Composition(ik, module)
    cfg = EvalConfig(episodes=1, seed=VALIDATION_SEED, expert=spec)
    episodes = []
    for ep, states, ee in expert_states(robot, cfg, parity_decisions):
        targets_t = np.tile(ep.target.position, (len(states), 1))
        episodes.append(build_observations("cartesian", states, targets_t, ee, ep.target.ik.q).astype(np.float32))
    with torch.inference_mode():
        expected = [reference(torch.from_numpy(o)).numpy() for o in episodes]
    parity = {}
    for fmt in formats:
        policy = load_exported(out, fmt)
        policy.reset(1)
        got = [np.concatenate([policy(row[None]) for row in o]) for o in episodes]
        parity[fmt] = float(max(np.abs(a - b).max() for a, b in zip(got, expected, strict=True)))
    manifest["parity"] = {
        "max_abs_diff": parity,
        "inputs": int(sum(len(e) for e in episodes)),
        "against": "the PyTorch composition (BranchIK, then BCPolicy.step) on expert episodes of the validation seed",
        "tolerance": PARITY_TOLERANCE,
    }
    manifest["export_seconds"] = time.perf_counter() - t0
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2))
    bad = {f: d for f, d in parity.items() if not d <= PARITY_TOLERANCE}
    if bad:
        raise ExportError(
            f"composed parity above {PARITY_TOLERANCE:g} for {bad}: the files in {out} are not trustworthy"
        )
    if log_to_mlflow and meta.get("mlflow_run_id") and meta.get("mlflow_tracking_uri"):
        log_export(meta, out)
    return manifest
