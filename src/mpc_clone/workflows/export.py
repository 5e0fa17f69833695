"""`mpc-clone export CKPT --out DIR`: the deployable policy, parity-checked at export.

The checkpoint's net becomes *arrays* (:mod:`mpc_clone.core.exported`): float32 weights with the
training normalisation folded into the first and last layers and the output clamp of
``BCPolicy.step`` stated, written as NumPy, ONNX and TorchScript from those same arrays. Each
format is then run against the LightningModule (``step``, clamp included) on real
in-distribution observations (expert episodes of the evaluation stream, built in the policy's own
observation mode; whole episodes stepwise for a recurrent net), and the largest difference is
written into the manifest. The export is refused when a format differs by more than ``tolerance``
(against each output's scale, :data:`PARITY_CRITERION`).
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
from mpc_clone.core.evaluation.latency import expert_observations, expert_states
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.exported import FILES, MANIFEST, ExportError, load_exported, write_formats
from mpc_clone.core.observation import JOINT_GOAL_MODES, goal_dim
from mpc_clone.core.robot import Robot
from mpc_clone.lightning_modules import BCPolicy
from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta, load_module

PARITY_TOLERANCE = 1e-5
# float32 rounding grows with the magnitude of the terms summed: an output near 0 N*m can be the sum
# of terms of +-50 N*m (the paper's labels). The difference is measured against each output's scale,
# the half-range of its training labels (the clamp), and is absolute for a half-range below 1.
PARITY_CRITERION = "|runtime - BCPolicy.step| <= tolerance * max(1, half-range of the output's training labels)"
ROBOT_FILE = "robot.json"  # Robot.header_attrs() of the arm the policy drives (MJCF and assets)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def module_arrays(module: BCPolicy) -> dict[str, Any]:
    """The folded float32 arrays of a trained policy (see :mod:`mpc_clone.core.numpy_policy`)."""
    m, s = _np(module.obs_norm.mean), _np(module.obs_norm.std)
    am, ast = _np(module.act_norm.mean), _np(module.act_norm.std)
    low, high = _np(module.act_low), _np(module.act_high)  # the clamp BCPolicy.step applies (inf: none)
    arrays: dict[str, Any] = {"action_low": low.astype(np.float32), "action_high": high.astype(np.float32)}
    net = module.net
    if module.recurrent:
        gru, head = net.gru, net.head
        arrays.update(kind=np.array("gru"), activation=np.array("none"))
        for i in range(gru.num_layers):
            w_ih, w_hh = _np(getattr(gru, f"weight_ih_l{i}")), _np(getattr(gru, f"weight_hh_l{i}"))
            b_ih, b_hh = _np(getattr(gru, f"bias_ih_l{i}")), _np(getattr(gru, f"bias_hh_l{i}"))
            if i == 0:  # (x - m) / s folded in: W (x - m) / s + b = (W / s) x + (b - W m / s)
                b_ih = b_ih - w_ih @ (m / s)
                w_ih = w_ih / s[None, :]
            arrays.update({f"gru{i}_w_ih": w_ih.T, f"gru{i}_w_hh": w_hh.T, f"gru{i}_b_ih": b_ih, f"gru{i}_b_hh": b_hh})
        w, b = _np(head.weight), _np(head.bias)
        arrays.update(head_w=(w * ast[:, None]).T, head_b=b * ast + am)  # y * std + mean folded in
    else:
        linears = [layer for layer in net.layers if isinstance(layer, torch.nn.Linear)]
        activation = str(getattr(net, "activation", "relu"))
        arrays.update(kind=np.array("mlp"), activation=np.array(activation))
        for i, lin in enumerate(linears):
            w, b = _np(lin.weight), _np(lin.bias)
            if i == 0:
                b = b - w @ (m / s)
                w = w / s[None, :]
            if i == len(linears) - 1:
                w, b = w * ast[:, None], b * ast + am
            arrays[f"w{i}"], arrays[f"b{i}"] = w.T, b
    return {
        k: (v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v) for k, v in arrays.items()
    }


def input_layout(observation: str, joints: list[str], window: int) -> list[str]:
    """Names of the observation's columns, in order."""
    state = [f"q[{j}]" for j in joints] + [f"qd[{j}]" for j in joints]
    names = [f"t-{window - 1 - k}:{v}" for k in range(window) for v in state] if window > 1 else state
    goal = {
        "cartesian": ["p_des.x", "p_des.y", "p_des.z"],
        "cartesian_error": ["p_des.x", "p_des.y", "p_des.z", "e.x", "e.y", "e.z"],
        "joint_target": [f"q_des[{j}]" for j in joints],
        "joint_error": [f"(q_des-q)[{j}]" for j in joints],
    }[observation]
    assert len(goal) == goal_dim(observation, len(joints))
    return names + goal


