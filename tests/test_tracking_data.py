"""Moving references in the data and the policies (issue 19, parts 1 and 3): `generate --task`
stores each episode's reference and the task header; the track observation modes read it the
same way in training and closed loop; a track-mode policy fits, evaluates and exports."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import h5py
import numpy as np
import pytest

from mpc_clone.core.dataset import DatasetError, iter_episodes, validate
from mpc_clone.core.episodes import make_episode
from mpc_clone.core.evaluation import EvalConfig, evaluate
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.exported import load_exported
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.observation import PREVIEW_OFFSETS, ObservationBuilder, build_observations, obs_dim
from mpc_clone.core.relabel import RelabelConfig, relabel
from mpc_clone.core.targets import make_sampler
from mpc_clone.core.task import TaskSpec
from mpc_clone.lightning_modules.module_policy import load_checkpoint_policy
from mpc_clone.workflows.cli import main

from .conftest import TINY_FIT

# a small, quick circle: it starts moving after 5 steps, so a 30-step episode follows it
TASK = "circle:radius=0.04,frequency=0.5,lead_in=0.25,ramp=0.25"
STEPS = 30


@pytest.fixture(scope="module")
def circle_data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("track") / "circle.h5"
    args = ["generate", "--out", str(out), "--episodes", "6", "--seed", "3", "--steps", str(STEPS)]
    assert main([*args, "--task", TASK, "--dart-noise", "0.3"]) == 0
    return out


def test_generate_task_writes_references_and_the_task_header(circle_data, paper_robot):
    task = TaskSpec.parse(TASK)
    with h5py.File(circle_data) as f:
        assert json.loads(f.attrs["task"]) == task.to_dict()
        assert all("reference" in g for g in f["episodes"].values())
    sampler = make_sampler("auto", IKSolver(paper_robot, ExpertSpec().ik))
    recs = list(iter_episodes(circle_data))
    assert len(recs) == 6
    for rec in recs:
        # the stored reference is the one the episode's seed draws, bit for bit
        spec = make_episode(paper_robot, sampler, 3, rec.index, "random", 0.1, 0.5, task=task, steps=STEPS, dt=0.05)
        want = spec.target.reference
        for name, value in want.to_arrays().items():
            np.testing.assert_array_equal(getattr(rec.reference, name), value, err_msg=name)
        assert (rec.reference.segments, rec.reference.lead_in, rec.reference.preview) == ((), 5, True)
        assert len(rec.reference) == STEPS + 32
        # the targets row t is the reference point of step t, and the reference moves
        np.testing.assert_allclose(rec.targets, want.positions[:STEPS], atol=1e-6)
        assert np.linalg.norm(rec.targets[-1] - rec.targets[0]) > 0.02


def test_a_reach_file_header_has_no_task_and_files_of_two_tasks_do_not_mix(circle_data, tmp_path, capsys):
    reach = tmp_path / "reach.h5"
    assert main(["generate", "--out", str(reach), "--episodes", "2", "--seed", "3", "--steps", "10"]) == 0
    with h5py.File(reach) as f:
        assert "task" not in f.attrs and all("reference" not in g for g in f["episodes"].values())
    assert all(r.reference is None for r in iter_episodes(reach))
    with pytest.raises(DatasetError, match="follow the task reach.*circle"):
        validate([circle_data, reach])
    # resuming a file with another task is refused (nothing is added to it)
    capsys.readouterr()
    args = ["generate", "--out", str(reach), "--episodes", "2", "--seed", "3", "--steps", "10", "--resume"]
    assert main([*args, "--task", TASK]) == 2
    assert "its task is" in capsys.readouterr().out
    assert validate(reach).episodes == 2


def test_the_nmpc_expert_is_refused_for_a_moving_task(tmp_path, capsys):
    out = tmp_path / "x.h5"
    args = ["generate", "--out", str(out), "--episodes", "1", "--seed", "0", "--task", "circle", "--expert", "nmpc"]
    assert main(args) == 2
    assert "does not track" in capsys.readouterr().out and not out.exists()


def test_relabel_labels_at_the_reference(circle_data, tmp_path):
    """Copies with (almost) no noise get the expert's own labels back: the states of step t are
    labelled at the reference's step t, not at a fixed target."""
    out = tmp_path / "r.h5"
    relabel(circle_data, out, RelabelConfig(q_noise=1e-9, qd_noise=0.0))
    with h5py.File(out) as f:
        assert json.loads(f.attrs["task"])["kind"] == "circle"
    src = {r.index: r for r in iter_episodes(circle_data)}
    copies = list(iter_episodes(out))
    assert len(copies) == len(src)
    for c in copies:
        np.testing.assert_array_equal(c.reference.positions, src[c.index].reference.positions)
        np.testing.assert_allclose(c.actions, src[c.index].actions, atol=2e-3)


