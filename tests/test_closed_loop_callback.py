"""ClosedLoopEvalCallback in a real fit: eval metrics, figures and JSON land in the MLflow run."""

import json
from pathlib import Path

import mlflow

from mpc_clone.callbacks import ClosedLoopEvalCallback
from mpc_clone.workflows.train import cli_main

CONFIG = Path(__file__).parent.parent / "configs" / "mlp_deep.yaml"


def test_fit_with_the_callback_logs_closed_loop_results(tiny_dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    cli = cli_main(
        ["fit", "--config", str(CONFIG), "--data.path", str(tiny_dataset)]
        + ["--trainer.max_epochs", "2", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
        + ["--trainer.logger.init_args.tracking_uri", uri, "--checkpoint.root", str(tmp_path / "ckpt")]
        + ["--trainer.callbacks.episodes", "4", "--trainer.callbacks.workers", "1"]
        + ["--trainer.callbacks.latency_decisions", "50", "--trainer.callbacks.every_n_epochs", "2"]
        + ["--trainer.callbacks.periodic_episodes", "2"]
        # the periodic evaluation (every 2nd epoch, validation seed) is what ModelCheckpoint selects on
        + ["--checkpoint.monitor", "val/success@0.02", "--checkpoint.mode", "max"]
    )
    callback = next(c for c in cli.trainer.callbacks if isinstance(c, ClosedLoopEvalCallback))
    assert callback.result is not None and callback.result.summary["episodes"] == 4
    assert callback.result.summary["seed"] == 0 and callback.validation_seed != 0  # selection never sees seed 0
    assert "val/success@0.02" in cli.trainer.callback_metrics  # logged during training
    assert cli.trainer.checkpoint_callback.best_model_score is not None
    assert "epoch=01" in cli.trainer.checkpoint_callback.best_model_path or "best-01" in (
        cli.trainer.checkpoint_callback.best_model_path
    )  # the only evaluated epoch beats the placeholder of epoch 0

    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("paper-architectures").experiment_id])
    metrics = run.data.metrics
    # MLflow forbids "@" in metric names: Lightning stores eval/success@0.02 as eval/success0.02
    for key in (
        "eval/success0.02",
        "eval/success0.05",
        "eval/mean_final_error_m",
        "expert/success0.02",
        "eval/latency_us_p50",
    ):
        assert key in metrics, key
    assert metrics["expert/success0.02"] == callback.expert["success_rate"]["0.02"]
    # the periodic evaluation reached MLflow once (epoch 2), the carried values never did
    assert len(client.get_metric_history(run.info.run_id, "val/success0.02")) == 1
    assert len(client.get_metric_history(run.info.run_id, "eval/success0.02")) == 1  # final
    assert "eval/cost_ratio_median" in metrics and "eval/success_lower950.02" in metrics
    # the paper's definition, from the evaluator's summary (the names the study's report reads)
    summary = callback.result.summary
    for tier in ("0.02", "0.03", "0.05"):
        assert metrics[f"eval/paper_success{tier}"] == summary["paper_success_rate"][tier]
    files = {f.path for f in client.list_artifacts(run.info.run_id, "eval")}
    for name in (
        "success_by_tolerance.png",
        "final_error_cdf.png",
        "latency.png",
        "error_over_time.png",
        "policy.json",
        "expert.json",
    ):
        assert f"eval/{name}" in files, name
    local = Path(client.download_artifacts(run.info.run_id, "eval/policy.json", str(tmp_path)))
    data = json.loads(local.read_text())
    assert data["episodes"] == 4 and len(data["per_episode"]) == 4 and data["observation"] == "joint_error"


def test_monitoring_eval_metrics_needs_a_periodic_evaluation(tiny_dataset, tmp_path):
    import pytest

    args = ["fit", "--config", str(CONFIG), "--data.path", str(tiny_dataset), "--trainer.max_epochs", "1"]
    args += ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp_path}/m.db"]
    args += ["--trainer.callbacks.every_n_epochs", "null", "--checkpoint.monitor", "val/success@0.02"]
    with pytest.raises(ValueError, match="every_n_epochs is not set"):
        cli_main(args)


def test_monitoring_the_report_seed_is_refused(tiny_dataset, tmp_path):
    import pytest

    args = ["fit", "--config", str(CONFIG), "--data.path", str(tiny_dataset), "--trainer.max_epochs", "1"]
    args += ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp_path}/m.db"]
    args += ["--checkpoint.monitor", "eval/success@0.02"]
    with pytest.raises(ValueError, match="validation seed"):
        cli_main(args)
