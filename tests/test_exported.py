"""Exported-policy runtimes: one set of folded arrays, three formats that agree."""

import json

import numpy as np
import pytest
import torch

from mpc_clone.core.exported import ExportError, is_exported, load_exported
from mpc_clone.export_writers import write_formats

RNG = np.random.default_rng(0)


def mlp_arrays(d=9, hidden=(32, 16), n=3, activation="relu"):
    a = {"kind": np.array("mlp"), "activation": np.array(activation)}
    dims = (d, *hidden, n)
    for i in range(len(dims) - 1):
        a[f"w{i}"] = RNG.normal(0, 0.5, (dims[i], dims[i + 1])).astype(np.float32)
        a[f"b{i}"] = RNG.normal(0, 0.1, dims[i + 1]).astype(np.float32)
    a["action_low"], a["action_high"] = np.full(n, -2, np.float32), np.full(n, 2, np.float32)
    return a


def gru_arrays(d=9, hidden=8, layers=2, n=3):
    a = {"kind": np.array("gru"), "activation": np.array("none")}
    for i in range(layers):
        width = d if i == 0 else hidden
        a[f"gru{i}_w_ih"] = RNG.normal(0, 0.5, (width, 3 * hidden)).astype(np.float32)
        a[f"gru{i}_w_hh"] = RNG.normal(0, 0.5, (hidden, 3 * hidden)).astype(np.float32)
        a[f"gru{i}_b_ih"] = RNG.normal(0, 0.1, 3 * hidden).astype(np.float32)
        a[f"gru{i}_b_hh"] = RNG.normal(0, 0.1, 3 * hidden).astype(np.float32)
    a["head_w"], a["head_b"] = RNG.normal(0, 0.5, (hidden, n)).astype(np.float32), np.zeros(n, np.float32)
    a["action_low"], a["action_high"] = np.full(n, -2, np.float32), np.full(n, 2, np.float32)
    return a


def _export(tmp_path, arrays, **manifest):
    write_formats(arrays, tmp_path)
    base = {"observation": "cartesian", "window": 1, "input_dim": 9, "output_dim": 3, "kind": str(arrays["kind"])}
    (tmp_path / "manifest.json").write_text(json.dumps(base | manifest))
    return tmp_path


def _run(policy, x):
    policy.reset(x.shape[0])
    return np.stack([policy(x[:, t]) for t in range(x.shape[1])], axis=1)


def test_mlp_formats_agree_and_match_the_arrays(tmp_path):
    arrays = mlp_arrays()
    folder = _export(tmp_path, arrays)
    x = RNG.normal(0, 2, (64, 3, 9)).astype(np.float32)
    h = x
    for i in range(3):
        h = h @ arrays[f"w{i}"] + arrays[f"b{i}"]
        h = np.maximum(h, 0) if i < 2 else h
    reference = np.clip(h, -2, 2)
    assert (np.abs(reference) == 2).any()  # the clamp binds somewhere in this batch
    for fmt in ("numpy", "onnx", "torchscript"):
        np.testing.assert_allclose(_run(load_exported(folder, fmt), x), reference, atol=1e-5, err_msg=fmt)


def test_gru_formats_agree_stepwise_with_a_torch_gru(tmp_path):
    arrays = gru_arrays()
    folder = _export(tmp_path, arrays, layers=2, hidden=8)
    x = RNG.normal(0, 1, (4, 12, 9)).astype(np.float32)
    gru = torch.nn.GRU(9, 8, 2, batch_first=True)
    with torch.no_grad():
        for i in range(2):
            for name, key in (("weight_ih", "w_ih"), ("weight_hh", "w_hh")):
                getattr(gru, f"{name}_l{i}").copy_(torch.from_numpy(arrays[f"gru{i}_{key}"].T))
            for name, key in (("bias_ih", "b_ih"), ("bias_hh", "b_hh")):
                getattr(gru, f"{name}_l{i}").copy_(torch.from_numpy(arrays[f"gru{i}_{key}"]))
        seq, _ = gru(torch.from_numpy(x))
    reference = np.clip(seq.numpy() @ arrays["head_w"] + arrays["head_b"], -2, 2)
    for fmt in ("numpy", "onnx", "torchscript"):
        policy = load_exported(folder, fmt)
        np.testing.assert_allclose(_run(policy, x), reference, atol=1e-5, err_msg=fmt)
        # reset clears the hidden state: the same inputs give the same outputs again
        np.testing.assert_allclose(_run(policy, x), reference, atol=1e-5, err_msg=fmt)


def test_loading_by_file_and_the_manifest_facts(tmp_path):
    folder = _export(
        tmp_path, mlp_arrays(), observation="joint_error", action_bounds={"low": [-2] * 3, "high": [2] * 3}
    )
    assert is_exported(folder) and is_exported(folder / "policy.onnx") and not is_exported(tmp_path / "nope")
    policy = load_exported(folder / "policy.onnx")
    assert policy.format == "onnx" and policy.observation == "joint_error" and policy.input_dim == 9
    assert load_exported(folder).format == "numpy"  # the fastest at batch 1 by default
    np.testing.assert_array_equal(policy.action_bounds[1], [2, 2, 2])


def test_broken_exports_are_one_clear_error(tmp_path):
    with pytest.raises(ExportError, match="not found"):
        load_exported(tmp_path / "missing")
    (tmp_path / "policy.npz").write_bytes(b"")
    with pytest.raises(ExportError, match=r"no manifest.json in .* \(not an export\?"):
        load_exported(tmp_path)
    folder = _export(tmp_path / "ok", mlp_arrays())
    (folder / "policy.onnx").unlink()
    with pytest.raises(ExportError, match="has no policy.onnx"):
        load_exported(folder, "onnx")
    (folder / "manifest.json").write_text("{")
    with pytest.raises(ExportError, match="not valid JSON"):
        load_exported(folder)


def test_an_activation_without_an_exact_onnx_form_is_refused(tmp_path):
    with pytest.raises(ExportError, match="no exact ONNX form"):
        write_formats(mlp_arrays(activation="gelu"), tmp_path, formats=("onnx",))
