"""The CLI's logger and progress bar: what a fit pays per step besides training (a bar redrawn a few
times a second, MLflow metrics written in batches: same names, steps and values, fewer SQLite
writes), and how a run reused by test/validate ends."""

from __future__ import annotations

import mlflow
import pytest
from lightning.pytorch.callbacks import RichProgressBar

from mpc_clone.callbacks import MpcMLFlowLogger, MpcProgressBar


def test_the_bar_passes_on_a_batch_only_when_its_period_has_passed_or_the_loop_ends(monkeypatch):
    seen = []
    monkeypatch.setattr(RichProgressBar, "on_train_batch_end", lambda self, tr, pl, out, b, i: seen.append(i))
    monkeypatch.setattr(MpcProgressBar, "total_train_batches", property(lambda self: 10))
    bar = MpcProgressBar(updates_per_second=1e-4)  # a period of hours: only the first and the last batch
    for i in range(10):
        bar.on_train_batch_end(None, None, None, None, i)
    assert seen == [0, 9]
    seen.clear()
    every = MpcProgressBar(updates_per_second=1e9)  # a period shorter than a call: every batch
    for i in range(10):
        every.on_train_batch_end(None, None, None, None, i)
    assert seen == list(range(10))
    assert isinstance(bar, RichProgressBar)  # --trainer.enable_progress_bar false still removes it
    with pytest.raises(ValueError, match="updates_per_second"):
        MpcProgressBar(updates_per_second=0)


@pytest.fixture(scope="module")
def uri(tmp_path_factory):
    return f"sqlite:///{tmp_path_factory.mktemp('store')}/mlflow.db"


def _history(uri, run_id, key):
    return [(m.step, m.value) for m in mlflow.MlflowClient(uri).get_metric_history(run_id, key)]


def test_metrics_are_held_between_writes_and_all_written_when_the_run_ends(uri):
    logger = MpcMLFlowLogger("batched", tracking_uri=uri, flush_every_s=3600, log_model=False)
    logger.log_metrics({"train/loss_step": 1.0}, step=0)  # the first call writes at once
    run_id = logger.run_id
    assert _history(uri, run_id, "train/loss_step") == [(0, 1.0)]
    with pytest.warns(RuntimeWarning, match="Replacing eval/success@0.02 with eval/success0.02"):
        for step in (50, 100):
            logger.log_metrics({"train/loss_step": step / 100, "eval/success@0.02": 0.5}, step=step)
        assert _history(uri, run_id, "train/loss_step") == [(0, 1.0)]  # held: no write meanwhile
        logger.log_metrics({"eval/success@0.02": 0.75}, step=150)
    logger.finalize("success")
    client = mlflow.MlflowClient(uri)
    assert client.get_run(run_id).info.status == "FINISHED"
    assert _history(uri, run_id, "train/loss_step") == [(0, 1.0), (50, 0.5), (100, 1.0)]
    assert _history(uri, run_id, "eval/success0.02") == [(50, 0.5), (100, 0.5), (150, 0.75)]


def test_flush_every_0_writes_every_call_and_a_failed_run_still_gets_its_metrics(uri):
    now = MpcMLFlowLogger("batched", tracking_uri=uri, flush_every_s=0, log_model=False)
    now.log_metrics({"a": 1.0}, step=0)
    now.log_metrics({"a": 2.0}, step=1)
    assert _history(uri, now.run_id, "a") == [(0, 1.0), (1, 2.0)]
    held = MpcMLFlowLogger("batched", tracking_uri=uri, flush_every_s=3600, log_model=False)
    held.log_metrics({"a": 1.0}, step=0)
    held.log_metrics({"a": 2.0}, step=1)
    held.finalize("failed")
    assert _history(uri, held.run_id, "a") == [(0, 1.0), (1, 2.0)]
    assert mlflow.MlflowClient(uri).get_run(held.run_id).info.status == "FAILED"


def test_a_reused_run_keeps_the_status_of_its_fit_and_a_missing_one_is_one_error(uri):
    from mpc_clone.core.errors import InputError

    fit = MpcMLFlowLogger("reused", tracking_uri=uri, log_model=False)
    fit.log_metrics({"val/loss": 1.0}, step=0)
    fit.finalize("success")
    stage = MpcMLFlowLogger("reused", tracking_uri=uri, run_id=fit.run_id, log_model=False)
    stage.log_metrics({"test/mse": 2.0}, step=0)
    stage.finalize("failed")  # a test of the checkpoint that failed: the fit itself did not
    run = mlflow.MlflowClient(uri).get_run(fit.run_id)
    assert run.info.status == "FINISHED" and run.data.metrics["test/mse"] == 2.0
    gone = MpcMLFlowLogger("reused", tracking_uri=uri, run_id="0" * 32, log_model=False)
    with pytest.raises(InputError, match=f"MLflow run {'0' * 32} .* is not in the store"):
        gone.experiment  # noqa: B018 (the property does the work)


def test_run_tags_are_strings_as_a_tracking_servers_rest_api_needs(uri):
    """jsonargparse reads ``--trainer.logger.init_args.tags '{"seed": "0"}'`` as the int 0: the
    SQLite store converts it, a server's REST store refused it (every study trial failed there)."""
    from mlflow.entities import RunTag

    logger = MpcMLFlowLogger(tracking_uri=uri, tags={"seed": 0, "fraction": 0.5, "config": "mlp_deep"})
    assert logger.tags == {"seed": "0", "fraction": "0.5", "config": "mlp_deep"}
    for key, value in logger.tags.items():
        RunTag(key, value).to_proto()  # what the REST store sends (raised TypeError for an int)
    with pytest.raises(TypeError):
        RunTag("seed", 0).to_proto()


def test_retry_waits_out_a_lock_and_a_row_another_process_created_but_nothing_else(monkeypatch):
    """Two study trials on the same data log the same dataset input at the same moment: SQLite's
    unique constraint fails for one of them, whose retry then finds and links the row."""
    import pytest

    from mpc_clone import tracking as tr

    monkeypatch.setattr(tr.time, "sleep", lambda s: None)
    for message in ("database is locked", "(sqlite3.IntegrityError) UNIQUE constraint failed: datasets.digest"):
        calls = []

        def flaky(x, message=message, calls=calls):
            calls.append(x)
            if len(calls) == 1:
                raise RuntimeError(message)
            return x * 2

        assert tr.retry(flaky, 21) == 42 and calls == [21, 21]
    calls = []

    def broken():
        calls.append(1)
        raise ValueError("no such run")

    with pytest.raises(ValueError, match="no such run"):
        tr.retry(broken)
    assert calls == [1]  # not retried
