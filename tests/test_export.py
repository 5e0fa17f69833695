"""`mpc-clone export`: folded arrays equal the LightningModule in every format; exported policies
evaluate like their checkpoint; the latency benchmark runs every row side by side."""

import json
from functools import partial

import numpy as np
import pytest

from mpc_clone.core.evaluation import EvalConfig, evaluate
from mpc_clone.core.exported import ExportError, load_exported
from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy
from mpc_clone.workflows.benchmark.latency import bench_latency
from mpc_clone.workflows.cli import main
from mpc_clone.workflows.export import export


@pytest.fixture(scope="module")
def checkpoints(fitted_checkpoint):
    """The best checkpoints of a tiny MLP_Small (joint_error input) and GRU_Shallow (cartesian)."""
    return {
        "mlp_small": fitted_checkpoint("mlp_small", "joint_error").best,
        "gru_shallow": fitted_checkpoint("gru_shallow", "cartesian").best,
    }


@pytest.mark.parametrize("name", ["mlp_small", "gru_shallow"])
def test_every_format_matches_the_checkpoint(checkpoints, name, tmp_path):
    manifest = export(checkpoints[name], tmp_path / "x", parity_decisions=300, log_to_mlflow=False)
    parity = manifest["parity"]
    assert set(parity["max_abs_diff"]) == {"numpy", "onnx", "torchscript"} and parity["inputs"] == 300
    assert max(parity["max_abs_diff"].values()) <= 1e-5
    assert set(parity["max_scaled_diff"]) == set(parity["max_abs_diff"])
    assert all(parity["max_scaled_diff"][f] <= parity["max_abs_diff"][f] for f in parity["max_abs_diff"])
    assert manifest["kind"] == ("gru" if name == "gru_shallow" else "mlp")
    assert len(manifest["input_names"]) == manifest["input_dim"]
    assert {"numpy_policy.py", "policy.npz", "policy.onnx", "policy.pt", "robot.json"} <= {
        p.name for p in (tmp_path / "x").iterdir()
    }
    low, high = np.array(manifest["action_bounds"]["low"]), np.array(manifest["action_bounds"]["high"])
    assert np.all(low < high) and np.all(np.isfinite(low))  # the training labels' range


def test_the_numpy_file_runs_alone(checkpoints, tmp_path):
    """The copied loader imports nothing from mpc-clone: a robot's process needs only NumPy."""
    import subprocess
    import sys

    export(checkpoints["mlp_small"], tmp_path / "x", formats=("numpy",), parity_decisions=150, log_to_mlflow=False)
    code = (
        "import sys, numpy as np; sys.modules['torch'] = None; sys.modules['mpc_clone'] = None\n"
        "from numpy_policy import NumpyPolicy\n"
        "p = NumpyPolicy('policy.npz'); p.reset(1); print(p(np.zeros((1, 9), np.float32)).shape)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path / "x", capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "(1, 3)"


def test_an_exported_policy_evaluates_like_its_checkpoint(checkpoints, tmp_path, paper_robot):
    export(checkpoints["mlp_small"], tmp_path / "x", parity_decisions=150, log_to_mlflow=False)
    cfg = EvalConfig(episodes=4, steps=40)
    ckpt = evaluate(paper_robot, partial(load_checkpoint_policy, checkpoints["mlp_small"]), cfg, latency_decisions=0)
    for fmt in ("numpy", "onnx", "torchscript"):
        res = evaluate(paper_robot, partial(load_exported, tmp_path / "x", fmt), cfg, latency_decisions=0)
        assert res.summary["success_rate"] == ckpt.summary["success_rate"], fmt
        np.testing.assert_allclose(
            [e.final_error for e in res.episodes], [e.final_error for e in ckpt.episodes], atol=1e-4
        )
    assert "action_bound_steps" in ckpt.summary


def test_export_and_evaluate_commands(checkpoints, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["export", checkpoints["gru_shallow"], "--out", str(out), "--parity-decisions", "150"]) == 0
    assert "max |diff|" in capsys.readouterr().out
    assert main(["export", checkpoints["gru_shallow"], "--out", str(out)]) == 2  # never overwrites
    assert "not empty" in capsys.readouterr().out
    args = ["evaluate", "--policy", str(out / "policy.onnx"), "--episodes", "2", "--steps", "20", "--workers", "1"]
    assert main(args + ["--latency-decisions", "0", "--out", str(tmp_path / "e.json")]) == 0
    data = json.loads((tmp_path / "e.json").read_text())
    assert data["observation"] == "cartesian" and data["controller"].endswith("[onnx]")
    assert main(["export", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "y")]) == 2
    assert "checkpoint not found" in capsys.readouterr().out


def test_broken_export_directory_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "policy.onnx").write_bytes(b"")
    assert main(["evaluate", "--policy", str(tmp_path / "policy.onnx"), "--episodes", "1"]) == 2
    assert "no manifest.json" in capsys.readouterr().out
    with pytest.raises(ExportError):
        load_exported(tmp_path)


