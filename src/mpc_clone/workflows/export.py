"""`mpc-clone export CKPT --out DIR`: the deployable policy, parity-checked at export.

The checkpoint's net becomes *arrays* (:mod:`mpc_clone.core.exported`): float32 weights with the
training normalisation folded into the first and last layers and the output clamp of
``BCPolicy.step`` stated, written as NumPy, ONNX and TorchScript from those same arrays. Each
format is then run against the LightningModule (``step``, clamp included) on real
in-distribution observations (expert episodes of the evaluation stream, built in the policy's own
observation mode; whole episodes stepwise for a recurrent net), and the largest difference is
written into the manifest. The export is refused when a format differs by more than ``tolerance``
(against each output's scale, :data:`PARITY_CRITERION`).

The files are written into a temporary sibling of ``--out`` and renamed to it only once the
parity record is in the manifest: a failed, refused or interrupted export leaves nothing. Logging
to the checkpoint's MLflow run comes after (the files as artifacts, the policy as an MLflow model
of the run; ``--register NAME`` also puts it in the Model Registry: :mod:`.export_mlflow`), and a
failure there leaves the export in place (one line says why and how to log it later).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpc_clone import __version__
from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig, specs_for
from mpc_clone.core.evaluation.latency import expert_observations, expert_states
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.experts.episode import run_expert_episode
from mpc_clone.core.experts.registry import expert_spec_from_header
from mpc_clone.core.exported import FILES, MANIFEST, ExportError, load_exported
from mpc_clone.core.observation import (
    JOINT_GOAL_MODES,
    OBSERVER_MODES,
    PREVIEW_OFFSETS,
    TRACK_MODES,
    build_observations,
    goal_dim,
)
from mpc_clone.core.robot import Robot
from mpc_clone.export_writers import write_formats
from mpc_clone.lightning_modules import BCPolicy
from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta, load_module
from mpc_clone.workflows import options
from mpc_clone.workflows.export_mlflow import check_register, log_to_run

PARITY_TOLERANCE = 1e-5
# float32 rounding grows with the magnitude of the terms summed: an output near 0 N*m can be the sum
# of terms of +-50 N*m (the paper's labels). The difference is measured against each output's scale,
# the half-range of its training labels (the clamp), and is absolute for a half-range below 1.
PARITY_CRITERION = "|runtime - BCPolicy.step| <= tolerance * max(1, half-range of the output's training labels)"
ROBOT_FILE = "robot.json"  # Robot.header_attrs() of the arm the policy drives (MJCF and assets)


def to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def fold_layers(
    layers: list[tuple[np.ndarray, np.ndarray]],
    in_mean: np.ndarray | None = None,
    in_std: np.ndarray | None = None,
    out_mean: np.ndarray | None = None,
    out_std: np.ndarray | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Affine layers ``(W [out, in], b)`` with the input normalisation ``(x - m) / s`` folded into
    the first (``W (x - m) / s + b = (W / s) x + (b - W m / s)``) and the output de-normalisation
    ``y * std + mean`` into the last; returned as ``(W.T, b)`` (``x @ W.T + b``, the npz layout)."""
    out = []
    for i, (w, b) in enumerate(layers):
        if i == 0 and in_mean is not None:
            b = b - w @ (in_mean / in_std)
            w = w / in_std[None, :]
        if i == len(layers) - 1 and out_mean is not None:
            w, b = w * out_std[:, None], b * out_std + out_mean
        out.append((w.T, b))
    return out


