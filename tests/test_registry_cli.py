"""Policies as MLflow models through the command line: `export --register NAME` logs the policy on
its checkpoint's run and registers it; `evaluate --policy models:/NAME/VERSION` (and @ALIAS,
/latest) and `benchmark latency models:/...` read it back to the numbers of the export folder; bad
URIs, unknown names, missing stores and impossible registrations are one line, exit 2, and leave
nothing behind."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest

from mpc_clone.workflows.cli import main

FIT = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "3", "--trainer.limit_val_batches", "1"]
FIT += ["--trainer.callbacks.every_n_epochs", "null", "--trainer.callbacks.episodes", "2"]
FIT += ["--checkpoint.monitor", "val/loss"]
FIT += ["--trainer.callbacks.workers", "1", "--trainer.callbacks.latency_decisions", "0"]
EVAL = ["--episodes", "4", "--steps", "25", "--seed", "3", "--workers", "1", "--latency-decisions", "0"]


def _files(root: Path) -> set[Path]:
    return set(root.rglob("*"))


def _refused(argv, capsys, *needles, code: int = 2) -> str:
    """``mpc-clone argv`` ends with ``code`` and one line naming the problem, no traceback."""
    assert main([str(a) for a in argv]) == code
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err, captured.out + captured.err
    lines = [line for line in captured.out.strip().splitlines() if line.strip()]
    assert len(lines) <= 3, captured.out  # one message (rich may wrap it)
    flat = " ".join(captured.out.split())
    for needle in needles:
        assert needle in flat, (needle, captured.out)
    return flat


def _client(uri: str):
    return mlflow.MlflowClient(uri, registry_uri=uri)


@pytest.fixture(scope="module")
def fitted(tiny_dataset, tmp_path_factory):
    """A tiny MLP_Small checkpoint (joint_error input) whose run is in a temporary SQLite store."""
    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
    from mpc_clone.workflows.train import cli_main, config_path

    root = tmp_path_factory.mktemp("registry_cli")
    uri = f"sqlite:///{root}/mlflow.db"
    args = ["fit", "--config", config_path("mlp_small"), "--data.path", str(tiny_dataset)]
    args += ["--data.observation", "joint_error", "--checkpoint.root", str(root / "ck")]
    args += ["--trainer.logger.init_args.tracking_uri", uri]
    ckpt = cli_main(args + FIT).trainer.checkpoint_callback.best_model_path
    return {"ckpt": ckpt, "uri": uri, "run_id": checkpoint_meta(ckpt)["mlflow_run_id"], "root": root}


@pytest.fixture(scope="module")
def registered(fitted, tmp_path_factory):
    """`mpc-clone export CKPT --out DIR --register tiny-cli`, and what it printed."""
    out = tmp_path_factory.mktemp("registered") / "export"
    capture = tmp_path_factory.mktemp("capture")
    argv = ["export", fitted["ckpt"], "--out", str(out), "--parity-decisions", "100", "--register", "tiny-cli"]
    cmd = [sys.executable, "-m", "mpc_clone.workflows.cli", *argv]  # a process of its own, as a user runs it
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=capture, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return {"dir": out, "stdout": " ".join(res.stdout.split()), "stderr": res.stderr}


def test_export_register_logs_the_model_on_the_run_and_registers_it(fitted, registered):
    client = _client(fitted["uri"])
    mv = client.get_model_version("tiny-cli", "1")
    assert mv.run_id == fitted["run_id"] and mv.source.startswith("models:/m-")
    model_id = mv.source.split("/")[-1]  # the logged model the version points to
    run = client.get_run(fitted["run_id"])
    assert model_id in [o.model_id for o in run.outputs.model_outputs]  # the run's Models column
    assert client.get_logged_model(model_id).name == "policy"
    assert run.info.status == "FINISHED"  # left as the fit ended it
    assert {a.path for a in client.list_artifacts(fitted["run_id"], "export")} >= {"export/manifest.json"}
    out = registered["stdout"]
    assert f"as the model models:/{model_id} (policy)" in out
    assert f"registered as models:/tiny-cli/1 in {fitted['uri']}" in out
    # MLflow's own event lines ("Successfully registered model ...") are not the command's output
    assert "Successfully registered" not in out + registered["stderr"]


def test_evaluate_a_registered_policy_like_its_export_and_checkpoint(fitted, registered, tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    _client(fitted["uri"]).set_registered_model_alias("tiny-cli", "champion", "1")
    results = {}
    for label, policy in [
        ("uri", "models:/tiny-cli/1"), ("alias", "models:/tiny-cli@champion"), ("latest", "models:/tiny-cli/latest"),
        ("dir", str(registered["dir"])), ("ckpt", fitted["ckpt"]),
    ]:  # fmt: skip
        out = tmp_path / f"{label}.json"
        argv = ["evaluate", "--policy", policy, "--tracking-uri", fitted["uri"], *EVAL, "--out", str(out)]
        assert main(argv) == 0, label
        results[label] = json.loads(out.read_text())
    finals = {k: [e["final_error"] for e in r["per_episode"]] for k, r in results.items()}
    for label in ("uri", "alias", "latest"):
        assert results[label]["policy_uri"] == {"uri": "models:/tiny-cli/1", "alias": "models:/tiny-cli@champion",
                                                "latest": "models:/tiny-cli/latest"}[label]  # fmt: skip
        assert finals[label] == finals["dir"]  # the same export folder, the same NumPy runtime: exactly
        assert results[label]["success_rate"] == results["dir"]["success_rate"]
        assert results[label]["controller"] == results["dir"]["controller"]
    assert "policy_uri" not in results["dir"] and "policy_uri" not in results["ckpt"]
    assert results["ckpt"]["success_rate"] == results["dir"]["success_rate"]
    assert max(abs(a - b) for a, b in zip(finals["ckpt"], finals["dir"], strict=True)) < 1e-4
    assert len(set(finals["dir"])) > 1  # real, distinct episodes
    cached = list((tmp_path / "cache" / "mlflow-models").iterdir())
    assert len(cached) == 1  # one immutable model version, downloaded once for the three URIs


def test_benchmark_latency_of_a_registered_policy(fitted, registered, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "latency.json"
    argv = ["benchmark", "latency", "models:/tiny-cli/1", "--tracking-uri", fitted["uri"], "--decisions", "20"]
    assert main(argv + ["--block", "5", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["policy_uri"] == "models:/tiny-cli/1"
    assert set(result["rows"]) == {"paper_mpc", "fast_mpc", "numpy", "onnx", "torchscript"}  # every exported format
    assert Path(result["policy"]).parent.parent.parent == tmp_path / "cache" / "mlflow-models"
    capsys.readouterr()


@pytest.mark.parametrize(
    "policy, needles",
    [
        ("models:/tiny-cli/one", ["models:/tiny-cli/one: use models:/NAME/VERSION"]),
        ("models:/no-such-policy/1", ["models:/no-such-policy/1 is not in the registry of"]),
        ("models:/tiny-cli@no-such-alias", ["models:/tiny-cli@no-such-alias is not in the registry of"]),
        ("models:/", ["'models:/' is not an MLflow model URI"]),
    ],
)
@pytest.mark.parametrize("command", ["evaluate", "latency"])
def test_a_bad_or_unknown_model_uri_is_one_line(command, policy, needles, fitted, registered, tmp_path, capsys,
                                                 monkeypatch):  # fmt: skip
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    if command == "evaluate":
        argv = ["evaluate", "--policy", policy, "--tracking-uri", fitted["uri"], *EVAL, "--out", tmp_path / "e.json"]
    else:
        argv = ["benchmark", "latency", policy, "--tracking-uri", fitted["uri"], "--decisions", "10"]
    _refused(argv, capsys, *needles)
    assert _files(tmp_path) == set()  # no JSON, no cache folder, no half download, no store


def test_a_model_uri_without_its_store_creates_none(registered, tmp_path, capsys, monkeypatch):
    """The default store (sqlite:///mlruns/mlflow.db) is relative: from a directory without it, one
    line says where it looked; MLflow does not get to create an empty store there."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    _refused(["evaluate", "--policy", "models:/tiny-cli/1", "--episodes", 2], capsys,
             "the MLflow store sqlite:///mlruns/mlflow.db does not exist", "--tracking-uri")  # fmt: skip
    assert _files(tmp_path) == set()


