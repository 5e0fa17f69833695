"""What MLflow 3's UI reads: experiments tagged as model training (so the UI opens on runs and charts,
not the GenAI view) and each fit run's dataset input (the runs table's Dataset column)."""

from __future__ import annotations

import json
from pathlib import Path

import mlflow
import pytest

from mpc_clone.core.dataset import validate
from mpc_clone.tracking import EXPERIMENT_KIND_TAG, MODEL_TRAINING_KIND, ensure_experiment
from mpc_clone.workflows.train import cli_main

CONFIG = str(Path(__file__).parent.parent / "configs" / "mlp_small.yaml")
TINY = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
TINY += ["--trainer.log_every_n_steps", "1"]  # 2 batches: no "smaller than the logging interval"
TINY += ["--trainer.callbacks.every_n_epochs", "null", "--trainer.callbacks.episodes", "2"]
TINY += [
    "--trainer.callbacks.workers",
    "1",
    "--trainer.callbacks.latency_decisions",
    "0",
    "--checkpoint.monitor",
    "val/loss",
]


def _fit(data, uri, root, experiment):
    args = ["fit", "--config", CONFIG, "--data.path", str(data), *TINY]
    args += ["--trainer.logger.init_args.tracking_uri", uri, "--trainer.logger.init_args.experiment_name", experiment]
    return cli_main(args + ["--checkpoint.root", str(root)])


@pytest.fixture(scope="module")
def store(tiny_dataset, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ui")
    uri = f"sqlite:///{tmp}/mlflow.db"
    client = mlflow.MlflowClient(uri)
    # an experiment that exists before the fit, untagged (as made by an older mpc-clone)
    client.create_experiment("older", (tmp / "artifacts").as_uri())
    _fit(tiny_dataset, uri, tmp / "checkpoints", "fresh")
    _fit(tiny_dataset, uri, tmp / "checkpoints", "older")
    return client


@pytest.mark.parametrize("name", ["fresh", "older"])
def test_fit_experiments_are_tagged_as_model_training(store, name):
    exp = store.get_experiment_by_name(name)
    assert exp.tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING_KIND == "custom_model_development"


def test_every_fit_run_logs_its_dataset_as_an_input(store, tiny_dataset):
    info = validate(tiny_dataset)
    for name in ("fresh", "older"):
        (run,) = store.search_runs([store.get_experiment_by_name(name).experiment_id])
        (inp,) = run.inputs.dataset_inputs
        ds = inp.dataset
        assert (ds.name, ds.digest, ds.source_type) == ("tiny", info.fingerprint, "local")
        assert ds.digest == run.data.tags["dataset"]  # the same fingerprint as the run's tag
        assert json.loads(ds.source) == {"uri": str(Path(tiny_dataset).resolve())}
        spec = json.loads(ds.schema)["mlflow_tensorspec"]
        features = {f["name"]: f["tensor-spec"] for f in json.loads(spec["features"])}
        (target,) = json.loads(spec["targets"])
        assert features["states"] == {"dtype": "float32", "shape": [-1, 6]}
        assert features["targets"]["shape"] == [-1, 3] and features["valid"]["dtype"] == "bool"
        assert target["name"] == "actions" and target["tensor-spec"] == {"dtype": "float32", "shape": [-1, 3]}
        profile = json.loads(ds.profile)
        assert (profile["episodes"], profile["samples"], profile["origins"]) == (20, 600, {"expert": 20})
        assert {(t.key, t.value) for t in inp.tags} == {("mlflow.data.context", "training")}


def test_existing_kinds_chosen_by_someone_are_kept_and_guesses_replaced(tmp_path):
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    chosen = client.create_experiment("chosen", tags={EXPERIMENT_KIND_TAG: "genai_development"})
    guessed = client.create_experiment("guessed", tags={EXPERIMENT_KIND_TAG: "genai_development_inferred"})
    assert ensure_experiment(client, "chosen") == chosen
    assert ensure_experiment(client, "guessed") == guessed
    assert client.get_experiment(chosen).tags[EXPERIMENT_KIND_TAG] == "genai_development"
    assert client.get_experiment(guessed).tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING_KIND
    new = ensure_experiment(client, "new", (tmp_path / "artifacts").as_uri())
    assert client.get_experiment(new).tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING_KIND
    assert ensure_experiment(client, "new") == new


def test_the_dagger_parent_run_experiment_is_tagged(tmp_path):
    from mpc_clone.workflows.dagger import DaggerSettings, ParentRun

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    s = DaggerSettings(checkpoint="c.ckpt", data=["d.h5"], config=CONFIG, experiment="dagger", tracking_uri=uri)
    parent = ParentRun(s)
    exp = parent.client.get_experiment(parent.client.get_run(parent.run_id).info.experiment_id)
    assert exp.name == "dagger" and exp.tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING_KIND


def test_a_dagger_parent_run_carries_its_callers_tags_from_creation(tmp_path):
    """A study's DAgger trial is findable by its key even when it is killed mid-round."""
    from mpc_clone.workflows.dagger import DaggerSettings, ParentRun

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    tags = {"study_key": "fid/dagger/cartesian_error/f1/s0", "mlflow.parentRunId": "p"}
    s = DaggerSettings(checkpoint="c.ckpt", data=["d.h5"], config=CONFIG, tracking_uri=uri, tags=tags)
    parent = ParentRun(s)
    run = parent.client.get_run(parent.run_id)
    assert run.data.tags["kind"] == "dagger" and tags.items() <= run.data.tags.items()