def linear_layers(net: torch.nn.Module) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``(W, b)`` of every ``nn.Linear`` of ``net.layers``, in order."""
    return [(to_numpy(m.weight), to_numpy(m.bias)) for m in net.layers if isinstance(m, torch.nn.Linear)]


def float32(arrays: dict[str, Any]) -> dict[str, Any]:
    """Every float array of ``arrays`` as float32 (the exported precision)."""
    return {k: v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v
            for k, v in arrays.items()}  # fmt: skip


def module_arrays(module: BCPolicy) -> dict[str, Any]:
    """The folded float32 arrays of a trained policy (see :mod:`mpc_clone.core.numpy_policy`)."""
    m, s = to_numpy(module.obs_norm.mean), to_numpy(module.obs_norm.std)
    am, ast = to_numpy(module.act_norm.mean), to_numpy(module.act_norm.std)
    low, high = to_numpy(module.act_low), to_numpy(module.act_high)  # the clamp BCPolicy.step applies (inf: none)
    arrays: dict[str, Any] = {"action_low": low, "action_high": high}
    net = module.net
    if module.recurrent:
        gru, head = net.gru, net.head
        arrays.update(kind=np.array("gru"), activation=np.array("none"))
        for i in range(gru.num_layers):
            names = ("weight_ih", "bias_ih", "weight_hh", "bias_hh")
            w_ih, b_ih, w_hh, b_hh = (to_numpy(getattr(gru, f"{k}_l{i}")) for k in names)
            ((w_ih_t, b_ih),) = fold_layers([(w_ih, b_ih)], m, s) if i == 0 else [(w_ih.T, b_ih)]
            arrays.update({f"gru{i}_w_ih": w_ih_t, f"gru{i}_b_ih": b_ih, f"gru{i}_w_hh": w_hh.T, f"gru{i}_b_hh": b_hh})
        head_layer = [(to_numpy(head.weight), to_numpy(head.bias))]
        ((arrays["head_w"], arrays["head_b"]),) = fold_layers(head_layer, None, None, am, ast)
    else:
        arrays.update(kind=np.array("mlp"), activation=np.array(str(getattr(net, "activation", "relu"))))
        for i, (w, b) in enumerate(fold_layers(linear_layers(net), m, s, am, ast)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        if module.goal_anchor:  # y = mlp(x) - mlp(x * keep): the folded layers give both passes in raw units
            arrays["anchor_keep"] = to_numpy(module.anchor_keep).astype(np.float32)
            rest = to_numpy(module.anchor_rest).astype(np.float32)
            if rest.any():  # the expert's rest is not 0 (the observer mode's -d_hat): + x @ anchor_rest
                arrays["anchor_rest"] = rest
    return float32(arrays)


def input_layout(observation: str, joints: list[str], window: int) -> list[str]:
    """Names of the observation's columns, in order."""
    state = [f"q[{j}]" for j in joints] + [f"qd[{j}]" for j in joints]
    names = [f"t-{window - 1 - k}:{v}" for k in range(window) for v in state] if window > 1 else state
    goal = {
        "cartesian": ["p_des.x", "p_des.y", "p_des.z"],
        "cartesian_error": ["p_des.x", "p_des.y", "p_des.z", "e.x", "e.y", "e.z"],
        "joint_target": [f"q_des[{j}]" for j in joints],
        "joint_error": [f"(q_des-q)[{j}]" for j in joints],
        "joint_error_observer": [f"(q_des-q)[{j}]" for j in joints] + [f"d_hat[{j}]" for j in joints],
        "joint_track": [f"(q_ref(t)-q)[{j}]" for j in joints] + [f"qd_ref(t)[{j}]" for j in joints]
        + [f"(q_ref(t+{o})-q)[{j}]" for o in PREVIEW_OFFSETS for j in joints],
        "cartesian_track": [f"(p_ref(t{f'+{o}' if o else ''})-p_ee).{c}" for o in (0, *PREVIEW_OFFSETS) for c in "xyz"],
    }[observation]
    assert len(goal) == goal_dim(observation, len(joints))
    return names + goal


def parity_episodes(robot: Robot, spec: ExpertSpecProtocol, module: BCPolicy, decisions: int) -> list[np.ndarray]:
    """Observation sequences of real expert episodes (validation seed) in the policy's mode."""
    cfg = EvalConfig(episodes=1, seed=VALIDATION_SEED, expert=spec)
    observation = str(module.hparams.observation)
    if observation in OBSERVER_MODES:  # the expert's own episodes, with the estimates its decisions used
        return observer_observations(robot, spec, cfg, observation, module.window, decisions)
    return expert_observations(expert_states(robot, cfg, decisions), observation, module.window)