def parity_episodes(robot: Robot, spec: ExpertSpec, module: BCPolicy, decisions: int) -> list[np.ndarray]:
    """Observation sequences of real expert episodes (validation seed) in the policy's mode."""
    cfg = EvalConfig(episodes=1, seed=VALIDATION_SEED, expert=spec)
    return expert_observations(expert_states(robot, cfg, decisions), str(module.hparams.observation), module.window)


def module_outputs(module: BCPolicy, episodes: list[np.ndarray]) -> list[np.ndarray]:
    outs = []
    with torch.inference_mode():
        for obs in episodes:
            module.reset_state(1)
            outs.append(np.concatenate([module.step(torch.from_numpy(row[None])).numpy() for row in obs]))
    return outs


def runtime_outputs(policy: Any, episodes: list[np.ndarray]) -> list[np.ndarray]:
    outs = []
    for obs in episodes:
        policy.reset(1)
        outs.append(np.concatenate([policy(row[None]) for row in obs]))
    return outs


def open_checkpoint(
    checkpoint: str | Path, out: Path, formats: tuple[str, ...]
) -> tuple[dict[str, Any], BCPolicy, Robot, ExpertSpec]:
    """The checkpoint's metadata, module, robot and expert, after refusing a non-empty ``out`` or
    formats that are none or unknown (before any minutes of work)."""
    unknown = [f for f in formats if f not in FILES]
    if unknown or not formats:
        raise ExportError(f"--formats must be a non-empty subset of {','.join(FILES)}; got {list(formats)}")
    if out.exists() and any(out.iterdir()):
        raise ExportError(f"{out} exists and is not empty: choose another --out")
    meta = checkpoint_meta(checkpoint)
    module = load_module(checkpoint).eval()
    if not meta.get("robot_mjcf"):
        raise ExportError(f"{checkpoint} does not record its robot (not written by `mpc-clone fit`)")
    return meta, module, Robot.from_header(meta), ExpertSpec.from_header(meta)


def base_manifest(
    name: str, arrays: dict[str, Any], observation: str, window: int, robot: Robot, spec: ExpertSpec,
    meta: dict[str, Any], checkpoint: str | Path, formats: tuple[str, ...],
) -> dict[str, Any]:  # fmt: skip
    """What every manifest states: input layout, units, clamp, files, robot, plant, provenance."""
    joints = [j.name for j in robot.joints]
    return {
        "name": name,
        "kind": str(arrays["kind"]),
        "activation": str(arrays["activation"]),
        "observation": observation,
        "window": window,
        "input_dim": len(input_layout(observation, joints, window)),
        "output_dim": robot.n,
        "input_names": input_layout(observation, joints, window),
        "output_names": [f"u[{j}]" for j in joints],
        "action_units": "rad/s^2 (joint acceleration)"
        if spec.actuation == "computed_torque"
        else "N*m (beyond qfrc_bias)",
        "needs_ik_target": observation in JOINT_GOAL_MODES,
        "normalisation": "folded into the first and last layers: inputs raw SI, outputs raw action units",
        # JSON has no infinity: an unbounded output is null
        "action_bounds": {
            k: [float(v) if np.isfinite(v) else None for v in arrays[f"action_{k}"]] for k in ("low", "high")
        },
        "clamp": "y = max(min(y, high), low), the same in every runtime and in BCPolicy.step",
        "files": {f: FILES[f] for f in formats}
        | ({"numpy_loader": "numpy_policy.py"} if "numpy" in formats else {})
        | {"robot": ROBOT_FILE},
        "robot_sha256": robot.sha256,
        "site": robot.site_name,
        "joints": joints,
        "actuation": spec.actuation,
        "control_period": spec.control_period,
        "expert": spec.to_dict(),
        "mlflow_run_id": meta.get("mlflow_run_id"),
        "dataset": meta.get("fingerprint"),
        "checkpoint": str(checkpoint),
        "package_version": __version__,
    }