def test_latency_benchmark_has_every_row(checkpoints):
    result = bench_latency(checkpoints["mlp_small"], decisions=50, warmup=10, block=7, samples=True)  # partial block
    assert result["block"] == 7 and all(np.isfinite(r["p99"]) and r["p99"] < 1.0e6 for r in result["rows"].values())
    samples = np.array(result["rows"]["onnx"]["samples_us"])  # every timed decision, the warm-up left out
    assert (
        samples.shape == (50,)
        and np.all(samples > 0)
        and result["rows"]["onnx"]["p50"] == pytest.approx(np.median(samples), abs=0.01)
    )
    assert set(result["rows"]) == {"paper_mpc", "fast_mpc", "eager", "torchscript", "onnx", "numpy"}
    row = result["rows"]["numpy"]
    assert row["p50"] > 0 and row["paper_mpc_over_this_p50"] == pytest.approx(
        result["rows"]["paper_mpc"]["p50"] / row["p50"]
    )
    batched = bench_latency(checkpoints["mlp_small"], decisions=20, warmup=5, batch=16)
    assert "paper_mpc" not in batched["rows"] and batched["rows"]["onnx"]["decisions_per_s"] > 0


def test_latency_benchmark_times_the_guard_beside_the_bare_policy(checkpoints):
    """--guard: the NumPy policy plus the guard's checks, on the same states; the overhead is the
    difference of the two rows, and the guarded row really ran the checks (a guard per episode)."""
    result = bench_latency(checkpoints["mlp_small"], decisions=40, warmup=5, block=10, guard=("progress", "feasible"))
    rows = result["rows"]
    assert {"numpy", "guarded"} <= set(rows) and "progress,feasible" in rows["guarded"]["label"]
    assert result["guard_overhead_us"]["p50"] == pytest.approx(rows["guarded"]["p50"] - rows["numpy"]["p50"])


def test_evaluation_uses_the_expert_the_policy_was_trained_against(checkpoints, tmp_path):
    """The plant and the comparison expert come from the checkpoint's header or the manifest,
    every field of it (not only the actuation), and ``--actuation`` overrides just that."""
    from mpc_clone.core.expert import ExpertSpec
    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
    from mpc_clone.workflows.evaluate import resolve_controller

    ckpt = checkpoints["mlp_small"]
    header_spec = ExpertSpec.from_header(checkpoint_meta(ckpt))
    assert resolve_controller(ckpt, None, "ee_site", None)[3] == header_spec
    assert resolve_controller(ckpt, None, "ee_site", "bias")[3] == ExpertSpec.from_dict(
        header_spec.to_dict() | {"actuation": "bias"}
    )
    out = tmp_path / "x"
    export(ckpt, out, parity_decisions=50, log_to_mlflow=False)
    manifest = json.loads((out / "manifest.json").read_text())
    assert ExpertSpec.from_dict(manifest["expert"]) == header_spec
    manifest["expert"] |= {"torque_constraint": False, "control_period": 0.04}  # a paper-constraint expert
    (out / "manifest.json").write_text(json.dumps(manifest))
    spec = resolve_controller(str(out), None, "ee_site", None)[3]
    assert spec.torque_constraint is False and spec.control_period == 0.04 and spec.mpc.dt == 0.04


def test_an_export_beyond_the_tolerance_is_refused(checkpoints, tmp_path):
    """float32 runtimes differ from PyTorch in the last bits: a tolerance below that refuses."""
    with pytest.raises(ExportError, match="not trustworthy"):
        export(checkpoints["mlp_small"], tmp_path / "x", parity_decisions=50, tolerance=1e-12, log_to_mlflow=False)
    assert list(tmp_path.iterdir()) == []  # no half folder (the files were staged beside it)


def test_the_exported_clamp_is_the_one_step_applies_even_when_unbounded():
    import torch

    from mpc_clone.lightning_modules import MLP, BCPolicy
    from mpc_clone.workflows.export import module_arrays

    module = BCPolicy(MLP(4, 2, [8]))
    module.act_low.copy_(torch.tensor([-1.0, -torch.inf]))  # one joint bounded, one not
    arrays = module_arrays(module)
    np.testing.assert_array_equal(arrays["action_low"], [-1.0, -np.inf])
    np.testing.assert_array_equal(arrays["action_high"], [np.inf, np.inf])


@pytest.mark.parametrize("formats", [(), ("numpy", "tflite")])
def test_unknown_or_no_formats_are_refused_before_any_work(checkpoints, tmp_path, formats):
    with pytest.raises(ExportError, match="--formats must be a non-empty subset"):
        export(checkpoints["mlp_small"], tmp_path / "x", formats=formats, log_to_mlflow=False)
    assert not (tmp_path / "x").exists()
