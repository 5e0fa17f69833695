"""Exported policies as MLflow models: logged on their training run, registered, resolved back.

:func:`log_policy_model` logs an export folder (``mpc-clone export``: ``policy.npz`` +
``numpy_policy.py``, ``policy.onnx``, ``policy.pt``, ``manifest.json``, ``robot.json``) as an MLflow
model on the checkpoint's run, and with ``register`` as a new version in the Model Registry::

    model = mlflow.pyfunc.load_model("models:/NAME/1")
    actions = model.predict(obs)  # float32 [B, d] -> float32 [B, n], the NumPy runtime's numbers

Flavour: **pyfunc**, with the model's code in :mod:`mpc_clone.pyfunc_policy` (MLflow's "models from
code"), rather than MLflow's ONNX flavour, because

* ``predict`` runs the project's own NumPy runtime, so it returns exactly what ``mpc-clone evaluate
  --policy DIR`` runs (MLflow's ONNX flavour runs ONNX Runtime with its own session options, whose
  float32 results differ from the NumPy runtime in the last bits);
* a recurrent policy's hidden state is kept between calls (``params={"reset": True}`` starts new
  episodes), where the ONNX graph would make every caller pass ``h_in`` and read ``h_out``;
* the whole export folder is the model's artifact ``export``: the manifest, the robot, and every
  runtime (ONNX and TorchScript files included) travel with the registered version, and
  :func:`resolve_policy_uri` turns ``models:/NAME/VERSION`` back into an export folder that
  ``evaluate`` and ``benchmark latency`` read like any other;
* loading needs MLflow and NumPy only (``numpy_policy.py`` ships in the model's ``code/``).

The model has a tensor signature float32 ``(-1, d) -> (-1, n)`` with a ``reset`` parameter, an
input example (the first observation of two evaluation episodes of the validation seed, built in
the policy's observation mode from the export's robot), the manifest's facts as MLmodel metadata,
and pinned requirements (``mlflow``, ``numpy``). Lightning-free; MLflow is imported here, never in
the core.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError
from mpc_clone.core.exported import FILES, MANIFEST, ExportError, export_robot, manifest_expert, read_manifest

MODEL_CODE = Path(__file__).with_name("pyfunc_policy.py")
EXPORT_ARTIFACT = "export"  # the export folder inside the logged model: <model>/artifacts/export
# the project's store (the same default as callbacks.tracking.DEFAULT_TRACKING_URI, which this
# Lightning-free module cannot import)
DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"
METADATA_KEYS = (
    "name", "kind", "observation", "window", "input_dim", "output_dim", "input_names", "output_names",
    "action_units", "action_bounds", "needs_ik_target", "robot_sha256", "site", "joints", "actuation",
    "control_period", "mlflow_run_id", "dataset", "package_version",
)  # fmt: skip


class ModelURIError(InputError):
    """A ``models:/`` URI that is malformed or names nothing in the registry; the message names it."""


def default_tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)


def is_model_uri(text: str | os.PathLike) -> bool:
    """True for an MLflow model URI (``models:/...``), which :func:`resolve_policy_uri` resolves."""
    return str(text).startswith("models:/")


@contextmanager
def _mlflow_store(tracking_uri: str) -> Iterator[Any]:
    """MLflow's fluent API on ``tracking_uri`` (as tracking and registry store) for the block, the
    previous URIs restored after it; no artifact progress bars."""
    import mlflow

    before = (mlflow.get_tracking_uri(), mlflow.get_registry_uri())
    bar = os.environ.get("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR")
    os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = "false"
    mlflow.set_tracking_uri(tracking_uri)
    mlflow.set_registry_uri(tracking_uri)
    try:
        yield mlflow
    finally:
        mlflow.set_tracking_uri(before[0])
        mlflow.set_registry_uri(before[1])
        if bar is None:
            os.environ.pop("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", None)
        else:
            os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = bar


def input_example(folder: Path, manifest: dict[str, Any], episodes: int = 2) -> np.ndarray:
    """float32 ``(episodes, d)``: the first observation of evaluation episodes 0.. of the validation
    seed on the export's robot (the paper's arm when it has no ``robot.json``), in its mode."""
    from mpc_clone.core.evaluation import VALIDATION_SEED, EvalConfig, specs_for
    from mpc_clone.core.observation import ObservationBuilder
    from mpc_clone.core.robot import Robot

    robot = export_robot(folder) or Robot()
    cfg = EvalConfig(episodes=episodes, seed=VALIDATION_SEED, expert=manifest_expert(manifest))
    specs, _ = specs_for(robot, cfg, list(range(episodes)))
    builder = ObservationBuilder(str(manifest["observation"]), int(manifest["window"]), manifest.get("observer"))
    builder.reset(np.array([s.target.position for s in specs]), np.array([s.target.ik.q for s in specs]))
    states = np.array([np.concatenate([s.q0, s.qd0]) for s in specs])
    obs = builder(states, np.array([robot.fk(s.q0) for s in specs])).astype(np.float32)
    if obs.shape[1] != int(manifest["input_dim"]):
        raise ExportError(
            f"{folder}: the manifest's input_dim {manifest['input_dim']} does not fit its robot ({robot.n} joints)"
        )
    return obs


def signature(input_dim: int, output_dim: int):
    """Tensor signature float32 ``(-1, d) -> (-1, n)``, with the ``reset`` parameter."""
    from mlflow.models import ModelSignature
    from mlflow.types.schema import ParamSchema, ParamSpec, Schema, TensorSpec

    return ModelSignature(
        inputs=Schema([TensorSpec(np.dtype(np.float32), (-1, int(input_dim)))]),
        outputs=Schema([TensorSpec(np.dtype(np.float32), (-1, int(output_dim)))]),
        params=ParamSchema([ParamSpec("reset", "boolean", False)]),
    )


def log_policy_model(
    export_dir: str | Path, run_id: str, tracking_uri: str, register: str | None = None, name: str = "policy"
) -> dict[str, Any]:
    """Log the export in ``export_dir`` as an MLflow model on run ``run_id`` of ``tracking_uri``.

    Args:
        export_dir: a folder written by ``mpc-clone export`` (it must hold the NumPy form).
        run_id: the run to log on (the checkpoint's: ``manifest.json``'s ``mlflow_run_id``); its
            status and end time are left as they were.
        tracking_uri: the run's MLflow store, also used as the registry.
        register: registered model name: a new version of it is created; ``None``: not registered.
        name: the logged model's name on the run.

    Returns:
        ``model_uri`` (``models:/m-...``), ``model_id``, ``run_id``, ``registered_model``,
        ``version`` and ``registered_uri`` (``models:/NAME/VERSION``; both ``None`` unregistered).
    """
    manifest, folder = read_manifest(export_dir)
    if not (folder / FILES["numpy"]).is_file():
        raise ExportError(f"{folder} has no {FILES['numpy']}: the MLflow model runs the NumPy form (--formats numpy)")
    if register is not None and not str(register).strip():
        raise InputError("--register needs a model name")
    example = input_example(folder, manifest)
    from mpc_clone.core import numpy_policy

    with _mlflow_store(tracking_uri) as mlflow:
        from mlflow.exceptions import MlflowException

        client = mlflow.MlflowClient(tracking_uri, registry_uri=tracking_uri)
        try:
            before = client.get_run(run_id).info
        except MlflowException as exc:
            raise InputError(f"MLflow run {run_id!r} not found in {tracking_uri} ({exc.error_code})") from exc
        stage = Path(tempfile.mkdtemp(prefix="mpc-clone-model-"))
        try:  # MLflow names the artifact's folder after its source: stage the export as <stage>/export
            shutil.copytree(folder, stage / EXPORT_ARTIFACT)
            with mlflow.start_run(run_id=run_id):
                info = mlflow.pyfunc.log_model(
                    name=name,
                    python_model=str(MODEL_CODE),
                    artifacts={EXPORT_ARTIFACT: str(stage / EXPORT_ARTIFACT)},
                    code_paths=[numpy_policy.__file__],
                    signature=signature(manifest["input_dim"], manifest["output_dim"]),
                    input_example=example,
                    pip_requirements=[f"mlflow=={mlflow.__version__}", f"numpy=={np.__version__}"],
                    metadata={"mpc_clone": {k: manifest[k] for k in METADATA_KEYS if k in manifest}},
                    registered_model_name=register,
                )
        finally:  # start_run/end_run marked the run running, then finished: restore what it was
            shutil.rmtree(stage, ignore_errors=True)
            if before.status == "RUNNING":
                client.update_run(run_id, status="RUNNING")
            else:
                client.set_terminated(run_id, status=before.status, end_time=before.end_time)
        version = info.registered_model_version
        if register is not None:
            client.update_model_version(
                register, str(version),
                f"{manifest.get('name', 'policy')} ({manifest['kind']}, {manifest['observation']} input) exported"
                f" by mpc-clone {manifest.get('package_version', '?')}, run {run_id}",
            )  # fmt: skip
    return {
        "model_uri": info.model_uri,
        "model_id": info.model_id,
        "run_id": run_id,
        "registered_model": register,
        "version": None if version is None else str(version),
        "registered_uri": None if register is None else f"models:/{register}/{version}",
    }


def check_register(meta: dict[str, Any], formats: tuple[str, ...], register: str | None) -> None:
    """What ``mpc-clone export CKPT --register NAME`` checks before any work: the checkpoint has an
    MLflow run to log on, and the export includes the NumPy form the model runs."""
    if register is None:
        return
    if not str(register).strip():
        raise InputError("--register needs a model name")
    if not (meta.get("mlflow_run_id") and meta.get("mlflow_tracking_uri")):
        raise InputError("--register: the checkpoint records no MLflow run (not written by `mpc-clone fit`)")
    if "numpy" not in formats:
        raise InputError("--register: the MLflow model runs the NumPy form; add numpy to --formats")


def log_checkpoint_export(
    meta: dict[str, Any], export_dir: str | Path, register: str | None = None, name: str = "policy"
) -> dict | None:
    """After ``mpc-clone export``: the export as an MLflow model on its checkpoint's run (and a
    registered version with ``register``); ``None`` when the checkpoint has no run or the export
    no NumPy form and nothing is to be registered (:func:`check_register` refused those before)."""
    run_id, uri = meta.get("mlflow_run_id"), meta.get("mlflow_tracking_uri")
    if register is None and not (run_id and uri and (Path(export_dir) / FILES["numpy"]).is_file()):
        return None
    check_register(meta, ("numpy",) if (Path(export_dir) / FILES["numpy"]).is_file() else (), register)
    return log_policy_model(export_dir, run_id, uri, register, name=name)


def export_folder_of(model_dir: Path) -> Path:
    """The export folder inside a downloaded model: the ``export`` artifact its MLmodel names
    (``artifacts/export`` for models this module logs)."""
    import yaml

    try:
        mlmodel = yaml.safe_load((model_dir / "MLmodel").read_text())
        rel = mlmodel["flavors"]["python_function"]["artifacts"][EXPORT_ARTIFACT]["path"]
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        rel = f"artifacts/{EXPORT_ARTIFACT}"
    return model_dir / rel


def _model_version(client, uri: str, body: str, registry: str):
    """The registry's model version that ``models:/`` + ``body`` names (None for a model id)."""
    from mlflow.exceptions import MlflowException

    try:
        if "@" in body:
            model, alias = body.split("@", 1)
            return client.get_model_version_by_alias(model, alias)
        if "/" not in body:
            return None  # models:/m-<id>: a logged model, not a registry entry
        model, version = body.rsplit("/", 1)
        if version == "latest":
            versions = client.search_model_versions(f"name = '{model}'")
            if not versions:
                raise ModelURIError(f"{uri}: the registry has no versions of {model!r}")
            return max(versions, key=lambda v: int(v.version))
        if not version.isdigit():
            raise ModelURIError(f"{uri}: use models:/NAME/VERSION, models:/NAME@ALIAS or models:/NAME/latest")
        return client.get_model_version(model, version)
    except MlflowException as exc:
        raise ModelURIError(f"{uri} is not in the registry of {registry} ({exc.error_code})") from exc