def write_and_check(
    out: Path, arrays: dict[str, Any], robot: Robot, manifest: dict[str, Any], episodes: list[np.ndarray],
    expected: list[np.ndarray], against: str, tolerance: float, meta: dict[str, Any], log_to_mlflow: bool, t0: float,
) -> dict[str, Any]:  # fmt: skip
    """Write the formats, the robot and the manifest; run every format on ``episodes`` against the
    ``expected`` outputs; refuse the export above ``tolerance``; log it to the checkpoint's run."""
    formats = tuple(f for f in FILES if f in manifest["files"])
    write_formats(arrays, out, formats)
    (out / ROBOT_FILE).write_text(json.dumps(robot.header_attrs()))  # the export carries its robot
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2))  # the loaders read it
    half = (arrays["action_high"].astype(np.float64) - arrays["action_low"]) / 2.0
    scale = np.where(np.isfinite(half), np.maximum(1.0, half), 1.0)  # unbounded outputs: absolute
    parity, scaled = {}, {}
    for fmt in formats:
        got = runtime_outputs(load_exported(out, fmt), episodes)
        diffs = [np.abs(a - b) for a, b in zip(got, expected, strict=True)]
        parity[fmt] = float(max(d.max() for d in diffs))
        scaled[fmt] = float(max((d / scale).max() for d in diffs))
    manifest["parity"] = {
        "max_abs_diff": parity,
        "max_scaled_diff": scaled,
        "inputs": int(sum(len(e) for e in episodes)),
        "against": against,
        "tolerance": tolerance,
        "criterion": PARITY_CRITERION,
    }
    manifest["export_seconds"] = time.perf_counter() - t0
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2))
    bad = {f: d for f, d in scaled.items() if not d <= tolerance}
    if bad:
        raise ExportError(
            f"export parity above {tolerance:g} ({PARITY_CRITERION}) for {bad}: the files in {out} are not trustworthy"
        )
    if log_to_mlflow and meta.get("mlflow_run_id") and meta.get("mlflow_tracking_uri"):
        log_export(meta, out, "compose" if manifest["kind"] == "composed" else "export")
    return manifest


def export(
    checkpoint: str | Path,
    out: str | Path,
    formats: tuple[str, ...] = tuple(FILES),
    parity_decisions: int = 10_000,
    tolerance: float = PARITY_TOLERANCE,
    log_to_mlflow: bool = True,
) -> dict[str, Any]:
    """Write the exported policy of ``checkpoint`` into ``out``; returns the manifest."""
    t0 = time.perf_counter()
    out = Path(out)
    meta, module, robot, spec = open_checkpoint(checkpoint, out, formats)
    arrays = module_arrays(module)
    observation = str(module.hparams.observation)
    manifest = base_manifest(
        Path(checkpoint).stem, arrays, observation, module.window, robot, spec, meta, checkpoint, formats
    )
    if module.recurrent:
        manifest.update(layers=int(module.net.gru.num_layers), hidden=int(module.net.gru.hidden_size))
        manifest["hidden_state"] = "ONNX: inputs obs, h_in [layers, B, hidden]; outputs action, h_out"
    episodes = parity_episodes(robot, spec, module, parity_decisions)
    against = "BCPolicy.step on expert episodes of the validation seed" + (", stepwise" if module.recurrent else "")
    expected = module_outputs(module, episodes)
    return write_and_check(
        out, arrays, robot, manifest, episodes, expected, against, tolerance, meta, log_to_mlflow, t0
    )


def log_export(meta: dict[str, Any], out: Path, artifact_path: str = "export") -> None:
    """The export as artifacts of the checkpoint's MLflow run (``export/``; a composed policy, made
    from the same checkpoint, under ``compose/``, so neither replaces the other)."""
    import mlflow

    client = mlflow.MlflowClient(meta["mlflow_tracking_uri"])
    client.log_artifacts(meta["mlflow_run_id"], str(out), artifact_path)


def render_export(console, manifest: dict[str, Any], out: str | Path) -> None:
    from rich.table import Table

    table = Table(title=f"exported {manifest['name']} ({manifest['kind']}, {manifest['observation']}) to {out}")
    for col in ("format", "file", "max |diff| vs the checkpoint", "max |diff| / output scale"):
        table.add_column(col)
    parity = manifest["parity"]
    scaled = parity.get("max_scaled_diff", {})
    for fmt, diff in parity["max_abs_diff"].items():
        table.add_row(fmt, manifest["files"][fmt], f"{diff:.2e}", f"{scaled.get(fmt, float('nan')):.2e}")
    table.caption = (
        f"{parity['inputs']} inputs ({parity['against']}); tolerance {parity['tolerance']:g} on the last column"
    )
    console.print(table)