def _recorder(mode: str, window: int):
    class Recorder:
        observation, seen = mode, []

        def __init__(self):
            self.window = window

        def __call__(self, obs):
            self.seen.append(obs.copy())
            return np.zeros((len(obs), 3))

    return Recorder()


@pytest.mark.parametrize("kind", ["circle", "jump"])
def test_closed_loop_track_observations_equal_the_training_views(paper_robot, kind):
    task = TaskSpec.parse(TASK if kind == "circle" else "jump:jump_at=0.4")
    cfg = EvalConfig(episodes=2, steps=12, task=task, record_trajectories=True)
    for mode, window in (("joint_track", 1), ("cartesian_track", 1), ("joint_track", 3)):
        rec = _recorder(mode, window)
        res = evaluate(paper_robot, lambda _r, rec=rec: rec, cfg, latency_decisions=0)
        from mpc_clone.core.evaluation import specs_for

        specs, _ = specs_for(paper_robot, cfg, [e.index for e in res.episodes])
        for b, (ep, spec) in enumerate(zip(res.episodes, specs, strict=True)):
            ref = spec.target.reference
            states = ep.states[:-1]
            ee = np.array([paper_robot.fk(x[:3]) for x in states])
            train = build_observations(mode, states, ref.positions[:12], ee, ep.q_target, window, reference=ref)
            live = np.array([step[b] for step in rec.seen])
            assert live.shape == (12, obs_dim(mode, 3, window))
            np.testing.assert_allclose(live, train, rtol=0, atol=1e-12, err_msg=f"{kind} {mode} window {window}")
            t, q = 7, states[7, :3]
            goal = train[t, 6 * window :]
            if mode == "joint_track":  # hand-built row: [q_ref(t) - q, qd_ref(t), q_ref(t+o) - q ...]
                ahead = [t + o if ref.preview else t for o in PREVIEW_OFFSETS]
                want = np.concatenate([ref.joints[t] - q, ref.velocities[t], *(ref.joints[i] - q for i in ahead)])
                np.testing.assert_allclose(goal, want, atol=1e-12)
            elif kind == "jump":  # no preview: every point shown is the current one
                np.testing.assert_allclose(goal.reshape(-1, 3), np.tile(ref.positions[t] - ee[t], (5, 1)), atol=1e-12)


def test_track_modes_on_reach_are_the_constant_target(paper_robot):
    rng = np.random.default_rng(0)
    states, ee = rng.normal(size=(4, 6)), rng.normal(size=(4, 3))
    target, q_target = np.array([0.3, 0.1, 0.4]), np.array([0.2, -0.3, 0.5])
    obs = build_observations("joint_track", states, np.tile(target, (4, 1)), ee, q_target)
    q = states[:, :3]
    np.testing.assert_allclose(obs[:, 6:9], q_target - q)
    np.testing.assert_allclose(obs[:, 9:12], 0.0)
    np.testing.assert_allclose(obs[:, 12:], np.tile(q_target - q, (1, len(PREVIEW_OFFSETS))))
    live = ObservationBuilder("cartesian_track")
    live.reset(target[None], q_target[None])
    np.testing.assert_allclose(live(states[:1], ee[:1])[0, 6:], np.tile(target - ee[0], len(PREVIEW_OFFSETS) + 1))


