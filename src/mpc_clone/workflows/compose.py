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

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpc_clone.core.errors import Interrupted
from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig
from mpc_clone.core.evaluation.latency import expert_observations, expert_states
from mpc_clone.core.exported import FILES, ExportError
from mpc_clone.core.ik_data import ik_pairs
from mpc_clone.core.observation import JOINT_GOAL_MODES, OBSERVER_MODES
from mpc_clone.lightning_modules import BCPolicy
from mpc_clone.lightning_modules.components.fk import ChainFK
from mpc_clone.lightning_modules.components.ik_head import BranchIK, fit_branch_ik
from mpc_clone.workflows import options
from mpc_clone.workflows.export import (
    PARITY_TOLERANCE,
    add_mlflow_arguments,
    base_manifest,
    float32,
    fold_layers,
    linear_layers,
    module_arrays,
    open_checkpoint,
    render_export,
    to_numpy,
    write_and_check,
)


def ik_arrays(ik: BranchIK) -> dict[str, Any]:
    """The learned IK as folded arrays (:func:`~mpc_clone.workflows.export.fold_layers`):
    ``(p - m) / s`` into the first layers, each head's ``y * std + mean`` into its last layer."""
    m, s = to_numpy(ik.p_mean), to_numpy(ik.p_std)
    out: dict[str, Any] = {}

    def mlp(prefix: str, net, y_mean=None, y_std=None) -> None:
        for i, (w, b) in enumerate(fold_layers(linear_layers(net), m, s, y_mean, y_std)):
            out[f"{prefix}w{i}"], out[f"{prefix}b{i}"] = w, b

    mlp("ik_gate_", ik.gate)
    for k, head in enumerate(ik.heads):
        mlp(f"ik_head{k}_", head, to_numpy(ik.y_mean[k]), to_numpy(ik.y_std[k]))
    out.update(
        ik_cols=np.array(ik.cols, dtype=np.int64),
        ik_wrap=to_numpy(ik.wrap).astype(bool),
        ik_lower=to_numpy(ik.lower),
        ik_upper=to_numpy(ik.upper),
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
    register: str | None = None,
    ik_fk_weight: float = 1.0,
) -> dict[str, Any]:
    """Train the learned IK for the checkpoint's arm and export the composed policy into ``out``
    (logged on the checkpoint's run as the MLflow model ``composed``; ``register``: also registered)."""
    t0 = time.perf_counter()
    out = Path(out)
    if ik_samples < 100 or ik_epochs < 1 or workers < 1 or parity_decisions < 1:
        raise ExportError(
            f"--ik-samples must be >= 100 (got {ik_samples}), --ik-epochs and --workers >= 1 (got {ik_epochs},"
            f" {workers}), parity decisions >= 1 (got {parity_decisions})"
        )
    meta, module, robot, spec = open_checkpoint(checkpoint, out, formats, register, log_to_mlflow)
    observation = str(module.hparams.observation)
    composable = tuple(m for m in JOINT_GOAL_MODES if m not in OBSERVER_MODES)  # the observer's state: not composed
    if observation not in composable or module.recurrent or module.window != 1:
        raise ExportError(
            f"compose needs a memoryless joint-goal policy ({', '.join(composable)}, flat view); {checkpoint}"
            f" takes {observation!r} ({module.view} view)"
        )
    fk = None  # with a weight: the learned IK trains on where q_hat puts the hand (checked before any work)
    if ik_fk_weight > 0:
        try:
            fk = ChainFK(robot.chain()).float()
        except ValueError as exc:  # a ball or free joint on the chain to the site
            raise ExportError(
                f"--ik-fk-weight: no forward kinematics of this arm ({exc}); use --ik-fk-weight 0"
            ) from exc
    t_data = time.perf_counter()
    targets, solutions, solves = ik_pairs(robot, ik_samples, seed=seed, params=spec.ik, workers=workers)
    held_p, _, _ = ik_pairs(robot, 2000, seed=seed + 1, params=spec.ik, workers=workers)
    t_data = time.perf_counter() - t_data
    t_fit = time.perf_counter()

    def log(epoch: int, loss: float) -> None:
        if console is not None and (epoch + 1) % 10 == 0:
            console.print(f"learned IK, epoch {epoch + 1}/{ik_epochs}: loss {loss:.2e}")

    ik, info = fit_branch_ik(
        targets, solutions, robot.lower, robot.upper, epochs=ik_epochs, seed=seed, log=log, fk=fk,
        fk_weight=ik_fk_weight,
    )  # fmt: skip
    t_fit = time.perf_counter() - t_fit
    with torch.no_grad():
        q_hat = ik(torch.as_tensor(held_p, dtype=torch.float32)).numpy().astype(float)
    err = np.array([np.linalg.norm(robot.fk(q) - p) for q, p in zip(q_hat, held_p, strict=True)])
    arrays = module_arrays(module) | ik_arrays(ik)
    arrays = float32(arrays | {"kind": np.array("composed"), "goal": np.array(observation)})
    manifest = base_manifest(
        f"{Path(checkpoint).stem}+ik", arrays, "cartesian", 1, robot, spec, meta, checkpoint, formats
    )
    manifest.update(
        composition=f"learned IK p_des -> q_hat, then the {observation} policy on [q, qd, "
        + ("q_hat - q]" if observation == "joint_error" else "q_hat]"),
        ik={
            "samples": int(ik_samples),
            "ik_solves": int(solves),
            "epochs": int(ik_epochs),
            "fk_weight": float(ik_fk_weight),  # 0: trained in joint space only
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
    )
    reference = Composition(ik, module)
    cfg = EvalConfig(episodes=1, seed=VALIDATION_SEED, expert=spec)
    episodes = expert_observations(expert_states(robot, cfg, parity_decisions), "cartesian")
    with torch.inference_mode():
        expected = [reference(torch.from_numpy(o)).numpy() for o in episodes]
    against = "the PyTorch composition (BranchIK, then BCPolicy.step) on expert episodes of the validation seed"
    return write_and_check(
        out, arrays, robot, manifest, episodes, expected, against, PARITY_TOLERANCE, meta, log_to_mlflow, t0, console,
        register,
    )  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="a joint_error or joint_target checkpoint written by fit")
    p.add_argument("--out", required=True, help="directory to write (must not exist or be empty)")
    p.add_argument("--ik-samples", type=int, default=20_000, help="IK solutions the learned IK trains on")
    p.add_argument("--ik-epochs", type=int, default=60)
    p.add_argument(
        "--ik-fk-weight", type=float, default=1.0,
        help="weight of the learned IK's hand-position loss |fk(q_hat) - p|^2 (per cm^2) beside its joint-space"
        " loss (default 1, chosen in closed loop on three arms); 0: joint space only",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--formats", default="numpy,onnx,torchscript")
    add_mlflow_arguments(p)


def run(args: argparse.Namespace, console) -> None:
    options.at_least(args.ik_samples, 100, "--ik-samples")
    options.at_least(args.ik_epochs, 1, "--ik-epochs")
    options.at_least(args.workers, 1, "--workers")
    options.seed(args.seed)
    options.non_negative(args.ik_fk_weight, "--ik-fk-weight")
    formats = options.formats(args.formats, tuple(FILES))
    try:
        manifest = compose(
            args.checkpoint, args.out, args.ik_samples, args.ik_epochs, args.seed, args.workers, formats,
            log_to_mlflow=not args.no_mlflow, console=console, register=args.register, ik_fk_weight=args.ik_fk_weight,
        )  # fmt: skip
    except KeyboardInterrupt as exc:
        raise Interrupted(f"nothing written to {args.out}") from exc
    render_export(console, manifest, args.out)
    ik = manifest["ik"]["held_out_fk_error_m"]
    console.print(
        f"learned IK: {manifest['ik']['branches']} branches, held-out FK error median"
        f" {100 * ik['median']:.2f} cm, max {100 * ik['max']:.2f} cm"
        f" ({manifest['ik']['held_out_targets']} targets)"
    )
