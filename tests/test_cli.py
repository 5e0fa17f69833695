import subprocess
import sys

from mpc_clone.workflows.cli import main


def test_benchmark_expert_prints_ratio_and_success(capsys):
    assert main(["benchmark", "expert", "--episodes", "2", "--latency-episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "speed-up at p50" in out and "paper-style Opti" in out
    assert "computed_torque" in out and "bias" in out


def test_demo_runs_the_whole_pipeline(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    args = ["demo", "--data", str(tmp_path / "demo.h5"), "--episodes", "12", "--max-epochs", "1"]
    args += ["--eval-episodes", "4", "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", "--workers", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "paper: MPC expert" in out and "MLPPolicy" in out and "expert (same episodes)" in out
    assert (tmp_path / "demo.h5").is_file()


def test_bad_robot_is_one_clear_error(tmp_path, capsys):
    bad = tmp_path / "arm.xml"
    bad.write_text("<mujoco><worldbody/></mujoco>")
    assert main(["demo", "--robot", str(bad), "--episodes", "1"]) == 2
    out = capsys.readouterr().out
    assert "no site named 'ee_site'" in out and "Traceback" not in out


def test_console_script_is_installed():
    res = subprocess.run([sys.executable, "-m", "mpc_clone.workflows.cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "benchmark" in res.stdout and "demo" in res.stdout