def observer_observations(
    robot: Robot, spec: ExpertSpecProtocol, cfg: EvalConfig, observation: str, window: int, decisions: int
) -> list[np.ndarray]:
    """The observer mode's float32 observations of the offset-free expert's episodes of ``cfg``'s
    seed (its disturbance estimates as the data store them), enough for ``decisions`` rows."""
    episodes = -(-decisions // cfg.steps)
    specs, _ = specs_for(robot, cfg, range(episodes))
    expert, sim, out = spec.make_expert(robot), spec.make_sim(robot), []
    for ep in specs:
        traj = run_expert_episode(expert, sim, ep.target.position, ep.q0, ep.qd0, cfg.steps, ik=ep.target.ik)
        obs = build_observations(
            observation, traj.states, traj.targets, traj.ee_pos, traj.ik.q, window, disturbance=traj.disturbance,
            predicted=traj.predicted,
        )  # fmt: skip
        out.append(obs.astype(np.float32))
    return out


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
    checkpoint: str | Path, out: Path, formats: tuple[str, ...], register: str | None = None, log_to_mlflow: bool = True
) -> tuple[dict[str, Any], BCPolicy, Robot, ExpertSpecProtocol]:
    """The checkpoint's metadata, module, robot and expert, after refusing a non-empty or unwritable
    ``out``, formats that are none or unknown, or a ``register`` (``--register``) that cannot be
    done (before any minutes of work)."""
    try:
        options.formats(formats, tuple(FILES))
        options.writable_dir(out, "--out", empty=True)
    except InputError as exc:
        raise ExportError(str(exc)) from exc
    meta = checkpoint_meta(checkpoint)
    check_register(meta, tuple(formats), register, log_to_mlflow)
    module = load_module(checkpoint).eval()
    if not meta.get("robot_mjcf"):
        raise ExportError(f"{checkpoint} does not record its robot (not written by `mpc-clone fit`)")
    return meta, module, Robot.from_header(meta), expert_spec_from_header(meta)


def observer_entry(observer: dict | None) -> dict[str, Any]:
    """The manifest's ``observer`` (the observer mode): what a robot integration must run to build
    the ``d_hat`` columns, the offset-free expert's Luenberger observer (``core/observer.py``)."""
    if observer is None:
        return {}
    return {
        "observer": dict(observer),
        "observer_rule": "per episode: d = 0 at its start; before each decision, after the first, with the measured"
        " qd, the qd measured at the previous decision and u_delay = the command sent `delay` periods before the"
        " last one (the last one when delay is 0; zeros before the first):"
        " d += gain * ((qd - qd_prev) / dt - u_delay - d); d_hat = d. With delay > 0 the columns q, qd and"
        " q_des - q use the predicted state: from the measured q, qd, for each of the `delay` commands u sent"
        " last (oldest first; zeros before the first): q += dt * qd, then qd += dt * (u + d)",
    }


