"""The offset-free expert's observer state as a policy input (issue 18, part 2): the data record the
estimate each decision used, the ``joint_error_observer`` mode builds the same rows in training and
in closed loop, and a policy of that mode fits, exports and evaluates with the expert's observer."""

from __future__ import annotations

import shutil
from dataclasses import replace
from functools import partial
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from mpc_clone.core.dataset import iter_episodes
from mpc_clone.core.episodes import DART_STREAM, episode_rng
from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, evaluate, specs_for
from mpc_clone.core.evaluation.controllers import PolicyController, StepBatch
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts.episode import run_expert_episode
from mpc_clone.core.generation import PROFILES, EpisodeMaker, generate
from mpc_clone.core.observation import ObservationBuilder, build_observations, obs_dim
from mpc_clone.core.observer import ObserverParams

MODE = "joint_error_observer"
OFFSET_FREE = ExpertSpec(offset_free=True)


@pytest.fixture(scope="module")
def offset_free_data(tmp_path_factory, paper_robot):
    """8 DART episodes x 25 steps of the offset-free expert, and 3 of the plain one."""
    root = tmp_path_factory.mktemp("obsdata")
    profile = replace(PROFILES["coverage"], steps=25, dart_noise=1.0)
    generate(root / "of.h5", 8, seed=3, robot=paper_robot, profile=profile, expert=OFFSET_FREE)
    generate(root / "plain.h5", 3, seed=3, robot=paper_robot, profile=profile)
    return root / "of.h5", root / "plain.h5"


class Recorder:
    """A policy of the observer mode that records its observations and returns a PD action on the
    joint error (``[q, qd, q_des - q, d_hat]``)."""

    def __init__(self, observer, window: int = 1):
        self.observation, self.window, self.observer, self.seen = MODE, window, observer, []

    def __call__(self, obs):
        self.seen.append(obs.copy())
        w = 6 * self.window
        return 4.0 * obs[:, w : w + 3] - 2.0 * obs[:, w - 3 : w]


def test_offset_free_data_store_the_estimates_the_expert_used(offset_free_data, paper_robot):
    of, plain = offset_free_data
    with h5py.File(plain) as f:
        assert all("disturbance" not in g for g in f["episodes"].values())  # plain files: unchanged
    assert all(rec.disturbance is None for rec in iter_episodes(plain))
    recs = list(iter_episodes(of))
    assert all(r.disturbance.shape == (len(r), 3) and r.disturbance.dtype == np.float64 for r in recs)
    # the same episode run again: the file holds exactly the estimates of each decision
    rec = recs[1]
    profile = replace(PROFILES["coverage"], steps=25, dart_noise=1.0)
    ep = EpisodeMaker(paper_robot, 3, profile, OFFSET_FREE).episode(rec.index)
    noise = episode_rng(3, rec.index, DART_STREAM).normal(0.0, 1.0, (25, 3))
    spec = OFFSET_FREE
    traj = run_expert_episode(
        spec.make_expert(paper_robot), spec.make_sim(paper_robot), ep.target.position, ep.q0, ep.qd0, 25,
        ik=ep.target.ik, executed_noise=noise,
    )  # fmt: skip
    np.testing.assert_array_equal(traj.disturbance, rec.disturbance)
    assert np.all(rec.disturbance[0] == 0.0) and np.abs(rec.disturbance[5:]).max() > 0.05  # estimates move


@pytest.mark.parametrize("delay", [0, 1])
def test_closed_loop_rows_equal_the_training_rows_on_an_offset_free_episode(paper_robot, delay):
    """States and executed commands (DART noise included) of an expert episode replayed through the
    policy controller: row t equals row t of build_observations with the stored estimates."""
    spec = ExpertSpec(offset_free=True, assumed_delay=delay, observer_gain=0.4)
    ep = specs_for(paper_robot, EvalConfig(episodes=1, seed=1000), [0])[0][0]
    noise = np.random.default_rng(1).normal(0.0, 1.0, (30, 3))
    traj = run_expert_episode(
        spec.make_expert(paper_robot), spec.make_sim(paper_robot), ep.target.position, ep.q0, ep.qd0, 30,
        ik=ep.target.ik, executed_noise=noise,
    )  # fmt: skip
    executed = traj.actions + noise[: len(traj)]
    if delay:  # the state the MPC started from: the measured one carried through the command in flight
        np.testing.assert_allclose(traj.predicted[0], traj.states[0])  # nothing in flight at the start
        np.testing.assert_allclose(traj.predicted[1:, :3], traj.states[1:, :3] + 0.05 * traj.states[1:, 3:])
        assert np.abs(traj.predicted[1:] - traj.states[1:]).max() > 1e-3
    else:
        assert traj.predicted is None  # it is the measured state: not stored
    for window in (1, 3):
        policy = Recorder(spec.observer_params().to_dict(), window)
        ctrl = PolicyController(policy, paper_robot)
        ctrl.reset([ep])
        for t in range(len(traj)):
            sim = SimpleNamespace(step_index=t, last_command=None if t == 0 else executed[t - 1])
            ctrl.act(StepBatch(traj.states[t][None], traj.ee_pos[t][None], [sim], np.ones(1, bool)))
        live = np.concatenate(policy.seen)
        train = build_observations(
            MODE, traj.states, traj.targets, traj.ee_pos, traj.ik.q, window, disturbance=traj.disturbance,
            predicted=traj.predicted,
        )  # fmt: skip
        assert live.shape == (len(traj), obs_dim(MODE, 3, window)) == (len(traj), 6 * window + 6)
        np.testing.assert_array_equal(live, train)
        np.testing.assert_array_equal(live[:, -3:], traj.disturbance)


