"""LightningCLI end to end: fit on a tiny HDF5, MLflow read back, test into the same run, configs."""

import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import yaml

from mpc_clone.workflows.cli import main
from mpc_clone.workflows.train_cli import cli_main

CONFIGS = sorted((Path(__file__).parent.parent / "configs").glob("*.yaml"))


def _uri(tmp_path):
    return f"sqlite:///{tmp_path}/mlruns/mlflow.db"


def _fit_args(config, data, tmp_path, *extra):
    return [
        "fit",
        "--config", str(config),
        "--data.path", str(data),
        "--trainer.max_epochs", "1",
        "--trainer.limit_train_batches", "2",
        "--trainer.limit_val_batches", "1",
        "--trainer.logger.init_args.tracking_uri", _uri(tmp_path),
        "--checkpoint.root", str(tmp_path / "checkpoints"),
        *extra,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def fitted(tiny_dataset, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit")
    cli_main(_fit_args(CONFIGS[0].parent / "mlp_deep.yaml", tiny_dataset, tmp))
    client = mlflow.MlflowClient(_uri(tmp))
    exp = client.get_experiment_by_name("paper-architectures")
    (run,) = client.search_runs([exp.experiment_id])
    return tmp, client, run


def test_fit_leaves_a_complete_mlflow_run(fitted):
    tmp, client, run = fitted
    assert run.info.status == "FINISHED" and run.info.run_name == "mlp_deep"
    assert "val/mse" in run.data.metrics and "val/direction_accuracy" in run.data.metrics
    assert "train/loss" in run.data.metrics
    params = run.data.params
    assert params["config/model.init_args.hidden_dims"] == "[256, 128, 64, 32]"
    assert params["config/data.view"] == "flat"
    tags = run.data.tags
    assert tags["model"] == "MLPPolicy" and tags["view"] == "flat" and tags["loss"] == "mse"
    assert len(tags["dataset"]) == 16
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert "config.yaml" in artifacts
    ckpts = [p for p in artifacts if p not in ("config.yaml",)]
    logged = [f.path for d in ckpts for f in client.list_artifacts(run.info.run_id, d)]
    assert any(p.endswith("last.ckpt") for p in logged) and any("best" in p for p in logged)
    local = list((tmp / "checkpoints" / run.info.run_id).glob("*.ckpt"))
    assert {p.name for p in local} >= {"last.ckpt"}
    config = yaml.safe_load(
        client.download_artifacts(run.info.run_id, "config.yaml", str(tmp)) and (tmp / "config.yaml").read_text()
    )
    assert config["model"]["class_path"] == "mpc_clone.lightning_modules.MLPPolicy"


def test_test_writes_into_the_fit_run(fitted, tiny_dataset):
    tmp, client, run = fitted
    ckpt = next((tmp / "checkpoints" / run.info.run_id).glob("best*.ckpt"))
    args = ["test", "--config", str(CONFIGS[0].parent / "mlp_deep.yaml"), "--data.path", str(tiny_dataset)]
    args += ["--ckpt_path", str(ckpt)]
    assert main(args) == 0
    again = client.get_run(run.info.run_id)
    assert "test/mse" in again.data.metrics and "test/rmse" in again.data.metrics
    runs = client.search_runs([run.info.experiment_id])
    assert len(runs) == 1  # no new run
    assert "config_test.yaml" in {a.path for a in client.list_artifacts(run.info.run_id)}


def test_checkpoint_carries_what_the_policy_expects(fitted):
    import torch

    tmp, _, run = fitted
    ckpt = torch.load(next((tmp / "checkpoints" / run.info.run_id).glob("last.ckpt")), weights_only=False)
    meta = ckpt["mpc_clone"]
    assert meta["mlflow_run_id"] == run.info.run_id
    assert meta["observation"] == "cartesian" and meta["view"] == "flat"
    assert meta["actuation"] == "computed_torque" and len(meta["robot_sha256"]) == 64


def test_missing_checkpoint_is_one_clear_error(tiny_dataset, capsys):
    args = ["test", "--config", str(CONFIGS[0].parent / "mlp_deep.yaml"), "--data.path", str(tiny_dataset)]
    assert main(args + ["--ckpt_path", "/no/such.ckpt"]) == 2
    assert "checkpoint not found: /no/such.ckpt" in capsys.readouterr().out


def test_paper_configs_exist():
    names = {p.stem for p in CONFIGS}
    expected = {f"{w}mlp_{k}" for w in ("", "win5_") for k in ("small", "medium", "deep", "deep_scaled")}
    expected |= {f"gru_{k}" for k in ("shallow", "medium", "deep", "wide")}
    assert expected <= names


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_print_config_round_trips(config, tiny_dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli_main(["fit", "--config", str(config), "--data.path", str(tiny_dataset), "--print_config"])
    assert exit_.value.code == 0
    printed = capsys.readouterr().out
    cfg = yaml.safe_load(printed)
    assert cfg["data"]["path"] == str(tiny_dataset)
    dumped = tmp_path / "printed.yaml"
    dumped.write_text(printed)
    # the printed config is accepted by fit unchanged (one batch each way: fast_dev_run)
    cli = cli_main(
        ["fit", "--config", str(dumped), "--trainer.fast_dev_run", "true"]
        + ["--trainer.logger.init_args.tracking_uri", _uri(tmp_path), "--checkpoint.root", str(tmp_path)]
    )
    assert cli.model.hparams.input_dim == cli.datamodule.obs_dim
    assert type(cli.model).expected_view == cli.datamodule.view
    assert cli.trainer.state.finished


def test_view_mismatch_is_refused(tiny_dataset, tmp_path):
    args = _fit_args(CONFIGS[0].parent / "mlp_deep.yaml", tiny_dataset, tmp_path, "--data.view", "sequence")
    with pytest.raises(ValueError, match="trains on the 'flat' view"):
        cli_main(args)


def test_ddp_on_two_cpu_processes_gives_the_same_metrics(fitted, tiny_dataset):
    """`validate` of one checkpoint: 1 process vs DDP on 2 (gloo) processes, same val/mse."""
    tmp, client, run = fitted
    ckpt = str(next((tmp / "checkpoints" / run.info.run_id).glob("last.ckpt")))
    base = [sys.executable, "-m", "mpc_clone.workflows.cli", "validate", "--config"]
    base += [str(CONFIGS[0].parent / "mlp_deep.yaml"), "--data.path", str(tiny_dataset), "--ckpt_path", ckpt]
    base += ["--data.batch_size", "30"]  # 60 validation steps: 2 batches, one per rank
    for extra in (
        [],
        ["--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu"],
    ):
        res = subprocess.run(base + extra, capture_output=True, text=True, timeout=300, cwd=tmp)
        assert res.returncode == 0, res.stderr[-3000:]
    history = client.get_metric_history(run.info.run_id, "val/mse")
    single, ddp = history[-2].value, history[-1].value
    assert ddp == pytest.approx(single, rel=1e-5)
    # and the same config trains under DDP
    fit = [sys.executable, "-m", "mpc_clone.workflows.cli"] + _fit_args(
        CONFIGS[0].parent / "mlp_deep.yaml", tiny_dataset, tmp,
        "--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu",
        "--trainer.logger.init_args.experiment_name", "ddp-check",
    )  # fmt: skip
    res = subprocess.run(fit, capture_output=True, text=True, timeout=300, cwd=tmp)
    assert res.returncode == 0, res.stderr[-3000:]
    exp = client.get_experiment_by_name("ddp-check")
    (ddp_run,) = client.search_runs([exp.experiment_id])
    assert "val/mse" in ddp_run.data.metrics