def resolve_policy_uri(uri: str, tracking_uri: str | None = None, cache_dir: str | Path | None = None) -> Path:
    """The local export folder of a logged policy (``models:/NAME/VERSION``, ``models:/NAME@ALIAS``,
    ``models:/NAME/latest`` or ``models:/m-<id>``), downloaded once into the cache.

    Args:
        uri: the model URI.
        tracking_uri: the MLflow store and registry (``$MLFLOW_TRACKING_URI`` or the project's).
        cache_dir: where downloads are kept (``$MPC_CLONE_CACHE``, else ``~/.cache/mpc-clone``),
            under ``mlflow-models/<key>``; the key is the immutable model the version points to, so
            a registry rebuilt with the same names never serves a stale copy.

    Returns:
        The export folder inside the model (``<model>/artifacts/export``), as ``mpc-clone export``
        wrote it.
    """
    if not is_model_uri(uri) or len(uri) <= len("models:/"):
        raise ModelURIError(f"{uri!r} is not an MLflow model URI (models:/NAME/VERSION)")
    tracking_uri = tracking_uri or default_tracking_uri()
    if tracking_uri.startswith("sqlite:///") and not Path(tracking_uri[len("sqlite:///") :]).is_file():
        # MLflow would create an empty store (and its folder) here: say where it looked instead
        raise ModelURIError(
            f"{uri}: the MLflow store {tracking_uri} does not exist (from {Path.cwd()}): pass --tracking-uri"
            " (or set MLFLOW_TRACKING_URI) to the store the policy was registered in"
        )
    from mpc_clone.core.evaluation.cache import default_cache_dir

    with _mlflow_store(tracking_uri) as mlflow:
        from mlflow.exceptions import MlflowException

        client = mlflow.MlflowClient(tracking_uri, registry_uri=tracking_uri)
        body = uri[len("models:/") :]
        mv = _model_version(client, uri, body, tracking_uri)
        source = body if mv is None else f"{mv.name}/{mv.version}:{mv.source}:{mv.run_id}:{mv.creation_timestamp}"
        download = uri if mv is None else f"models:/{mv.name}/{mv.version}"
        key = hashlib.sha256(f"{tracking_uri}\n{source}".encode()).hexdigest()[:20]
        root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        dst = root / "mlflow-models" / key
        if not (dst / "MLmodel").is_file() or not (export_folder_of(dst) / MANIFEST).is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=dst.parent))
            try:
                mlflow.artifacts.download_artifacts(
                    download, dst_path=str(tmp), tracking_uri=tracking_uri, registry_uri=tracking_uri
                )
                if not (export_folder_of(tmp) / MANIFEST).is_file():
                    raise ExportError(f"{uri} holds no {EXPORT_ARTIFACT}/{MANIFEST}: not a policy logged by mpc-clone")
                shutil.rmtree(dst, ignore_errors=True)
                os.replace(tmp, dst)  # whole or not at all
            except MlflowException as exc:
                raise ModelURIError(f"{uri}: download from {tracking_uri} failed ({exc.error_code})") from exc
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    folder = export_folder_of(dst)
    read_manifest(folder)  # the checks every export folder passes
    return folder