def _no_work(monkeypatch, *targets):
    def reached(*args, **kwargs):
        raise AssertionError("the command started its work before refusing its input")

    for target in targets:
        monkeypatch.setattr(target, reached)


def test_impossible_registrations_are_refused_before_any_work(fitted, tmp_path, capsys, monkeypatch):
    import torch

    _no_work(monkeypatch, "mpc_clone.workflows.export.load_module", "mpc_clone.workflows.compose.ik_pairs")
    out = tmp_path / "x"
    base = ["export", fitted["ckpt"], "--out", out]
    _refused([*base, "--register", "x", "--no-mlflow"], capsys, "--register", "cannot be combined with --no-mlflow")
    _refused([*base, "--register", "x", "--formats", "onnx"], capsys, "add numpy to --formats")
    _refused([*base, "--register", " "], capsys, "--register needs a model name")
    compose = ["compose", fitted["ckpt"], "--out", out, "--register", "y", "--formats", "onnx,torchscript"]
    _refused(compose, capsys, "add numpy to --formats")
    # a checkpoint whose store is relative to another working directory (the default store)
    ckpt = torch.load(fitted["ckpt"], map_location="cpu", weights_only=False)
    ckpt["mpc_clone"]["mlflow_tracking_uri"] = "sqlite:///mlruns/mlflow.db"
    moved = tmp_path / "moved.ckpt"
    torch.save(ckpt, moved)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    _refused(["export", moved, "--out", out, "--register", "x"], capsys,
             "--register: the checkpoint's MLflow store sqlite:///mlruns/mlflow.db does not exist")  # fmt: skip
    assert _files(tmp_path) == {moved, elsewhere}
    before = {m.name for m in _client(fitted["uri"]).search_registered_models()}
    assert "x" not in before and "y" not in before


