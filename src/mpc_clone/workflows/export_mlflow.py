"""An export on its checkpoint's MLflow run: the files as run artifacts, the policy as an MLflow model.

After ``mpc-clone export`` (or ``compose``) has written its folder, :func:`log_to_run` logs it in
the store the checkpoint records (``mlflow_tracking_uri``, ``mlflow_run_id``):

* the files as artifacts of the run, under ``export/`` (``compose/`` for a composed policy, so
  neither replaces the other);
* the policy as an MLflow model of the run (:func:`mpc_clone.model_registry.log_checkpoint_export`:
  pyfunc on the NumPy runtime, signature, input example, the export folder as its artifact), named
  ``policy`` (``composed``), so it shows in the run's Models column; with ``--register NAME`` also a
  new version of ``NAME`` in the Model Registry.

MLflow failing after a good export never removes it: one line says why and gives the command that
logs it later. ``--register`` is checked before any work (:func:`check_register`).
"""

from __future__ import annotations

import shlex
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mpc_clone.core.errors import InputError

MODEL_NAMES = {"export": "policy", "compose": "composed"}  # artifact folder on the run -> model name


def missing_store(uri: str) -> bool:
    """A ``sqlite:///`` store whose file is not there from this working directory (MLflow would
    create an empty one: never done here)."""
    return uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///") :]).is_file()


def check_register(meta: dict[str, Any], formats: tuple[str, ...], register: str | None, log_to_mlflow: bool) -> None:
    """What ``--register NAME`` needs, checked before any work: MLflow logging on, a checkpoint
    with a run, the NumPy form, and the checkpoint's store reachable from here."""
    if register is None:
        return
    if not log_to_mlflow:
        raise InputError("--register logs the policy to MLflow: it cannot be combined with --no-mlflow")
    from mpc_clone.model_registry import check_register as registry_check

    registry_check(meta, formats, register)
    uri = str(meta["mlflow_tracking_uri"])
    if missing_store(uri):
        raise InputError(
            f"--register: the checkpoint's MLflow store {uri} does not exist from {Path.cwd()} (run the export"
            " from the directory of the fit, or export without --register)"
        )


@contextmanager
def quiet_mlflow() -> Iterator[None]:
    """MLflow's own event lines (``Successfully registered model``, ``Validating input example``)
    kept out of the command's output for the block: the command prints one line of its own.

    MLflow writes them to the ``sys.stderr`` of the moment through its logging stream, and its
    ``log_model`` re-enables that stream itself (so ``mlflow.utils.logging_utils.disable_logging``
    does not hold): ``sys.stderr`` is redirected instead."""
    import io
    from contextlib import redirect_stderr

    with redirect_stderr(io.StringIO()):
        yield


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]


def artifacts_later(uri: str, run_id: str, out: Path, artifact_path: str) -> str:
    return (
        f"MLFLOW_TRACKING_URI={uri} mlflow artifacts log-artifacts --local-dir {out} --run-id {run_id}"
        f" --artifact-path {artifact_path}"
    )


def model_later(uri: str, run_id: str, out: Path, model: str, register: str | None) -> str:
    """The command that logs (and registers) the export as a model later: the same library call."""
    call = f"log_policy_model({str(out)!r}, {run_id!r}, {uri!r}, register={register!r}, name={model!r})"
    return "python -c " + shlex.quote(f"from mpc_clone.model_registry import log_policy_model; print({call})")


def log_to_run(
    meta: dict[str, Any], out: Path, artifact_path: str = "export", register: str | None = None
) -> list[str]:
    """Log the export ``out`` to its checkpoint's run (artifacts, then the model; registered with
    ``register``). Never raises for MLflow: returns the lines to print (empty when the checkpoint
    records no run), each naming what happened and, for what failed, the command that does it later."""
    run_id, uri = meta.get("mlflow_run_id"), meta.get("mlflow_tracking_uri")
    if not run_id or not uri:
        return []
    out = Path(out)
    model = MODEL_NAMES.get(artifact_path, "policy")
    numpy_form = (out / "policy.npz").is_file()
    later = artifacts_later(uri, run_id, out, artifact_path)
    if numpy_form:
        later += f" and {model_later(uri, run_id, out, model, register)}"
    if missing_store(uri):  # a relative store of another working directory: never create an empty one here
        return [
            f"not logged to MLflow: the checkpoint's store {uri} does not exist from {Path.cwd()}; log it later"
            f" with: {later}"
        ]
    try:
        import mlflow

        client = mlflow.MlflowClient(uri)
        client.get_run(run_id)
        client.log_artifacts(run_id, str(out), artifact_path)
    except Exception as exc:  # MLflow raises its own, SQLAlchemy's and OS errors: the export stays
        return [
            f"not logged to MLflow run {run_id} ({_first_line(exc)}); the export in {out} is complete;"
            f" log it later with: {later}"
        ]
    if not numpy_form:  # the model runs the NumPy form (check_register refused --register without it)
        return [f"logged to MLflow run {run_id} under {artifact_path}/ (no MLflow model: the export has no NumPy form)"]
    from mpc_clone.model_registry import log_checkpoint_export

    try:
        with quiet_mlflow():
            info = log_checkpoint_export(meta, out, register=register, name=model)
    except Exception as exc:  # the files are on the run; the model is not
        what = "registered nor logged as an MLflow model" if register else "logged as an MLflow model"
        return [
            f"logged to MLflow run {run_id} under {artifact_path}/, but not {what} ({_first_line(exc)}); the"
            f" export in {out} is complete; log it later with: {model_later(uri, run_id, out, model, register)}"
        ]
    lines = [f"logged to MLflow run {run_id} under {artifact_path}/ and as the model {info['model_uri']} ({model})"]
    if info.get("registered_uri"):
        lines.append(f"registered as {info['registered_uri']} in {uri}")
    return lines
