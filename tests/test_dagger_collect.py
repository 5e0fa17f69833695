"""DAgger collection in the core: mixture rollouts labelled by the expert, written as a round."""

from dataclasses import replace
from functools import partial

import numpy as np
import pytest

from mpc_clone.core.dagger import CollectConfig, collect_round
from mpc_clone.core.dataset import DatasetError, iter_episodes, validate
from mpc_clone.core.expert import ExpertSpec, label_states
from mpc_clone.core.generation import PROFILES, generate


class Sluggish:
    """A weak joint-space policy: the visited states differ from the expert's."""

    observation = "joint_error"
    window = 1

    def __init__(self, robot=None):
        self.robot = robot

    def __call__(self, obs):
        n = obs.shape[1] // 3
        return 3.0 * obs[:, 2 * n :] - 2.0 * obs[:, n : 2 * n]


def _factory(robot):
    return Sluggish(robot)


def test_a_round_labels_the_visited_states_with_the_expert(tmp_path, paper_robot):
    cfg = CollectConfig(round=1, episodes=3, seed=4, beta=0.0, steps=12)
    res = collect_round(paper_robot, _factory, cfg, tmp_path / "r1.h5")
    assert res.written == 3 and res.labels == 36
    spec = ExpertSpec()
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    recs = list(iter_episodes(tmp_path / "r1.h5"))
    for rec in recs:
        assert rec.key == ("dagger", 1, 4, rec.index) and rec.attrs["beta"] == 0.0
        labels, _ = label_states(expert, sim, rec.q_target, rec.states.astype(float))
        np.testing.assert_allclose(rec.actions, labels, atol=2e-3)  # the expert's action at the state
        # beta = 0: the policy drove, so the labels are not what was executed
        q, qd = rec.states[:, :3], rec.states[:, 3:]
        executed = 3.0 * (rec.q_target - q) - 2.0 * qd
        assert np.abs(executed - rec.actions).max() > 1.0
    assert np.array_equal(recs[0].states[0, :3], np.zeros(3))  # mixed protocol: even episodes from q = 0
    assert not np.array_equal(recs[1].states[0, :3], np.zeros(3))


def test_a_round_on_a_moving_task_follows_and_labels_at_the_reference(tmp_path, paper_robot):
    """DAgger on a moving task: the rollouts follow each episode's reference, the round file stores it
    with the task, and each visited state is labelled at its own step of the reference."""
    from mpc_clone.core.dataset import header_task
    from mpc_clone.core.experts.protocol import target_of
    from mpc_clone.core.task import TaskSpec

    task = TaskSpec.parse("circle:radius=0.04,frequency=0.5,lead_in=0.25,ramp=0.25")
    cfg = CollectConfig(round=1, episodes=2, seed=4, beta=0.0, steps=20, protocol="paper", task=task)
    collect_round(paper_robot, _factory, cfg, tmp_path / "r1.h5")
    assert header_task(validate(tmp_path / "r1.h5").header) == task
    spec = ExpertSpec()
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    for rec in iter_episodes(tmp_path / "r1.h5"):
        ref = rec.reference
        assert ref is not None and np.array_equal(rec.targets, ref.positions[: len(rec)].astype(np.float32))
        target = replace(target_of(rec.targets[0], rec.q_target), reference=ref)
        labels, _ = label_states(expert, sim, target, rec.states.astype(float))
        np.testing.assert_allclose(rec.actions, labels, atol=2e-3)
        still, _ = label_states(expert, sim, rec.q_target, rec.states.astype(float))  # without the reference
        assert np.abs(still - rec.actions).max() > 0.1


def test_rounds_are_deterministic_for_any_worker_count_and_resume(tmp_path, paper_robot):
    cfg = CollectConfig(round=2, episodes=4, seed=1, beta=0.5, steps=8, batch=2)
    collect_round(paper_robot, _factory, cfg, tmp_path / "a.h5")
    collect_round(paper_robot, partial(Sluggish), replace(cfg, workers=2), tmp_path / "b.h5")
    a = {r.index: r for r in iter_episodes(tmp_path / "a.h5")}
    b = {r.index: r for r in iter_episodes(tmp_path / "b.h5")}
    assert sorted(a) == sorted(b) == [0, 1, 2, 3]
    for i in a:
        np.testing.assert_array_equal(a[i].states, b[i].states)
        np.testing.assert_array_equal(a[i].actions, b[i].actions)
    again = collect_round(paper_robot, _factory, cfg, tmp_path / "a.h5", resume=True)
    assert again.written == 0 and again.already_done == 4
    with pytest.raises(DatasetError, match="its round is 2 but this run asks for 3"):
        collect_round(paper_robot, _factory, replace(cfg, round=3), tmp_path / "a.h5", resume=True)


def test_rounds_aggregate_with_the_expert_data(tmp_path, paper_robot):
    base = tmp_path / "base.h5"
    generate(base, 3, seed=1, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=8))
    cfg = CollectConfig(round=1, episodes=3, seed=1, beta=0.25, steps=8)
    collect_round(paper_robot, _factory, cfg, tmp_path / "r1.h5")
    info = validate([base, tmp_path / "r1.h5"])
    assert info.episodes == 6 and info.origins == {"expert": 3, "dagger round 1": 3}


