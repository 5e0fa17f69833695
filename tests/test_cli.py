import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mpc_clone.core.evaluation import TOLERANCES
from mpc_clone.workflows.benchmark.expert import FAST_BOX_ROW, FAST_ROW, PAPER_ROW, STRICT_ROW, bench_expert
from mpc_clone.workflows.cli import main
from mpc_clone.workflows.train import config_path


def test_benchmark_expert_prints_ratio_and_success(capsys):
    assert main(["benchmark", "expert", "--episodes", "2", "--latency-episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "the paper's MPC as it ran / ours at p50" in out and "OSQP defaults" in out
    assert "computed_torque" in out and "bias" in out


def test_benchmark_expert_compares_like_with_like(paper_robot):
    b = bench_expert(paper_robot, episodes=1, latency_episodes=1)
    assert set(b.latency_us) == {FAST_ROW, FAST_BOX_ROW, PAPER_ROW, STRICT_ROW}
    assert b.solves == 150 and b.ratio_p50 == b.latency_us[PAPER_ROW]["p50"] / b.latency_us[FAST_ROW]["p50"]
    assert b.max_control_diff < 1e-3  # the same QP to tight tolerances: the same first control
    # the paper's settings stop at OSQP's 1e-3 tolerance: close to, but not exactly, the optimum
    assert 0 < b.paper_control_diff < 1.0


def test_demo_runs_the_whole_pipeline(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the demo's checkpoints go to ./checkpoints (the configs' root)
    args = ["demo", "--data", str(tmp_path / "demo.h5"), "--episodes", "12", "--max-epochs", "1"]
    args += ["--eval-episodes", "4", "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", "--workers", "1"]
    import torch

    threads = torch.get_num_threads()
    assert main(args) == 0
    assert torch.get_num_threads() == threads  # the fit's one thread (--fit-threads) is not left behind
    out = capsys.readouterr().out
    assert "paper: MPC expert" in out and "MLP (joint_error_observer)" in out and "expert (same episodes)" in out
    assert (tmp_path / "demo.h5").is_file() and list((tmp_path / "checkpoints").glob("*/best*.ckpt"))
    # the expert the demo computed ahead (before its data existed) is the one the callback reads
    import inspect

    from mpc_clone.callbacks import ClosedLoopEvalCallback
    from mpc_clone.core.dataset import validate
    from mpc_clone.core.evaluation.cache import expert_cache_key
    from mpc_clone.core.evaluation.config import eval_config_from_header
    from mpc_clone.workflows.demo import FINAL_EVAL, FINAL_EVAL_LATENCY, DemoSettings, final_evaluation

    settings = DemoSettings(data=str(tmp_path / "demo.h5"), episodes=12, eval_episodes=4, workers=1)
    callback = yaml.safe_load(Path(config_path("base")).read_text())["trainer"]["callbacks"][0]["init_args"]
    assert {k: callback[k] for k in FINAL_EVAL} == FINAL_EVAL and "latency_decisions" not in callback
    default = inspect.signature(ClosedLoopEvalCallback).parameters["latency_decisions"].default
    assert default == FINAL_EVAL_LATENCY
    header = validate(tmp_path / "demo.h5").header
    fitted = eval_config_from_header(header, episodes=4, tolerances=TOLERANCES, **FINAL_EVAL)
    assert expert_cache_key(*final_evaluation(settings)) == expert_cache_key(*fitted)


@pytest.mark.slow
def test_the_tracking_demo_runs_the_whole_pipeline_on_a_moving_task(tmp_path, monkeypatch, capsys):
    """`demo --task`: the tracking expert's data, a joint_track policy, the tracking table."""
    from mpc_clone.core.dataset import header_task, validate

    monkeypatch.chdir(tmp_path)
    task = "circle:radius=0.04,frequency=0.5,lead_in=0.5,ramp=0.25"
    args = ["demo", "--task", task, "--episodes", "6", "--max-epochs", "1", "--eval-episodes", "2"]
    args += ["--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", "--workers", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "MLP (joint_track)" in out and "tracking: task circle" in out
    head = validate(tmp_path / "data" / "demo-circle.h5").header
    assert header_task(head).radius == 0.04 and '"discretization": "zoh"' in head["expert_params"]
    assert main(["demo", "--task", "square"]) == 2 and "--task: kind must be one of" in capsys.readouterr().out
    assert not (tmp_path / "data" / "demo.h5").exists()


def test_bad_robot_is_one_clear_error(tmp_path, capsys):
    bad = tmp_path / "arm.xml"
    bad.write_text("<mujoco><worldbody/></mujoco>")
    assert main(["demo", "--robot", str(bad), "--episodes", "1"]) == 2
    out = capsys.readouterr().out
    assert "no site named 'ee_site'" in out and "Traceback" not in out
    assert main(["demo", "--fit-threads", "0", "--data", str(tmp_path / "d.h5")]) == 2
    assert "--fit-threads must be" in capsys.readouterr().out and not (tmp_path / "d.h5").exists()


def test_console_script_is_installed():
    script = Path(sys.executable).parent / "mpc-clone"  # the entry point pip wrote into the venv
    res = subprocess.run([str(script), "--help"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    for command in ("generate", "check", "fit", "test", "evaluate", "benchmark", "demo"):
        assert command in res.stdout, command
