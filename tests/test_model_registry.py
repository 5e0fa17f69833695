"""Exported policies as MLflow models: logged on the checkpoint's run, registered, loaded with
`mlflow.pyfunc.load_model("models:/NAME/1")` to the NumPy runtime's actions exactly, and resolved
back to an export folder that evaluates to the same per-episode final errors."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import partial
from pathlib import Path

import mlflow
import numpy as np
import pytest

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, evaluate
from mpc_clone.core.exported import load_exported
from mpc_clone.model_registry import (
    DEFAULT_TRACKING_URI,
    ModelURIError,
    check_register,
    is_model_uri,
    log_checkpoint_export,
    log_policy_model,
    resolve_policy_uri,
)


@pytest.fixture(scope="module")
def exported(fitted_checkpoint, tmp_path_factory):
    """The session's tiny MLP_Small checkpoint (joint_error input, a temporary SQLite store), exported."""
    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
    from mpc_clone.workflows.export import export

    fitted = fitted_checkpoint("mlp_small", "joint_error")
    root = tmp_path_factory.mktemp("registry")
    out = root / "tiny_export"  # any folder name (MLflow would name the model's artifact after it)
    export(fitted.best, out, parity_decisions=150, log_to_mlflow=False)
    meta = checkpoint_meta(fitted.best)
    assert meta["mlflow_tracking_uri"] == fitted.uri and meta["mlflow_run_id"] == fitted.run_id
    return {"dir": out, "run_id": meta["mlflow_run_id"], "uri": fitted.uri, "root": root}


@pytest.fixture(scope="module")
def registered(exported):
    return log_policy_model(exported["dir"], exported["run_id"], exported["uri"], register="tiny-policy")


def real_observations(folder, episodes: int = 4, steps: int = 30) -> np.ndarray:
    """Observations the policy meets in closed loop (expert-free: the policy's own rollouts)."""
    from mpc_clone.core.evaluation.controllers import PolicyController
    from mpc_clone.core.robot import Robot

    seen = []

    class Recording(PolicyController):
        def act(self, step):
            seen.append(self.observe(step)[step.active].astype(np.float32))
            return super().act(step)

    robot = Robot()
    evaluate(robot, lambda r: Recording(load_exported(folder, "numpy"), r), EvalConfig(episodes, steps, seed=3),
             latency_decisions=0)  # fmt: skip
    return np.concatenate(seen)


def test_the_model_is_on_the_run_and_in_the_registry(exported, registered, tmp_path):
    client = mlflow.MlflowClient(exported["uri"], registry_uri=exported["uri"])
    run = client.get_run(exported["run_id"])
    assert run.info.status == "FINISHED"  # left as the fit ended it
    assert registered["model_id"] in [o.model_id for o in run.outputs.model_outputs]  # the run's Models column
    assert registered["version"] == "1" and registered["registered_uri"] == "models:/tiny-policy/1"
    mv = client.get_model_version("tiny-policy", "1")
    assert mv.run_id == exported["run_id"] and "joint_error" in mv.description
    manifest = json.loads((exported["dir"] / "manifest.json").read_text())
    before = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(exported["uri"])  # get_model_info reads the process's store, not the client's
    try:
        info = mlflow.models.get_model_info(registered["model_uri"])
    finally:
        mlflow.set_tracking_uri(before)
    sig = info.signature.to_dict()
    assert json.loads(sig["inputs"]) == [{"type": "tensor", "tensor-spec": {"dtype": "float32", "shape": [-1, 9]}}]
    assert json.loads(sig["outputs"]) == [{"type": "tensor", "tensor-spec": {"dtype": "float32", "shape": [-1, 3]}}]
    assert json.loads(sig["params"])[0]["name"] == "reset"
    assert info.saved_input_example_info is not None
    assert info.metadata["mpc_clone"]["input_names"] == manifest["input_names"]
    before = mlflow.get_tracking_uri(), mlflow.get_registry_uri()
    mlflow.set_tracking_uri(exported["uri"])  # a models:/ URI resolves in the process's stores (an earlier
    mlflow.set_registry_uri(exported["uri"])  # test of this worker may have left others there)
    try:
        local = mlflow.artifacts.download_artifacts(
            registered["model_uri"], dst_path=str(tmp_path), tracking_uri=exported["uri"]
        )
    finally:
        mlflow.set_tracking_uri(before[0])
        mlflow.set_registry_uri(before[1])
    files = {p.relative_to(local).as_posix() for p in Path(local).rglob("*") if p.is_file()}
    want = {"MLmodel", "input_example.json", "code/numpy_policy.py", "pyfunc_policy.py"}
    want |= {f"artifacts/export/{f}" for f in ("manifest.json", "robot.json", "policy.npz", "policy.onnx", "policy.pt")}
    assert want <= files, sorted(files)


