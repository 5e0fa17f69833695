"""`mpc-clone dagger` end to end at a tiny size: a round collected, a child fit, selection on validation."""

import json

import mlflow
from rich.console import Console

from mpc_clone.core.dataset import iter_episodes, validate
from mpc_clone.workflows.cli import main
from mpc_clone.workflows.dagger import DaggerSettings, run_dagger
from mpc_clone.workflows.train import config_path

CONFIG = config_path("mlp_small")

TINY_FIT = ["--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
TINY_FIT += ["--trainer.callbacks.workers", "1", "--trainer.callbacks.latency_decisions", "0"]
TINY_FIT += ["--trainer.callbacks.every_n_epochs", "null", "--checkpoint.monitor", "val/loss"]


def test_a_dagger_round_end_to_end(tiny_dataset, fitted_checkpoint, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    ckpt = fitted_checkpoint("mlp_small", "joint_error").best
    s = DaggerSettings(
        checkpoint=ckpt,
        data=[str(tiny_dataset)],
        config=CONFIG,
        out=str(tmp_path / "rounds"),
        rounds=1,
        episodes=2,
        betas=[0.5],
        max_epochs=1,
        val_episodes=2,
        workers=1,
        eval_episodes=2,
        tracking_uri=uri,
        extra_args=TINY_FIT + ["--checkpoint.root", str(tmp_path / "ck")],
    )
    result = run_dagger(Console(width=160), s)
    (round1,) = [tmp_path / "rounds" / "round-1.h5"]
    info = validate([tiny_dataset, round1])
    assert info.origins == {"expert": 20, "dagger round 1": 2}
    recs = list(iter_episodes(round1))
    assert all(r.attrs["beta"] == 0.5 and len(r) == 150 for r in recs)
    history = result["history"]
    assert [h["round"] for h in history] == [0, 1] and history[1]["labels"] == history[0]["labels"] + 300
    assert result["selected"]["round"] in (0, 1)
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("dagger")
    runs = client.search_runs([exp.experiment_id])
    parent = next(r for r in runs if r.info.run_id == result["parent_run_id"])
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(children) == 1 and children[0].data.tags["dagger_round"] == "1"
    assert len(client.get_metric_history(parent.info.run_id, "expert_labels")) == 2
    local = client.download_artifacts(parent.info.run_id, "dagger.json", str(tmp_path))
    assert json.loads(open(local).read())["selected"]["checkpoint"] == result["selected"]["checkpoint"]


def test_dagger_cli_refuses_bad_input(tmp_path, capsys):
    args = ["dagger", "--checkpoint", str(tmp_path / "none.ckpt"), "--data", str(tmp_path / "x.h5")]
    assert main(args + ["--config", CONFIG]) == 2
    assert "checkpoint not found" in capsys.readouterr().out


def test_dagger_refuses_a_bad_perturbation_before_any_work(tmp_path, capsys):
    ckpt, data = tmp_path / "a.ckpt", tmp_path / "x.h5"
    ckpt.write_bytes(b"x")
    data.write_bytes(b"x")
    args = ["dagger", "--checkpoint", str(ckpt), "--data", str(data), "--config", CONFIG, "--out", str(tmp_path / "r")]
    assert main(args + ["--perturb", "realistic,payload_rel=-1"]) == 2
    out = capsys.readouterr().out
    assert "--perturb" in out and "payload_rel" in out
    assert not (tmp_path / "r").exists()


def test_the_rounds_plants_default_to_the_datas_own():
    from mpc_clone.core.perturbation import parse_perturbation

    real = parse_perturbation("realistic,push_prob=0.02")
    s = DaggerSettings(checkpoint="a.ckpt", data=["d.h5"], config=CONFIG)
    assert s.perturbation({"perturbation": real.to_json()}) == real  # domain-randomised data: its plants
    assert s.perturbation({}).is_none and s.perturbation({"perturbation": ""}).is_none  # nominal data
    s.perturb = "mild"
    assert s.perturbation({"perturbation": real.to_json()}) == parse_perturbation("mild")  # --perturb wins
