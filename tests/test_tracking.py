"""mpc_clone.tracking: the MLflow helpers of the wing and the workflows, without Lightning or torch,
and the run-status context manager that ends a failed or interrupted run FAILED or KILLED."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mpc_clone import tracking as tr


def test_the_tracking_module_imports_neither_lightning_nor_torch(tmp_path):
    code = (
        "import sys\n"
        "from mpc_clone import tracking as tr\n"
        f"uri = 'sqlite:///{tmp_path}/mlflow.db'\n"
        "client = tr.client_for(uri)\n"
        "run = client.create_run(tr.experiment_id(uri, 'e'))\n"
        "with tr.run_status(client, run.info.run_id):\n"
        "    pass\n"
        "loaded = sorted(m for m in ('lightning', 'torch', 'pytorch_lightning') if m in sys.modules)\n"
        "assert not loaded, loaded\n"
        "assert client.get_run(run.info.run_id).info.status == 'FINISHED'\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    uri = f"sqlite:///{tmp_path_factory.mktemp('store')}/mlflow.db"
    client = tr.client_for(uri)
    return client, tr.experiment_id(uri, "status")


def _status(client, run_id: str) -> str:
    return client.get_run(run_id).info.status


def test_a_block_that_ends_normally_finishes_its_run(store):
    client, exp = store
    run_id = client.create_run(exp).info.run_id
    with tr.run_status(client, run_id):
        assert _status(client, run_id) == "RUNNING"
    assert _status(client, run_id) == "FINISHED"
    kept = client.create_run(exp).info.run_id
    with tr.run_status(client, kept, finish=False):  # the caller ends it itself
        pass
    assert _status(client, kept) == "RUNNING"


@pytest.mark.parametrize(
    "exc, status",
    [(ValueError("bad"), "FAILED"), (KeyboardInterrupt(), "KILLED"), (SystemExit(2), "FAILED")],
)
def test_a_block_that_raises_ends_its_run_and_reraises(store, exc, status):
    client, exp = store
    run_id = client.create_run(exp).info.run_id
    with pytest.raises(type(exc)), tr.run_status(client, run_id, finish=False):
        raise exc
    assert _status(client, run_id) == status


def test_a_store_that_cannot_end_the_run_does_not_hide_the_blocks_error():
    class Broken:
        def set_terminated(self, run_id, status):
            raise OSError("store gone")

    with pytest.raises(ValueError, match="the real problem"), tr.run_status(Broken(), "r"):
        raise ValueError("the real problem")


def test_status_for():
    assert tr.status_for(None) == tr.status_for(SystemExit(0)) == tr.status_for(SystemExit(None)) == "FINISHED"
    assert tr.status_for(KeyboardInterrupt()) == "KILLED"
    assert tr.status_for(RuntimeError()) == tr.status_for(SystemExit(1)) == "FAILED"


def test_a_deleted_experiment_is_one_input_error(store):
    from mpc_clone.core.errors import InputError

    client, _ = store
    gone = client.create_experiment("gone")
    client.delete_experiment(gone)
    with pytest.raises(InputError, match="'gone' is deleted: restore it"):
        tr.ensure_experiment(client, "gone")