def test_without_register_the_model_is_on_the_run_and_no_mlflow_logs_nothing(fitted, tmp_path, capsys):
    client = _client(fitted["uri"])

    def models() -> set[str]:
        return {o.model_id for o in client.get_run(fitted["run_id"]).outputs.model_outputs}

    before, registry = models(), len(client.search_model_versions())
    argv = ["export", fitted["ckpt"], "--parity-decisions", "30", "--formats", "numpy"]
    assert main([*argv, "--out", str(tmp_path / "plain")]) == 0
    flat = " ".join(capsys.readouterr().out.split())
    new = models() - before
    assert len(new) == 1 and f"as the model models:/{new.pop()} (policy)" in flat and "registered" not in flat
    assert len(client.search_model_versions()) == registry  # logged on the run, not registered
    after = models()
    assert main([*argv, "--out", str(tmp_path / "quiet"), "--no-mlflow"]) == 0
    assert "MLflow" not in capsys.readouterr().out and models() == after


def test_mlflow_failing_at_the_model_keeps_the_export_and_says_how_to_log_it(fitted, tmp_path, capsys, monkeypatch):
    """The files reach the run, the model fails: exit 0 (the export is good), one line with the
    reason and a command that really logs and registers it later."""

    def down(*args, **kwargs):
        raise mlflow.exceptions.MlflowException("the registry is down")

    monkeypatch.setattr("mpc_clone.model_registry.log_policy_model", down)
    out = tmp_path / "kept"
    argv = ["export", fitted["ckpt"], "--out", str(out), "--parity-decisions", "30", "--formats", "numpy"]
    assert main([*argv, "--register", "later-policy"]) == 0
    text = capsys.readouterr().out
    flat = " ".join(text.split())
    assert "but not registered nor logged as an MLflow model (the registry is down)" in flat
    assert (out / "manifest.json").is_file() and (out / "policy.npz").is_file()
    assert not _client(fitted["uri"]).search_registered_models("name = 'later-policy'")
    (line,) = [line for line in text.splitlines() if "log it later with: " in line]  # one line, never wrapped
    later = line.split("log it later with: ", 1)[1]
    monkeypatch.undo()
    res = subprocess.run(shlex.split(later.replace("python", sys.executable, 1)), capture_output=True, text=True,
                         cwd=tmp_path, timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    mv = _client(fitted["uri"]).get_model_version("later-policy", "1")
    assert mv.run_id == fitted["run_id"]