def test_the_registered_model_predicts_the_numpy_runtimes_actions(exported, registered):
    obs = real_observations(exported["dir"])
    mlflow.set_tracking_uri(exported["uri"])
    mlflow.set_registry_uri(exported["uri"])
    try:
        model = mlflow.pyfunc.load_model("models:/tiny-policy/1")
    finally:
        mlflow.set_tracking_uri(DEFAULT_TRACKING_URI)
        mlflow.set_registry_uri(DEFAULT_TRACKING_URI)
    got = model.predict(obs)
    want = load_exported(exported["dir"], "numpy")(obs)
    assert got.dtype == np.float32 and got.shape == (len(obs), 3)
    np.testing.assert_array_equal(got, want)  # exactly: the same NumPy code on the same float32 arrays
    assert np.ptp(got, axis=0).min() > 0  # the inputs really vary
    with pytest.raises(Exception, match="9"):
        model.predict(np.zeros((2, 8), np.float32))


def test_a_recurrent_policy_keeps_its_hidden_state_between_calls(exported, tmp_path):
    """One predict per control step of the same episodes; params={"reset": True} starts new ones."""
    from tests.test_gym_env import tiny_export

    folder = tiny_export(tmp_path / "gru", "gru", "cartesian_error", 3)
    info = log_policy_model(folder, exported["run_id"], exported["uri"], register="tiny-gru")
    mlflow.set_tracking_uri(exported["uri"])
    mlflow.set_registry_uri(exported["uri"])
    try:
        model = mlflow.pyfunc.load_model(info["registered_uri"])
    finally:
        mlflow.set_tracking_uri(DEFAULT_TRACKING_URI)
        mlflow.set_registry_uri(DEFAULT_TRACKING_URI)
    steps = np.random.default_rng(1).normal(0, 0.5, (6, 2, 12)).astype(np.float32)
    runtime = load_exported(folder, "numpy")
    for _ in range(2):  # twice: the reset really clears the state
        runtime.reset(2)
        got = [model.predict(x, params={"reset": t == 0}) for t, x in enumerate(steps)]
        want = [runtime(x) for x in steps]
        np.testing.assert_array_equal(np.stack(got), np.stack(want))
    first = model.predict(steps[0], params={"reset": True})
    np.testing.assert_array_equal(first, got[0])
    assert not np.array_equal(model.predict(steps[0]), first)  # the same input, a moved-on hidden state