def test_a_round_of_the_offset_free_expert_on_perturbed_plants_follows_its_loop(tmp_path, paper_robot):
    """On perturbed plants (the data stream's draws) with beta = 1 a round is the expert's own closed
    loop: its labels and stored estimates are what the expert computed running it; with beta = 0 the
    stored estimates are its observer replayed over the states and the commands the policy sent
    (what a policy's observer computes in closed loop), and the round trains the observer input."""
    from mpc_clone.core.episodes import DATA_STREAM
    from mpc_clone.core.experts.episode import run_expert_episode
    from mpc_clone.core.perturbation import parse_perturbation
    from mpc_clone.core.plant import make_plant
    from mpc_clone.datamodules import MPCDataModule

    spec, pert = ExpertSpec(offset_free=True), parse_perturbation("realistic")
    cfg = CollectConfig(round=1, episodes=2, seed=3, beta=1.0, steps=10, protocol="random-start", expert=spec,
                        perturbation=pert)  # fmt: skip
    collect_round(paper_robot, _factory, cfg, tmp_path / "own.h5")
    assert validate(tmp_path / "own.h5").header["perturbation"] == pert.to_json()
    for rec in iter_episodes(tmp_path / "own.h5"):
        plant = make_plant(spec, paper_robot, pert, 3, rec.index, DATA_STREAM)
        traj = run_expert_episode(spec.make_expert(paper_robot), plant, rec.targets[0], rec.attrs["q0"],
                                  rec.attrs["qd0"], steps=10, ik=None, stall=None)  # fmt: skip
        np.testing.assert_allclose(rec.states, traj.states, atol=1e-5)
        np.testing.assert_allclose(rec.actions, traj.actions, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(rec.disturbance, traj.disturbance, atol=1e-6)
        np.testing.assert_allclose(rec.predicted, traj.predicted, atol=1e-6)
        assert np.abs(rec.disturbance[-1]).max() > 0.05  # the observer did estimate something

    collect_round(paper_robot, _factory, replace(cfg, beta=0.0), tmp_path / "policy.h5")
    for rec in iter_episodes(tmp_path / "policy.h5"):
        observer = spec.observer_params().make(3)
        x = rec.states.astype(float)
        sent = 3.0 * (rec.q_target - x[:, :3]) - 2.0 * x[:, 3:]  # what Sluggish sent at each measured state
        for t in range(len(rec)):
            d = observer.update(x[t], sent[t - 1] if t else None)
            np.testing.assert_allclose(rec.disturbance[t], d, atol=1e-4)
            observer.record(x[t], sent[t])
        assert np.abs(rec.disturbance[-1]).max() > 0.05
    dm = MPCDataModule(
        str(tmp_path / "policy.h5"), observation="joint_error_observer", val_fraction=0.5, test_fraction=0.0
    )
    assert dm.obs_dim == 12


def test_the_mixtures_offset_free_expert_follows_the_loop_where_the_policy_acts(paper_robot):
    """At beta 0.5 the mixture's offset-free expert decides at every step (its observer follows the
    commands the policy executes too), so where its action is executed it is the label."""
    from mpc_clone.core.dagger import _specs
    from mpc_clone.core.episodes import DATA_STREAM, MIXTURE_STREAM, episode_rng
    from mpc_clone.core.evaluation import EvalConfig
    from mpc_clone.core.evaluation.controllers import ExpertController, MixtureController, as_controller
    from mpc_clone.core.evaluation.rollout import run_batch
    from mpc_clone.core.experts.episode import label_trajectory

    spec, steps = ExpertSpec(offset_free=True), 14
    cfg = CollectConfig(round=1, episodes=2, seed=5, beta=0.5, steps=steps, protocol="random-start", expert=spec)
    specs = _specs(paper_robot, cfg, [0, 1])
    mixture = MixtureController(ExpertController(paper_robot, spec), as_controller(Sluggish(), paper_robot), 0.5, 5)
    run_cfg = EvalConfig(episodes=2, steps=steps, seed=5, expert=spec, record_trajectories=True, stream=DATA_STREAM)
    results, _ = run_batch(paper_robot, mixture, specs, run_cfg, ik_time=0.0)
    for ep, res in zip(specs, results, strict=True):
        rng = episode_rng(5, ep.index, MIXTURE_STREAM)
        used = np.array([rng.random() < 0.5 for _ in range(steps)])
        assert used[1:].any() and (~used[:-1]).any()
        labels = label_trajectory(spec.make_expert(paper_robot), spec.make_sim(paper_robot), ep.target,
                                  res.states[:steps], executed=res.actions)  # fmt: skip
        np.testing.assert_allclose(res.actions[used], labels.actions[used], atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [({"round": 0}, "round number"), ({"episodes": 0}, "episodes per round"), ({"beta": 1.5}, "beta")],
)
def test_bad_round_settings_are_refused(kwargs, message):
    args = {"round": 1, "episodes": 2, "seed": 0, "beta": 0.5} | kwargs
    with pytest.raises(ValueError, match=message):
        CollectConfig(**args)