def test_the_evaluators_observers_follow_the_executed_commands(paper_robot):
    """In the evaluator (real simulations, their last_command), each episode's d_hat is the observer
    run over its own measured states and executed actions."""
    params = ObserverParams(gain=0.5, delay=0, dt=0.05)
    policy = Recorder(params.to_dict())
    cfg = EvalConfig(episodes=2, steps=12, record_trajectories=True, expert=OFFSET_FREE)
    res = evaluate(paper_robot, lambda _r: policy, cfg, latency_decisions=0)
    for b, ep in enumerate(res.episodes):
        states, actions = np.asarray(ep.states), np.asarray(ep.actions)
        obs = params.make(3)
        for t in range(cfg.steps):
            d = obs.update(states[t], None if t == 0 else actions[t - 1])
            obs.record(states[t], actions[t])
            np.testing.assert_allclose(policy.seen[t][b, -3:], d, rtol=0, atol=1e-12)
        assert np.abs(policy.seen[-1][b, -3:]).max() > 0.0


def test_the_mode_needs_an_observer_and_the_offset_free_data(offset_free_data, paper_robot, tmp_path_factory):
    from mpc_clone.datamodules import MPCDataModule

    of, plain = offset_free_data
    with pytest.raises(ValueError, match="observer parameters"):
        ObservationBuilder(MODE)
    with pytest.raises(ValueError, match="observer parameters"):
        PolicyController(SimpleNamespace(observation=MODE, window=1, __call__=None), paper_robot)
    with pytest.raises(InputError, match="offset_free=true"):
        MPCDataModule(str(plain), observation=MODE)
    with pytest.raises(InputError, match="observer"):
        ObserverParams.from_dict({"gain": 0.5, "delay": 0})
    dm = MPCDataModule(str(of), observation=MODE, state_noise_std=0.0, action_noise_std=0.0, val_fraction=0.25)
    assert dm.obs_dim == 12 and dm.observer_params == {"gain": 0.2, "delay": 1, "dt": 0.05}
    dm.setup()
    train = dm.split_tensors("train")["obs"].numpy()
    stored = np.concatenate(
        [r.disturbance[r.valid] for r in iter_episodes(of) if (r.key[2], r.index) in dm.splits["train"]]
    )
    np.testing.assert_array_equal(train[:, -3:], stored.astype(np.float32))
    plain_dm = MPCDataModule(str(of), observation="joint_error")  # the other modes ignore the estimates
    assert plain_dm.obs_dim == 9 and plain_dm.observer_params is None
    # an observer assuming a delay starts its MPC from the predicted state: data without it are refused
    stale = tmp_path_factory.mktemp("stale") / "of.h5"
    shutil.copy(of, stale)
    with h5py.File(stale, "r+") as f:
        del f["episodes"][sorted(f["episodes"])[2]]["predicted"]
    with pytest.raises(InputError, match="1 of 8 episodes store no predicted states"):
        MPCDataModule(str(stale), observation=MODE)


