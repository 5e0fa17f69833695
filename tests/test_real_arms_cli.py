"""The command line with models people bring: --joints, --non-arm, --region, reasons in the summaries."""

from __future__ import annotations

import json

from mpc_clone.core.dataset import validate
from mpc_clone.core.robot import asset_path
from mpc_clone.workflows.cli import main
from tests.test_real_arms import SERVO_ARM


def test_generate_and_evaluate_take_joints_region_and_report_reasons(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    arm = tmp_path / "servo.xml"
    arm.write_text(SERVO_ARM)
    out = tmp_path / "d.h5"
    args = ["generate", "--robot", str(arm), "--joints", "shoulder,elbow", "--region", "box:0.1,0.3,0,0,0.2,0.5"]
    assert main([*args, "--out", str(out), "--episodes", "2", "--seed", "0", "--steps", "15"]) == 0
    text = capsys.readouterr().out
    assert "by reason" in text and "targets: 2 draws" in text
    info = validate(out)
    assert json.loads(info.header["robot_joints"]) == ["shoulder", "elbow"]
    assert json.loads(info.header["profile_params"])["sampler"] == "box:0.1,0.3,0,0,0.2,0.5"
    res = tmp_path / "e.json"
    ev = ["evaluate", "--policy", "expert", "--robot", str(arm), "--episodes", "2", "--steps", "20", "--workers", "1"]
    assert main([*ev, "--latency-decisions", "0", "--region", "box:0.1,0.3,0,0,0.2,0.5", "--out", str(res)]) == 0
    payload = json.loads(res.read_text())
    assert "stop_reasons" in payload and payload["target_rejection"]["kept"] == 2
    assert "by reason" in capsys.readouterr().out


def test_bad_region_and_joint_names_are_one_clear_error(tmp_path, capsys):
    out = str(tmp_path / "x.h5")
    assert main(["generate", "--out", out, "--episodes", "1", "--seed", "0", "--region", "box:1,2"]) == 2
    assert "box takes X0,X1,Y0,Y1,Z0,Z1" in capsys.readouterr().out
    servo = str(asset_path("servo6dof/arm.xml"))
    args = ["generate", "--robot", servo, "--joints", "elbow", "--out", out, "--episodes", "1", "--seed", "0"]
    assert main(args) == 2
    assert "no joint named 'elbow'" in capsys.readouterr().out