@pytest.mark.parametrize(("config", "view"), [("mlp_small", None), ("gru_shallow", "sequence")])
def test_fit_evaluate_and_export_a_track_mode_policy(circle_data, tmp_path, paper_robot, config, view, capsys):
    from mpc_clone.workflows.train import cli_main, config_path

    args = ["fit", "--config", config_path(config), "--data.path", str(circle_data)]
    args += ["--data.observation", "joint_track", *(["--data.view", view] if view else [])]
    args += ["--data.val_fraction", "0.2", "--data.test_fraction", "0"]
    args += ["--trainer.logger.init_args.tracking_uri", f"sqlite:///{tmp_path}/mlflow.db"]
    args += ["--checkpoint.root", str(tmp_path / "ck"), "--trainer.callbacks.steps", str(STEPS)]
    cli = cli_main(args + TINY_FIT)
    ckpt = cli.trainer.checkpoint_callback.best_model_path
    policy = load_checkpoint_policy(ckpt)
    assert policy.observation == "joint_track" and policy.input_dim == obs_dim("joint_track", 3)
    cfg = EvalConfig(episodes=2, steps=STEPS, task=TaskSpec.parse(TASK))
    res = evaluate(paper_robot, partial(load_checkpoint_policy, ckpt), cfg, latency_decisions=0)
    assert res.summary["observation"] == "joint_track" and len(res.episodes) == 2
    assert all(e.failed is None and np.all(np.isfinite(e.errors)) for e in res.episodes)
    if view is None:  # the exported policy records its mode and preview and evaluates like its checkpoint
        from mpc_clone.workflows.export import export

        manifest = export(ckpt, tmp_path / "x", formats=("numpy",), parity_decisions=50, log_to_mlflow=False)
        assert manifest["observation"] == "joint_track" and manifest["preview_offsets"] == list(PREVIEW_OFFSETS)
        assert manifest["task"]["kind"] == "circle" and len(manifest["input_names"]) == manifest["input_dim"]
        exp = evaluate(paper_robot, partial(load_exported, tmp_path / "x", "numpy"), cfg, latency_decisions=0)
        np.testing.assert_allclose(
            [e.errors for e in exp.episodes], [e.errors for e in res.episodes], atol=1e-4
        )
        # `evaluate` without --task scores a policy on the task it was trained for (checkpoint and export)
        import json

        from mpc_clone.workflows.cli import main

        for i, policy in enumerate((ckpt, str(tmp_path / "x"))):
            out = tmp_path / f"e{i}.json"
            argv = ["evaluate", "--policy", policy, "--episodes", "1", "--steps", str(STEPS), "--workers", "1"]
            assert main([*argv, "--latency-decisions", "0", "--out", str(out)]) == 0
            assert json.loads(out.read_text())["task"] == TaskSpec.parse(TASK).to_dict()
        # certify too; the robustness sweep (reach only) refuses it in one line
        cert = tmp_path / "cert.json"
        argv = ["certify", ckpt, "--episodes", "1", "--steps", str(STEPS), "--workers", "1", "--no-mlflow"]
        assert main([*argv, "--out", str(cert)]) == 0
        assert json.loads(cert.read_text())["task"]["task"] == TaskSpec.parse(TASK).to_dict()
        capsys.readouterr()
        assert main(["robustness", ckpt, "--episodes", "1", "--workers", "1"]) == 2
        assert "was trained on a moving task (circle" in capsys.readouterr().out
        # DAgger on the task: its round follows the references (stored with the task) and selects on
        # the tracking error of validation episodes of the task
        from rich.console import Console

        from mpc_clone.core.dataset import header_task, iter_episodes, validate
        from mpc_clone.workflows.dagger import DaggerSettings, run_dagger

        uri = f"sqlite:///{tmp_path}/dagger.db"
        settings = DaggerSettings(
            checkpoint=ckpt, data=[str(circle_data)], config=config_path(config), out=str(tmp_path / "rounds"),
            rounds=1, episodes=2, betas=[0.5], max_epochs=1, val_episodes=1, workers=1, eval_episodes=1,
            tracking_uri=uri, protocols=["paper"],
            extra_args=[*TINY_FIT, "--checkpoint.root", str(tmp_path / "dck"), "--trainer.callbacks.steps", str(STEPS)],
        )  # fmt: skip
        result = run_dagger(Console(width=160), settings)
        round1 = tmp_path / "rounds" / "round-1.h5"
        assert header_task(validate(round1).header) == TaskSpec.parse(TASK)
        assert all(r.reference is not None for r in iter_episodes(round1))
        val = result["history"][0]["val"]
        assert val is not None


def test_an_episode_whose_reference_is_refused_is_skipped_with_its_reason(tmp_path, monkeypatch, paper_robot):
    """One infeasible reference mid-run is one skipped episode naming why, not the end of the run."""
    from mpc_clone.core import generation
    from mpc_clone.core.targets import UnreachableTargetError

    real = generation.EpisodeMaker.episode

    def episode(self, index):
        if index == 1:
            raise UnreachableTargetError("task circle: no feasible reference after 200 draws (refused by ik: 200)")
        return real(self, index)

    monkeypatch.setattr(generation.EpisodeMaker, "episode", episode)
    prof = generation.Profile("coverage", steps=12, task=TaskSpec.parse(TASK))
    res = generation.generate(tmp_path / "x.h5", 3, 0, paper_robot, profile=prof)
    assert (res.written, res.skipped) == (2, 1)
    # a refused episode is not an expert failure: failures count the kept episodes that missed 2 cm
    assert res.failures == sum(not r.attrs["reached"] for r in iter_episodes(tmp_path / "x.h5"))
    assert res.reasons.get("reference_refused") == 1 and res.target_rejection["kept"] == 2
    with h5py.File(tmp_path / "x.h5") as f:
        assert list(f["skipped"]) == ["000001"] and "no feasible reference" in f["skipped/000001"].attrs["reason"]
    assert validate(tmp_path / "x.h5").skipped == 1