def base_manifest(
    name: str, arrays: dict[str, Any], observation: str, window: int, robot: Robot, spec: ExpertSpecProtocol,
    meta: dict[str, Any], checkpoint: str | Path, formats: tuple[str, ...], module_observer: dict | None = None,
) -> dict[str, Any]:  # fmt: skip
    """What every manifest states: input layout, units, clamp, files, robot, plant, provenance (and
    the observer mode's observer, ``module_observer``)."""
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
        # the track modes: the episode's reference (core/task.py: Reference) at the current control
        # step and these steps ahead (held at its end; a reference without preview repeats step t)
        **({"needs_reference": True, "preview_offsets": list(PREVIEW_OFFSETS)} if observation in TRACK_MODES else {}),
        **({"task": json.loads(meta["task"])} if meta.get("task") else {}),  # the training data's task
        **observer_entry(module_observer),
        "normalisation": "folded into the first and last layers: inputs raw SI, outputs raw action units",
        # JSON has no infinity: an unbounded output is null
        "action_bounds": {
            k: [float(v) if np.isfinite(v) else None for v in arrays[f"action_{k}"]] for k in ("low", "high")
        },
        "clamp": "y = max(min(y, high), low), the same in every runtime and in BCPolicy.step",
        **(
            {"goal_anchor": "y = mlp(x) - mlp(x * anchor_keep): the MLP again on [q, 0, 0], before the clamp"
             + ("; + x @ anchor_rest (the expert's rest on the goal, -d_hat)" if "anchor_rest" in arrays else "")}
            if "anchor_keep" in arrays
            else {}
        ),
        "files": {f: FILES[f] for f in formats}
        | ({"numpy_loader": "numpy_policy.py"} if "numpy" in formats else {})
        | {"robot": ROBOT_FILE},
        "robot_sha256": robot.sha256,
        "site": robot.site_name,
        "joints": joints,
        "actuation": spec.actuation,
        "control_period": spec.control_period,
        "expert": spec.to_dict(),  # any kind (no "kind" key: the linear expert)
        "expert_fingerprint": spec.fingerprint(),
        "mlflow_run_id": meta.get("mlflow_run_id"),
        "dataset": meta.get("fingerprint"),
        # the plant perturbation of the training data (domain randomisation), when it had one
        **({"training_perturbation": json.loads(meta["perturbation"])} if meta.get("perturbation") else {}),
        "checkpoint": str(checkpoint),
        "package_version": __version__,
    }


