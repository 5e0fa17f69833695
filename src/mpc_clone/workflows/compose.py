"""`mpc-clone compose CKPT --out DIR`: a Cartesian-goal policy that needs no IK at run time.

A learned IK (:class:`~mpc_clone.lightning_modules.components.ik_head.BranchIK`, trained here on
IK solutions of sampled targets, which cost about a millisecond each) turns ``p_des`` into
``q_hat``; the checkpoint's joint-space policy (``joint_error`` or ``joint_target``) runs on
``[q, qd, q_hat - q]``. By default ``q_hat`` is then refined by a few damped Gauss-Newton steps
on the arm's forward kinematics, with a pull toward the home posture in the null space of the
hand's position on a redundant arm (:func:`~mpc_clone.core.numpy_policy.refine_ik`: the network
picks the solution, the steps put the hand on the target). The two are exported as **one** policy
taking the paper's Cartesian input ``[q, qd, p_des]``, in the three formats of ``mpc-clone
export`` (same files, same manifest, parity checked against the PyTorch composition), so
``mpc-clone evaluate --policy DIR`` and every runtime treat it like any exported policy.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from mpc_clone.core.errors import Interrupted
from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig
from mpc_clone.core.evaluation.latency import expert_observations, expert_states
from mpc_clone.core.exported import FILES, ExportError
from mpc_clone.core.ik_data import ik_pairs
from mpc_clone.core.numpy_policy import refine_ik
from mpc_clone.core.observation import JOINT_GOAL_MODES, OBSERVER_MODES
from mpc_clone.export_writers import GOAL_STATE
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

# the refinement after the learned IK (chosen in closed loop on the validation seed, README "Real robot models"):
# steps, damping (m), the pull toward home; its last REFINE_POLISH steps without the pull, and the plain
# steps' answer taken where the pull's misses the target by more than REFINE_TOL (m) beyond it
REFINE_STEPS, REFINE_DAMPING, POSTURE_GAIN, REFINE_POLISH, REFINE_TOL = 10, 0.01, 0.3, 3, 1e-4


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


def fk_arrays(chain: dict) -> dict[str, np.ndarray]:
    """The arm's chain (:meth:`~mpc_clone.core.robot.Robot.chain`) as the ``ik_fk_*`` arrays of a
    refined composed policy (:func:`~mpc_clone.core.numpy_policy.chain_fk`), in float64."""
    bodies = chain["bodies"]
    rot = np.zeros((len(bodies), 9))
    for r, body in zip(rot, bodies, strict=True):
        mujoco.mju_quat2Mat(r, np.asarray(body["quat"], dtype=float))
    joints = [(i, j) for i, body in enumerate(bodies) for j in body["joints"]]
    return {
        "ik_fk_pos": np.array([b["pos"] for b in bodies], dtype=float),
        "ik_fk_rot": rot.reshape(-1, 3, 3),
        "ik_fk_jbody": np.array([i for i, _ in joints], dtype=np.int64),
        "ik_fk_hinge": np.array([j["hinge"] for _, j in joints], dtype=bool),
        "ik_fk_axis": np.array([np.asarray(j["axis"]) / np.linalg.norm(j["axis"]) for _, j in joints], dtype=float),
        "ik_fk_anchor": np.array([j["anchor"] for _, j in joints], dtype=float),
        "ik_fk_arm": np.array([j["arm"] for _, j in joints], dtype=np.int64),
        "ik_fk_value": np.array([j["value"] for _, j in joints], dtype=float),
        "ik_fk_qpos0": np.array([j["qpos0"] for _, j in joints], dtype=float),
        "ik_fk_site": np.asarray(chain["site_pos"], dtype=float),
    }


class Composition(torch.nn.Module):
    """The PyTorch reference of a composed policy: the learned IK, its refinement (``refine``:
    steps, damping, posture gain, posture; Jacobians by autograd through :class:`ChainFK`, in
    float64), then ``BCPolicy.step``."""

    def __init__(self, ik: BranchIK, policy: BCPolicy, fk: ChainFK | None = None, refine: dict | None = None):
        super().__init__()
        self.ik, self.policy = ik.eval(), policy.eval()
        self.n = policy.output_dim
        self.joint_error = str(policy.hparams.observation) == "joint_error"
        self.fk, self.refine = (fk.double() if fk is not None else None), refine

    def _step(self, q: torch.Tensor, p: torch.Tensor, pull: float) -> torch.Tensor:
        r = self.refine
        with torch.enable_grad():
            qv = q.detach().requires_grad_(True)
            x = self.fk(qv)
            rows = [torch.autograd.grad(x[:, i].sum(), qv, retain_graph=i < 2)[0] for i in range(3)]
        x, jac = x.detach(), torch.stack(rows, 1)  # (B, 3), (B, 3, n)
        jt = jac.transpose(1, 2)
        pinv = jt @ torch.linalg.inv(jac @ jt + r["damping"] ** 2 * torch.eye(3, dtype=torch.float64))
        dq = (pinv @ (p - x).unsqueeze(2)).squeeze(2)
        if pull > 0:
            to_posture = torch.as_tensor(r["posture"], dtype=torch.float64) - q
            dq = dq + pull * (to_posture - (pinv @ (jac @ to_posture.unsqueeze(2))).squeeze(2))
        return torch.maximum(torch.minimum(q + dq, self.ik.upper.double()), self.ik.lower.double())

    def refined(self, q_hat: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        r = self.refine
        start, p = q_hat.double(), p.double()
        chains = []
        for pull in (r["posture_gain"], 0.0) if r["posture_gain"] > 0 else (0.0,):
            q = start
            for k in range(r["steps"]):
                q = self._step(q, p, pull if k < r["steps"] - r["polish"] else 0.0)
            chains.append(q)
        if r["posture_gain"] > 0:
            miss = [(self.fk(c) - p).norm(dim=1, keepdim=True) for c in chains]
            chains = [torch.where(miss[0] <= miss[1] + r["tol"], chains[0], chains[1])]
        return chains[0].float()

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        n = self.n
        q, qd, p = obs[:, :n], obs[:, n : 2 * n], obs[:, 2 * n : 2 * n + 3]
        q_hat = self.ik(p)
        if self.refine is not None and self.refine["steps"] > 0:
            q_hat = self.refined(q_hat, p)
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
    ik_refine_steps: int = REFINE_STEPS,
    ik_refine_damping: float = REFINE_DAMPING,
    ik_posture_gain: float = POSTURE_GAIN,
) -> dict[str, Any]:
    """Train the learned IK for the checkpoint's arm and export the composed policy into ``out``
    (logged on the checkpoint's run as the MLflow model ``composed``; ``register``: also registered).
    ``ik_refine_steps`` Gauss-Newton steps (damping ``ik_refine_damping``, pull ``ik_posture_gain``
    toward the home posture) refine the learned IK's answer; 0: the network's answer as it is."""
    t0 = time.perf_counter()
    out = Path(out)
    if ik_samples < 100 or ik_epochs < 1 or workers < 1 or parity_decisions < 1:
        raise ExportError(
            f"--ik-samples must be >= 100 (got {ik_samples}), --ik-epochs and --workers >= 1 (got {ik_epochs},"
            f" {workers}), parity decisions >= 1 (got {parity_decisions})"
        )
    if ik_refine_steps < 0 or not ik_refine_damping > 0 or not 0 <= ik_posture_gain <= 1:
        raise ExportError(
            f"--ik-refine-steps must be >= 0 (got {ik_refine_steps}), --ik-refine-damping > 0 (got"
            f" {ik_refine_damping}), --ik-posture-gain in [0, 1] (got {ik_posture_gain})"
        )
    meta, module, robot, spec = open_checkpoint(checkpoint, out, formats, register, log_to_mlflow)
    observation = str(module.hparams.observation)
    composable = tuple(m for m in JOINT_GOAL_MODES if m not in OBSERVER_MODES)  # the observer's state: not composed
    if observation not in composable or module.recurrent or module.window != 1:
        raise ExportError(
            f"compose needs a memoryless joint-goal policy ({', '.join(composable)}, flat view); {checkpoint}"
            f" takes {observation!r} ({module.view} view)"
        )
    fk, chain = None, None  # the hand-position loss and the refinement need the chain (checked before any work)
    if ik_fk_weight > 0 or ik_refine_steps > 0:
        try:
            chain = robot.chain()
        except ValueError as exc:  # a ball or free joint on the chain to the site
            raise ExportError(
                f"--ik-fk-weight, --ik-refine-steps: no forward kinematics of this arm ({exc}); use"
                " --ik-fk-weight 0 --ik-refine-steps 0"
            ) from exc
        fk = ChainFK(chain).float()
    t_data = time.perf_counter()
    targets, solutions, solves = ik_pairs(robot, ik_samples, seed=seed, params=spec.ik, workers=workers)
    held_p, _, _ = ik_pairs(robot, 2000, seed=seed + 1, params=spec.ik, workers=workers)
    t_data = time.perf_counter() - t_data
    t_fit = time.perf_counter()

    def log(epoch: int, loss: float) -> None:
        if console is not None and (epoch + 1) % 10 == 0:
            console.print(f"learned IK, epoch {epoch + 1}/{ik_epochs}: loss {loss:.2e}")

    ik, info = fit_branch_ik(
        targets, solutions, robot.lower, robot.upper, epochs=ik_epochs, seed=seed, log=log,
        fk=fk if ik_fk_weight > 0 else None, fk_weight=ik_fk_weight,
    )  # fmt: skip
    t_fit = time.perf_counter() - t_fit
    arrays = module_arrays(module) | ik_arrays(ik)
    arrays = float32(arrays | {"kind": np.array("composed"), "goal": np.array(observation)})
    refine = None
    if ik_refine_steps > 0:  # the chain's geometry stays float64: the steps land the hand to a micrometre
        refine = {
            "steps": int(ik_refine_steps), "damping": float(ik_refine_damping), "posture_gain": float(ik_posture_gain),
            "polish": min(REFINE_POLISH, int(ik_refine_steps)), "tol": REFINE_TOL, "posture": robot.home.copy(),
        }  # fmt: skip
        arrays |= fk_arrays(chain) | {
            "ik_refine_steps": np.array(refine["steps"]), "ik_refine_damping": np.array(refine["damping"]),
            "ik_posture_gain": np.array(refine["posture_gain"]), "ik_posture": robot.home.astype(float),
            "ik_refine_polish": np.array(refine["polish"]), "ik_refine_tol": np.array(refine["tol"]),
        }  # fmt: skip
    with torch.no_grad():
        q_hat = ik(torch.as_tensor(held_p, dtype=torch.float32)).numpy()
    held_q = {"learned": q_hat.astype(float)}
    if refine is not None:
        held_q["refined"] = refine_ik(
            q_hat, held_p, arrays, refine["steps"], refine["damping"], refine["posture_gain"], refine["polish"],
            refine["tol"],
        )  # fmt: skip

    def fk_errors(qs: np.ndarray) -> dict[str, float]:
        err = np.array([np.linalg.norm(robot.fk(q) - p) for q, p in zip(qs, held_p, strict=True)])
        return {
            "median": float(np.median(err)), "p95": float(np.percentile(err, 95)), "max": float(err.max()),
            "within_0.01": float(np.mean(err < 0.01)),
        }  # fmt: skip

    held_err = {k: fk_errors(v) for k, v in held_q.items()}
    manifest = base_manifest(
        f"{Path(checkpoint).stem}+ik", arrays, "cartesian", 1, robot, spec, meta, checkpoint, formats
    )
    manifest.update(
        composition=f"learned IK p_des -> q_hat, then the {observation} policy on [q, qd, "
        + ("q_hat - q]" if observation == "joint_error" else "q_hat]"),
        goal_state=f"ONNX and TorchScript: {GOAL_STATE} (NumPy keeps it itself)",
        ik={
            "samples": int(ik_samples),
            "ik_solves": int(solves),
            "epochs": int(ik_epochs),
            "fk_weight": float(ik_fk_weight),  # 0: trained in joint space only
            "branches": info["branches"],
            "branch_sizes": info["branch_sizes"],
            # refine_ik: the steps after the network, in every runtime (posture: the robot's home)
            "refine": None if refine is None else {k: v for k, v in refine.items() if k != "posture"} | {
                "posture": "home", "expression": "q += J^T (J J^T + damping^2 I)^-1 (p_des - fk(q))"
                " + posture_gain (I - J+ J) (q_home - q), clamped to the limits; the last `polish` steps"
                " without the pull; the plain steps' answer where this one misses by more than tol (m) beyond it",
            },  # fmt: skip
            "held_out_targets": len(held_p),
            "held_out_fk_error_m": held_err["refined" if refine is not None else "learned"],
            **({"held_out_fk_error_learned_m": held_err["learned"]} if refine is not None else {}),
            "data_seconds": t_data,
            "train_seconds": t_fit,
        },
    )
    reference = Composition(ik, module, fk if refine is not None else None, refine)  # fk: float64 from here
    cfg = EvalConfig(episodes=1, seed=VALIDATION_SEED, expert=spec)
    episodes = expert_observations(expert_states(robot, cfg, parity_decisions), "cartesian")
    with torch.no_grad():  # not inference_mode: the refinement's Jacobians are autograd's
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
    p.add_argument(
        "--ik-refine-steps", type=int, default=REFINE_STEPS,
        help=f"damped Gauss-Newton steps on the arm's forward kinematics after the learned IK (default {REFINE_STEPS});"
        " 0: the network's answer as it is",
    )  # fmt: skip
    p.add_argument("--ik-refine-damping", type=float, default=REFINE_DAMPING, help="their damping lambda (m)")
    p.add_argument(
        "--ik-posture-gain", type=float, default=POSTURE_GAIN,
        help=f"their pull toward the home posture in the hand's null space, 0..1 (default {POSTURE_GAIN})",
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
    options.non_negative(args.ik_refine_steps, "--ik-refine-steps")
    formats = options.formats(args.formats, tuple(FILES))
    try:
        manifest = compose(
            args.checkpoint, args.out, args.ik_samples, args.ik_epochs, args.seed, args.workers, formats,
            log_to_mlflow=not args.no_mlflow, console=console, register=args.register, ik_fk_weight=args.ik_fk_weight,
            ik_refine_steps=args.ik_refine_steps, ik_refine_damping=args.ik_refine_damping,
            ik_posture_gain=args.ik_posture_gain,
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