def test_fit_export_and_evaluate_an_observer_policy(offset_free_data, tmp_path, paper_robot):
    from mpc_clone.core.exported import load_exported
    from mpc_clone.lightning_modules.checkpoint_io import load_module
    from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy
    from mpc_clone.workflows.export import export
    from mpc_clone.workflows.train import cli_main, config_path

    of, _ = offset_free_data
    args = ["fit", "--config", config_path("mlp_small"), "--data.path", str(of), "--data.observation", MODE]
    args += ["--data.val_fraction", "0.25", "--data.test_fraction", "0"]
    args += ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp_path}/m.db"]
    args += ["--checkpoint.root", str(tmp_path / "ck"), "--trainer.max_epochs", "1", "--trainer.limit_train_batches"]
    args += ["2", "--trainer.limit_val_batches", "1", "--trainer.enable_progress_bar", "false"]
    args += ["--trainer.callbacks.every_n_epochs", "null", "--trainer.callbacks.episodes", "2"]
    args += ["--trainer.callbacks.workers", "1", "--trainer.callbacks.latency_decisions", "0"]
    cli = cli_main(args + ["--checkpoint.monitor", "val/loss"])
    ckpt = cli.trainer.checkpoint_callback.last_model_path
    observer = {"gain": 0.2, "delay": 1, "dt": 0.05}
    assert load_module(ckpt).hparams.observer == observer  # the checkpoint records the observer
    manifest = export(ckpt, tmp_path / "x", parity_decisions=60, log_to_mlflow=False)
    assert manifest["observer"] == observer and manifest["input_names"][-3:] == [
        f"d_hat[{j}]" for j in ("joint1", "joint2", "joint3")
    ]
    assert manifest["input_dim"] == 12 and max(manifest["parity"]["max_abs_diff"].values()) <= 1e-5
    cfg = EvalConfig(episodes=2, steps=15, expert=OFFSET_FREE)
    from_ckpt = evaluate(paper_robot, partial(load_checkpoint_policy, ckpt), cfg, latency_decisions=0)
    from_export = evaluate(paper_robot, partial(load_exported, tmp_path / "x", "numpy"), cfg, latency_decisions=0)
    np.testing.assert_allclose(
        [e.final_error for e in from_export.episodes], [e.final_error for e in from_ckpt.episodes], atol=1e-4
    )
    assert from_ckpt.summary["observation"] == MODE


def test_fit_on_plain_data_in_the_observer_mode_is_one_line_and_leaves_nothing(
    offset_free_data, tmp_path, monkeypatch, capsys
):
    from mpc_clone.workflows.cli import main
    from mpc_clone.workflows.train import config_path

    _, plain = offset_free_data
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    argv = ["fit", "--config", config_path("mlp_small"), "--data.path", str(plain), "--data.observation", MODE]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = [line for line in (captured.out + captured.err).splitlines() if line.strip()]
    text = " ".join(" ".join(lines).split())
    assert len(lines) <= 3 and "Traceback" not in text, lines
    assert f"--data.observation {MODE} needs data of the offset-free expert" in text
    assert "offset_free=true" in text
    assert list(work.iterdir()) == []  # no MLflow store, no checkpoint


def test_relabelled_copies_of_offset_free_data_replay_its_estimates(offset_free_data, tmp_path, paper_robot):
    """A copy of an offset-free demonstration is labelled with the estimate the expert had at each
    state (and its MPC starts from the stored start moved with the state), not with the zero
    estimate a lone state gives; the copies store both and train the observer input."""
    from mpc_clone.core.experts.episode import label_states
    from mpc_clone.core.relabel import RelabelConfig, record_target, relabel
    from mpc_clone.datamodules import MPCDataModule

    of, _ = offset_free_data
    src = {r.index: r for r in iter_episodes(of)}
    relabel(of, tmp_path / "same.h5", RelabelConfig(q_noise=1e-9, qd_noise=0.0))  # the states, unmoved
    for rec in iter_episodes(tmp_path / "same.h5"):
        s = src[rec.index]
        np.testing.assert_allclose(rec.actions, s.actions, atol=1e-3)  # what the expert decided there
        np.testing.assert_array_equal(rec.disturbance, s.disturbance)
        np.testing.assert_allclose(rec.predicted, s.predicted, atol=1e-6)
    relabel(of, tmp_path / "moved.h5", RelabelConfig(q_noise=0.02, qd_noise=0.05))
    expert, sim = OFFSET_FREE.make_expert(paper_robot), OFFSET_FREE.make_sim(paper_robot)
    gaps = []
    for rec in iter_episodes(tmp_path / "moved.h5"):
        s = src[rec.index]
        dx = rec.states.astype(float) - s.states.astype(float)
        moved = s.predicted + np.concatenate([dx[:, :3] + 0.05 * dx[:, 3:], dx[:, 3:]], axis=1)  # one period assumed
        np.testing.assert_allclose(rec.predicted, moved, atol=1e-5)
        held, _ = label_states(expert, sim, record_target(rec), rec.states.astype(float))  # the zero estimate
        gaps.append(np.abs(held - rec.actions).max())
    assert max(gaps) > 0.05  # the replayed estimate changes the labels
    dm = MPCDataModule([str(of), str(tmp_path / "moved.h5")], observation=MODE)
    assert dm.obs_dim == 12


def test_relabelling_offset_free_data_without_estimates_is_one_error(offset_free_data, tmp_path):
    from mpc_clone.core.dataset import DatasetError
    from mpc_clone.core.relabel import RelabelConfig, relabel

    stale = tmp_path / "of.h5"
    shutil.copy(offset_free_data[0], stale)
    with h5py.File(stale, "r+") as f:
        del f["episodes"][sorted(f["episodes"])[0]]["disturbance"]
    with pytest.raises(DatasetError, match="1 of 8 episodes .* store no estimates"):
        relabel(stale, tmp_path / "copies.h5", RelabelConfig())
    assert not (tmp_path / "copies.h5").exists()
