"""A controller defined in this file, passed by import path (``tests.test_user_expert:factory``):
generate -> fit -> evaluate on it, its record in every file, and one clear error for a wrong path
or a wrong action.

The worker processes import this file to build the controller: its module-level imports stay
light (the CLI, Lightning and h5py are imported inside the tests).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

CONFIG = str(Path(__file__).parent.parent / "configs" / "mlp_small.yaml")
HERE = "tests.test_user_expert"
TINY = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
TINY += ["--trainer.log_every_n_steps", "1", "--trainer.callbacks.every_n_epochs", "null"]
TINY += ["--trainer.callbacks.episodes", "2", "--trainer.callbacks.workers", "1"]
TINY += ["--trainer.callbacks.latency_decisions", "0", "--checkpoint.monitor", "val/loss"]


class PD:
    """A joint PD on the IK answer, in computed-torque units (a joint acceleration), with its own
    objective: the squared Cartesian error (the evaluator's cost ratio is measured on it)."""

    def __init__(self, robot, kp: float = 30.0):
        self.n, self.kp, self.kd = robot.n, float(kp), 2.0 * np.sqrt(kp)

    def reset(self, target):
        self.q = np.asarray(target.ik.q)

    def act(self, sim):
        x = sim.state()
        return np.clip(self.kp * (self.q - x[: self.n]) - self.kd * x[self.n :], -20.0, 20.0)

    def stage_cost(self, x, ee, u, target):
        return float(np.sum((ee - target.position) ** 2))

    def terminal_cost(self, x, ee, target):
        return 10.0 * float(np.sum((ee - target.position) ** 2))


def factory(robot, kp: float = 30.0) -> PD:
    return PD(robot, kp)


def wrong_shape(robot):
    class Wide(PD):
        def act(self, sim):
            return np.zeros(self.n + 1)

    return Wide(robot)


def _lines(text: str) -> list[str]:
    return [line for line in text.strip().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """generate (2 workers) -> fit on it: the data, the checkpoint, the tmp directory."""
    from mpc_clone.workflows.cli import main
    from mpc_clone.workflows.train import cli_main

    tmp = tmp_path_factory.mktemp("user_expert")
    with pytest.MonkeyPatch.context() as mp:  # the fit's closed-loop evaluation caches the controller's result
        mp.setenv("MPC_CLONE_CACHE", str(tmp / "cache"))
        return _pipeline(tmp, main, cli_main)


def _pipeline(tmp, main, cli_main):
    data = tmp / "pd.h5"
    argv = ["generate", "--expert", f"{HERE}:factory", "--expert-option", "kp=40", "--out", str(data)]
    argv += ["--episodes", "6", "--steps", "20", "--seed", "0", "--workers", "2"]
    assert main(argv) == 0
    uri = f"sqlite:///{tmp}/mlflow.db"
    fit = ["fit", "--config", CONFIG, "--data.path", str(data), *TINY, "--trainer.logger.init_args.tracking_uri", uri]
    cli = cli_main([*fit, "--checkpoint.root", str(tmp / "ckpt")])
    return data, cli.trainer.checkpoint_callback.last_model_path, tmp


def test_the_data_records_the_controller_and_holds_its_actions(pipeline, paper_robot):
    import h5py

    from mpc_clone.core.experts.registry import expert_spec, expert_spec_from_header

    data, _, _ = pipeline
    with h5py.File(data, "r") as f:
        header = dict(f.attrs)
        first = f["episodes"][sorted(f["episodes"])[0]]
        states, actions, q_target = first["states"][()], first["actions"][()], first["q_target"][()]
    params = json.loads(header["expert_params"])
    assert params["kind"] == "user" and params["path"] == f"{HERE}:factory" and params["options"] == {"kp": 40}
    assert len(params["source_sha256"]) == 64 and header["actuation"] == "computed_torque"
    spec = expert_spec_from_header(header)
    assert spec.fingerprint() == expert_spec(f"{HERE}:factory", {"kp": 40}).fingerprint()
    assert spec.fingerprint() != expert_spec(f"{HERE}:factory", {"kp": 41}).fingerprint()
    # the labels are the controller's actions at the recorded states
    expected = np.clip(40 * (q_target - states[:, :3]) - 2 * np.sqrt(40) * states[:, 3:], -20, 20)
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-5)


def test_fit_then_evaluate_against_the_controller(pipeline, tmp_path, capsys, monkeypatch):
    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
    from mpc_clone.workflows.cli import main

    data, ckpt, _ = pipeline
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    assert json.loads(checkpoint_meta(ckpt)["expert_params"])["path"] == f"{HERE}:factory"
    out = tmp_path / "eval.json"
    argv = ["evaluate", "--policy", ckpt, "--episodes", "2", "--steps", "30", "--workers", "1"]
    assert main([*argv, "--latency-decisions", "20", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    expert = result["expert_reference"]
    assert expert["expert_kind"] == "user" and expert["expert"]["options"] == {"kp": 40}
    assert result["expert_fingerprint"] == expert["expert_fingerprint"]
    # the cost ratio is on the controller's own objective
    assert result["cost_objective"].startswith(f"{HERE}:factory") and result["cost_ratio"]["episodes"] == 2
    assert expert["latency_us"]["p50"] > 0  # the controller timed beside the policy
    capsys.readouterr()
    # and the controller alone, by its path
    assert main(["evaluate", "--policy", "expert", "--expert", f"{HERE}:factory", "--episodes", "2",
                 "--steps", "60", "--workers", "1", "--latency-decisions", "0"]) == 0  # fmt: skip


def test_a_wrong_import_path_is_one_error_and_leaves_no_file(tmp_path, capsys):
    from mpc_clone.workflows.cli import main

    out = tmp_path / "x.h5"
    argv = ["generate", "--expert", f"{HERE}:no_factory", "--out", str(out), "--episodes", "2", "--seed", "0"]
    assert main(argv) == 2
    text = capsys.readouterr().out
    assert len(_lines(text)) == 1 and f"expert {HERE}:no_factory" in text and "Traceback" not in text
    assert "no attribute 'no_factory'" in " ".join(text.split())
    assert not out.exists()


@pytest.mark.parametrize("command", ["generate", "evaluate"])
def test_a_controller_of_the_wrong_shape_is_one_error_before_any_work(command, tmp_path, capsys, monkeypatch):
    from mpc_clone.workflows.cli import main

    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / ("x.h5" if command == "generate" else "x.json")
    if command == "generate":
        argv = ["generate", "--out", str(out), "--seed", "0", "--workers", "2"]
    else:
        argv = ["evaluate", "--policy", "expert", "--out", str(out), "--workers", "2"]
    assert main([*argv, "--episodes", "4", "--expert", f"{HERE}:wrong_shape"]) == 2
    text = " ".join(capsys.readouterr().out.split())
    assert f"error: expert {HERE}:wrong_shape: act returned shape (4,), expected (3,)" in text
    assert "Traceback" not in text and not out.exists()


def test_expert_flags_with_a_checkpoint_are_refused(pipeline, capsys):
    from mpc_clone.workflows.cli import main

    _, ckpt, _ = pipeline
    assert main(["evaluate", "--policy", ckpt, "--expert", "nmpc", "--episodes", "1"]) == 2
    assert "--expert chooses the expert of --policy expert" in " ".join(capsys.readouterr().out.split())


def test_benchmark_expert_times_the_controller_beside_the_linear_expert(capsys):
    from mpc_clone.workflows.cli import main

    argv = ["benchmark", "expert", "--episodes", "1", "--latency-episodes", "1"]
    assert main([*argv, "--expert", f"{HERE}:factory", "--expert-episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert f"{HERE}:factory beside the linear expert: 2 paper-protocol episodes" in " ".join(out.split())
    rows = [line for line in out.splitlines() if line.startswith(("…", "linear MPC"))]
    assert len(rows) == 2 and rows[0].startswith("…ts.test_user_expert:factory")  # its plant is the linear default