def test_the_model_loads_with_mlflow_and_numpy_only(exported, registered, tmp_path):
    """A fresh process that cannot import mpc_clone loads the registered version and predicts."""
    code = (
        "import sys, mlflow, numpy as np; sys.modules['mpc_clone'] = None; sys.modules['torch'] = None\n"
        f"mlflow.set_tracking_uri({exported['uri']!r}); mlflow.set_registry_uri({exported['uri']!r})\n"
        "m = mlflow.pyfunc.load_model('models:/tiny-policy/1')\n"
        "print(m.predict(np.zeros((2, 9), np.float32)).shape)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "(2, 3)"


def test_a_resolved_uri_evaluates_like_the_export(exported, registered, tmp_path, paper_robot):
    folder = resolve_policy_uri("models:/tiny-policy/1", exported["uri"], cache_dir=tmp_path)
    assert (folder / "manifest.json").read_text() == (exported["dir"] / "manifest.json").read_text()
    assert resolve_policy_uri("models:/tiny-policy/latest", exported["uri"], cache_dir=tmp_path) == folder  # cached
    cfg = EvalConfig(episodes=4, steps=40, seed=2)
    runs = [evaluate(paper_robot, partial(load_exported, f, "numpy"), cfg, latency_decisions=0)
            for f in (exported["dir"], folder)]  # fmt: skip
    assert [e.final_error for e in runs[0].episodes] == [e.final_error for e in runs[1].episodes]
    assert runs[0].summary["success_rate"] == runs[1].summary["success_rate"]
    by_id = resolve_policy_uri(registered["model_uri"], exported["uri"], cache_dir=tmp_path)
    assert (by_id / "policy.npz").read_bytes() == (folder / "policy.npz").read_bytes()


def test_a_second_registration_is_a_new_version(exported, registered, tmp_path):
    second = log_policy_model(exported["dir"], exported["run_id"], exported["uri"], register="tiny-policy")
    assert second["version"] == "2" and second["model_id"] != registered["model_id"]
    folder = resolve_policy_uri("models:/tiny-policy/latest", exported["uri"], cache_dir=tmp_path)
    assert folder.parent.parent != resolve_policy_uri("models:/tiny-policy/1", exported["uri"], cache_dir=tmp_path)
    unregistered = log_policy_model(exported["dir"], exported["run_id"], exported["uri"])
    assert unregistered["version"] is None and unregistered["model_uri"].startswith("models:/m-")


def test_bad_input_is_one_clear_error(exported, registered, tmp_path):
    uri = exported["uri"]
    assert is_model_uri("models:/x/1") and not is_model_uri(str(exported["dir"]))
    with pytest.raises(ModelURIError, match="not in the registry"):
        resolve_policy_uri("models:/no-such-policy/1", uri, cache_dir=tmp_path)
    with pytest.raises(ModelURIError, match="not an MLflow model URI"):
        resolve_policy_uri("runs:/abc/policy", uri, cache_dir=tmp_path)
    with pytest.raises(ModelURIError, match="models:/NAME/VERSION"):
        resolve_policy_uri("models:/tiny-policy/one", uri, cache_dir=tmp_path)
    with pytest.raises(InputError, match="not found"):
        log_policy_model(exported["dir"], "0" * 32, uri)
    with pytest.raises(InputError, match="no manifest.json"):
        log_policy_model(tmp_path, exported["run_id"], uri)
    assert not any((tmp_path / "mlflow-models").glob(".*"))  # no half-downloaded folder left behind


def test_the_export_commands_helpers(exported, tmp_path):
    """`export --register` checks before any work, then logs on the checkpoint's run."""
    meta = {"mlflow_run_id": exported["run_id"], "mlflow_tracking_uri": exported["uri"]}
    with pytest.raises(InputError, match="records no MLflow run"):
        check_register({}, ("numpy",), "x")
    with pytest.raises(InputError, match="add numpy to --formats"):
        check_register(meta, ("onnx",), "x")
    with pytest.raises(InputError, match="needs a model name"):
        check_register(meta, ("numpy",), " ")
    check_register(meta, ("numpy", "onnx"), "x")
    check_register({}, ("onnx",), None)  # nothing to register: nothing to check
    assert log_checkpoint_export({}, exported["dir"]) is None  # no run: the export stays a folder
    info = log_checkpoint_export(meta, exported["dir"], register="ckpt-policy")
    assert info["registered_uri"] == "models:/ckpt-policy/1" and info["run_id"] == exported["run_id"]
    assert log_checkpoint_export(meta, exported["dir"])["version"] is None  # logged on the run, not registered


def test_the_modules_are_lightning_free():
    """The registry and LeRobot modules import neither Lightning nor torch (MLflow only when used)."""
    code = (
        "import sys\n"
        "import mpc_clone.model_registry, mpc_clone.lerobot_format\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'lightning', 'torch', 'mlflow'}))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "[]"
