"""The pipeline clones the nonlinear MPC unchanged: generate (DART) -> fit -> evaluate on its own
objective -> export -> latency beside it, relabelling and DAgger with it as the oracle. Tiny sizes:
a short horizon, a few steps."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import h5py
import numpy as np
import pytest

from mpc_clone.core.experts.registry import expert_spec_from_header
from mpc_clone.core.nmpc_expert import NMPCExpertSpec
from mpc_clone.workflows.cli import main

CONFIG = str(Path(__file__).parent.parent / "configs" / "mlp_small.yaml")
NMPC = ["--expert", "nmpc", "--expert-option", "horizon=6", "--expert-option", "degree=1"]
TINY = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"]
TINY += ["--trainer.log_every_n_steps", "1", "--trainer.callbacks.every_n_epochs", "null"]
TINY += ["--trainer.callbacks.episodes", "2", "--trainer.callbacks.steps", "20", "--trainer.callbacks.workers", "1"]
TINY += ["--trainer.callbacks.latency_decisions", "0", "--checkpoint.monitor", "val/loss"]


@pytest.fixture(scope="module")
def cloned(tmp_path_factory):
    """NMPC data with DART noise (2 episodes x 8 steps), a 1-epoch fit on it, its export."""
    from mpc_clone.workflows.train import cli_main

    tmp = tmp_path_factory.mktemp("nmpc")
    with pytest.MonkeyPatch.context() as mp:  # the NMPC's rollouts for the parity check are cached
        mp.setenv("MPC_CLONE_CACHE", str(tmp / "cache"))
        return _clone(tmp, cli_main)


def _clone(tmp, cli_main):
    data = tmp / "nmpc.h5"
    argv = ["generate", *NMPC, "--dart-noise", "0.5", "--out", str(data), "--episodes", "2", "--steps", "8"]
    assert main([*argv, "--seed", "0"]) == 0
    fit = ["fit", "--config", CONFIG, "--data.path", str(data), "--data.observation", "cartesian_error", *TINY]
    fit += ["--data.test_fraction", "0"]  # 2 episodes: one to train on, one to validate
    fit += ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp}/mlflow.db"]
    cli = cli_main([*fit, "--checkpoint.root", str(tmp / "ckpt")])
    ckpt = cli.trainer.checkpoint_callback.last_model_path
    assert main(["export", ckpt, "--out", str(tmp / "export"), "--parity-decisions", "30", "--no-mlflow"]) == 0
    return data, ckpt, tmp / "export", tmp


def test_the_data_is_the_nmpcs(cloned, paper_robot):
    data, _, _, _ = cloned
    with h5py.File(data, "r") as f:
        header = dict(f.attrs)
        ep = f["episodes"][sorted(f["episodes"])[0]]
        states, actions, valid, target = ep["states"][()], ep["actions"][()], ep["valid"][()], ep["targets"][0]
    spec = expert_spec_from_header(header)
    assert isinstance(spec, NMPCExpertSpec) and spec.nmpc.horizon == 6 and header["actuation"] == "bias"
    assert header["origin"] == "dart" and valid.all()
    # a DART label is the NMPC's clean action at the visited state: relabelling a state reproduces it
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    sim.reset(states[0, :3], states[0, 3:])
    expert.set_target(target)
    np.testing.assert_allclose(expert.act(sim).u, actions[0], atol=1e-6)


def test_evaluate_the_clone_on_the_nmpcs_own_objective(cloned, tmp_path, monkeypatch):
    _, ckpt, export, _ = cloned
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    for policy in (ckpt, str(export)):
        out = tmp_path / f"{Path(policy).stem}.json"
        argv = ["evaluate", "--policy", policy, "--episodes", "2", "--steps", "10", "--workers", "1"]
        assert main([*argv, "--latency-decisions", "0", "--out", str(out)]) == 0
        result = json.loads(out.read_text())
        assert result["expert_kind"] == "nmpc" and result["actuation"] == "bias"
        assert result["cost_objective"].startswith("NMPC") and result["cost_ratio"]["episodes"] == 2
        assert result["expert_reference"]["expert_kind"] == "nmpc"
    manifest = json.loads((export / "manifest.json").read_text())
    assert manifest["expert"]["kind"] == "nmpc" and manifest["action_units"].startswith("N*m")


def test_latency_times_the_nmpc_beside_the_export(cloned, tmp_path, monkeypatch):
    from mpc_clone.workflows.benchmark.latency import bench_latency

    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    _, _, export, _ = cloned
    result = bench_latency(str(export), decisions=20, warmup=5, block=10)
    rows = result["rows"]
    assert {"expert", "numpy", "onnx", "paper_mpc", "fast_mpc"} <= set(rows)
    assert rows["expert"]["label"].startswith("the expert trained against: NMPC")
    assert result["expert"]["kind"] == "nmpc"
    # an NMPC solve is far slower than the exported network at p50
    assert rows["numpy"]["expert_over_this_p50"] > 10


def test_relabel_and_dagger_with_the_nmpc_as_oracle(cloned, paper_robot, tmp_path):
    from mpc_clone.core.dagger import CollectConfig, collect_round
    from mpc_clone.core.dataset import iter_episodes, validate
    from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy

    data, ckpt, _, _ = cloned
    assert main(["relabel", "--data", str(data), "--out", str(tmp_path / "r.h5"), "--copies", "1"]) == 0
    assert validate(tmp_path / "r.h5").header["expert_params"] == validate(data).header["expert_params"]
    spec = expert_spec_from_header(validate(data).header)
    cfg = CollectConfig(round=1, episodes=2, seed=0, beta=0.5, steps=4, expert=spec)
    collect_round(paper_robot, partial(load_checkpoint_policy, ckpt), cfg, tmp_path / "round-1.h5")
    recs = list(iter_episodes(tmp_path / "round-1.h5"))
    assert len(recs) == 2 and all(r.valid.all() for r in recs)
    # every visited state is labelled by the NMPC aiming at the episode's Cartesian target
    rec = recs[0]
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    expert.set_target(rec.targets[0])
    for x, label in zip(rec.states, rec.actions, strict=True):
        sim.reset(x[:3], x[3:])
        np.testing.assert_allclose(expert.act(sim).u, label, atol=1e-6)