@contextmanager
def staging(out: Path) -> Iterator[Path]:
    """A temporary sibling directory of ``out``, renamed to ``out`` when the block succeeds and
    removed (with any parent directory made for it) when it fails or is interrupted."""
    out = Path(out)
    made = [d for d in [out.parent, *out.parent.parents] if not d.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            out.rmdir()  # empty: open_checkpoint refused anything else
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for d in made:  # deepest first; a directory someone else filled meanwhile stays
            try:
                d.rmdir()
            except OSError:
                break
        raise


def write_and_check(
    out: Path, arrays: dict[str, Any], robot: Robot, manifest: dict[str, Any], episodes: list[np.ndarray],
    expected: list[np.ndarray], against: str, tolerance: float, meta: dict[str, Any], log_to_mlflow: bool, t0: float,
    console: Any = None, register: str | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Write the formats, the robot and the manifest (in a staging directory); run every format on
    ``episodes`` against the ``expected`` outputs; refuse the export above ``tolerance``; record the
    parity in the manifest and only then move the files to ``out``; log them to the checkpoint's
    run, as artifacts and as an MLflow model, registered as ``register`` (a failure there is
    reported, and keeps the export: :func:`~mpc_clone.workflows.export_mlflow.log_to_run`)."""
    formats = tuple(f for f in FILES if f in manifest["files"])
    with staging(out) as tmp:
        write_formats(arrays, tmp, formats)
        (tmp / ROBOT_FILE).write_text(json.dumps(robot.header_attrs()))  # the export carries its robot
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))  # the loaders read it
        half = (arrays["action_high"].astype(np.float64) - arrays["action_low"]) / 2.0
        scale = np.where(np.isfinite(half), np.maximum(1.0, half), 1.0)  # unbounded outputs: absolute
        parity, scaled = {}, {}
        for fmt in formats:
            got = runtime_outputs(load_exported(tmp, fmt), episodes)
            diffs = [np.abs(a - b) for a, b in zip(got, expected, strict=True)]
            parity[fmt] = float(max(d.max() for d in diffs))
            scaled[fmt] = float(max((d / scale).max() for d in diffs))
        bad = {f: d for f, d in scaled.items() if not d <= tolerance}
        if bad:
            raise ExportError(
                f"export parity above {tolerance:g} ({PARITY_CRITERION}) for {bad}: the files are not"
                f" trustworthy, so nothing was written to {out}"
            )
        manifest["parity"] = {
            "max_abs_diff": parity,
            "max_scaled_diff": scaled,
            "inputs": int(sum(len(e) for e in episodes)),
            "against": against,
            "tolerance": tolerance,
            "criterion": PARITY_CRITERION,
        }
        manifest["export_seconds"] = time.perf_counter() - t0
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
    if log_to_mlflow:
        for line in log_to_run(meta, out, "compose" if manifest["kind"] == "composed" else "export", register):
            if console is not None:
                console.print(line, soft_wrap=True, markup=False, highlight=False)
            elif line.startswith("not logged") or ", but not " in line:
                logging.getLogger(__name__).warning(line)
    return manifest


def export(
    checkpoint: str | Path,
    out: str | Path,
    formats: tuple[str, ...] = tuple(FILES),
    parity_decisions: int = 10_000,
    tolerance: float = PARITY_TOLERANCE,
    log_to_mlflow: bool = True,
    console: Any = None,
    register: str | None = None,
) -> dict[str, Any]:
    """Write the exported policy of ``checkpoint`` into ``out``; returns the manifest. With
    ``log_to_mlflow``, the export is logged on the checkpoint's run (artifacts and an MLflow model);
    ``register`` also registers the model under that name (refused before any work when it cannot be)."""
    t0 = time.perf_counter()
    out = Path(out)
    if parity_decisions < 1:
        raise ExportError(f"--parity-decisions must be >= 1, got {parity_decisions} (the export needs its parity)")
    meta, module, robot, spec = open_checkpoint(checkpoint, out, formats, register, log_to_mlflow)
    arrays = module_arrays(module)
    observation = str(module.hparams.observation)
    manifest = base_manifest(
        Path(checkpoint).stem, arrays, observation, module.window, robot, spec, meta, checkpoint, formats,
        module.hparams.get("observer"),
    )  # fmt: skip
    if module.recurrent:
        manifest.update(layers=int(module.net.gru.num_layers), hidden=int(module.net.gru.hidden_size))
        manifest["hidden_state"] = "ONNX: inputs obs, h_in [layers, B, hidden]; outputs action, h_out"
    episodes = parity_episodes(robot, spec, module, parity_decisions)
    against = "BCPolicy.step on expert episodes of the validation seed" + (", stepwise" if module.recurrent else "")
    expected = module_outputs(module, episodes)
    return write_and_check(
        out, arrays, robot, manifest, episodes, expected, against, tolerance, meta, log_to_mlflow, t0, console,
        register,
    )  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="a checkpoint written by fit")
    p.add_argument("--out", required=True, help="directory to write (must not exist or be empty)")
    p.add_argument("--formats", default="numpy,onnx,torchscript", help="comma-separated subset")
    p.add_argument("--parity-decisions", type=int, default=10_000, help="in-distribution inputs of the parity check")
    add_mlflow_arguments(p)


def add_mlflow_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--no-mlflow",
        action="store_true",
        help="do not log the export to the checkpoint's MLflow run (by default: its files as artifacts and the policy"
        " as an MLflow model of the run)",
    )
    p.add_argument(
        "--register",
        default=None,
        metavar="NAME",
        help="also register the MLflow model as a new version of NAME in the Model Registry of the checkpoint's"
        " store (then `evaluate --policy models:/NAME/VERSION`)",
    )


def run(args: argparse.Namespace, console) -> None:
    formats = options.formats(args.formats, tuple(FILES))
    options.at_least(args.parity_decisions, 1, "--parity-decisions")
    try:
        manifest = export(
            args.checkpoint, args.out, formats, args.parity_decisions, log_to_mlflow=not args.no_mlflow,
            console=console, register=args.register,
        )  # fmt: skip
    except KeyboardInterrupt as exc:
        raise Interrupted(f"nothing written to {args.out}") from exc
    render_export(console, manifest, args.out)


def render_export(console, manifest: dict[str, Any], out: str | Path) -> None:
    from rich.markup import escape
    from rich.table import Table

    title = f"exported {manifest['name']} ({manifest['kind']}, {manifest['observation']}) to {out}"
    table = Table(title=escape(title))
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
