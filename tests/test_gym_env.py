"""`mpc_clone/Reach-v0`: Gymnasium's checker passes on the paper arm and the 7-DOF arm, seeded
resets are the evaluator's episodes, and the expert and exported policies run through the
environment give the evaluator's per-episode errors exactly."""

from __future__ import annotations

import json
import runpy
import sys
import warnings
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mpc_clone.envs  # noqa: F401  (registers the id)
from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, evaluate, expert_factory, specs_for
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.exported import load_exported
from mpc_clone.core.observation import obs_dim
from mpc_clone.core.robot import Robot, asset_path
from mpc_clone.envs import REACH_ID, PolicyRunner, split_observation
from mpc_clone.export_writers import write_formats

ARM7 = asset_path("arm7dof_table.xml")
# check_env's advice on spaces that are not [-1, 1]; every other warning is a failure
ADVISORY = (
    "recommend using a symmetric and normalized space",
    "minimum value is -infinity",
    "maximum value is infinity",
)
EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "gym_rollout.py"


def tiny_export(folder: Path, kind: str, observation: str, n: int, window: int = 1, seed: int = 0) -> Path:
    """An exported policy (the files `mpc-clone export` writes) of small random weights."""
    rng = np.random.default_rng(seed)
    d, hidden = obs_dim(observation, n, window), 8
    arrays: dict = {"kind": np.array(kind), "activation": np.array("tanh" if kind == "mlp" else "none")}
    if kind == "mlp":
        arrays.update(w0=rng.normal(0, 0.3, (d, hidden)), b0=rng.normal(0, 0.1, hidden))
        arrays.update(w1=rng.normal(0, 0.3, (hidden, n)), b1=np.zeros(n))
    else:
        arrays.update(gru0_w_ih=rng.normal(0, 0.3, (d, 3 * hidden)), gru0_w_hh=rng.normal(0, 0.3, (hidden, 3 * hidden)))
        arrays.update(gru0_b_ih=np.zeros(3 * hidden), gru0_b_hh=np.zeros(3 * hidden))
        arrays.update(head_w=rng.normal(0, 0.5, (hidden, n)), head_b=np.zeros(n))
    arrays.update(action_low=np.full(n, -3.0), action_high=np.full(n, 3.0))
    arrays = {k: v.astype(np.float32) if v.dtype.kind == "f" else v for k, v in arrays.items()}
    write_formats(arrays, folder, ("numpy", "onnx"))
    manifest = {
        "name": f"tiny-{kind}", "kind": kind, "activation": str(arrays["activation"]), "observation": observation,
        "window": window, "input_dim": d, "output_dim": n, "layers": 1, "hidden": hidden,
        "action_bounds": {"low": [-3.0] * n, "high": [3.0] * n}, "expert": ExpertSpec().to_dict(),
    }  # fmt: skip
    if observation == "joint_error_observer":  # the offset-free expert's observer, as export records it
        manifest["observer"] = {"gain": 0.5, "delay": 0, "dt": 0.05}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def checked(env) -> list[str]:
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in seen]


@pytest.mark.parametrize("robot", [None, ARM7], ids=["paper", "arm7dof"])
def test_check_env_passes(robot):
    env = gym.make(REACH_ID, robot=robot, steps=5)
    messages = checked(env.unwrapped)
    assert all(any(a in m for a in ADVISORY) for m in messages), messages
    n = env.unwrapped.robot.n
    assert env.observation_space.shape == (3 * n + 6,) and env.action_space.shape == (n,)
    assert len(env.unwrapped.observation_names) == 3 * n + 6
    np.testing.assert_array_equal(env.action_space.high, np.full(n, 50.0))  # the MPC's |u| <= u_max


def test_seeded_resets_are_the_evaluation_episodes(paper_robot):
    env = gym.make(REACH_ID, robot=paper_robot, protocol="random-start", steps=3)
    specs, _ = specs_for(paper_robot, EvalConfig(episodes=3, seed=11, protocol="random-start"), [0, 1, 2])
    obs0, info0 = env.reset(seed=11)
    obs1, info1 = env.reset()
    obs2, _ = env.reset()
    for obs, spec in zip((obs0, obs1, obs2), specs, strict=True):
        parts = split_observation(obs, 3)
        np.testing.assert_array_equal(parts["q"], spec.q0)
        np.testing.assert_array_equal(parts["target"], spec.target.position)
        np.testing.assert_array_equal(parts["q_target"], spec.target.ik.q)
        np.testing.assert_array_equal(parts["ee_pos"], paper_robot.fk(spec.q0))
    assert (info0["episode"], info1["episode"], info0["seed"]) == (0, 1, 11)
    again, info = env.reset(seed=11, options={"episode": 2})
    np.testing.assert_array_equal(again, obs2)
    assert info["episode"] == 2 and env.reset()[1]["episode"] == 3
    assert not np.array_equal(env.reset(seed=12)[0], obs0)


def run_env(env, episodes: int, seed: int, act) -> list[dict]:
    """Per-episode info at the end of each episode and the error after every step."""
    out = []
    for i in range(episodes):
        obs, info = env.reset(seed=seed) if i == 0 else env.reset()
        act.reset(obs) if hasattr(act, "reset") else None
        errors, done = [info["error_m"]], False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            assert reward == -info["error_m"]
            errors.append(info["error_m"])
            done = terminated or truncated
        out.append(info | {"errors": errors})
    return out


def assert_same_episodes(res, infos: list[dict]) -> None:
    assert len(res.episodes) == len(infos)
    for ep, info in zip(res.episodes, infos, strict=True):
        assert info["final_error_m"] == ep.final_error  # exactly
        if ep.failed is None:
            assert info["errors"] == ep.errors
        assert info["steps_to_first_entry"] == ep.steps_to_first_entry
        assert info["failed"] == ep.failed
        assert info["success"] == {k: bool(ep.final_error < float(k)) for k in info["success"]}


def test_the_expert_through_the_env_is_the_evaluators_expert(paper_robot):
    cfg = EvalConfig(episodes=3, steps=25, seed=7)
    res = evaluate(paper_robot, expert_factory(cfg.expert), cfg, latency_decisions=0)
    env = gym.make(REACH_ID, robot=paper_robot, steps=25)
    infos = run_env(env, 3, 7, lambda obs: env.unwrapped.expert_action())
    assert_same_episodes(res, infos)
    assert infos[-1]["final_error_m"] < infos[-1]["errors"][0]  # the expert moved towards the target


def test_the_expert_on_the_7dof_arm():
    robot = Robot(ARM7)
    cfg = EvalConfig(episodes=1, steps=8, seed=3)
    res = evaluate(robot, expert_factory(cfg.expert), cfg, latency_decisions=0)
    env = gym.make(REACH_ID, robot=robot, steps=8)
    assert_same_episodes(res, run_env(env, 1, 3, lambda obs: env.unwrapped.expert_action()))


@pytest.mark.parametrize(
    ("kind", "observation", "protocol"),
    [
        ("mlp", "joint_error", "paper"),
        ("gru", "cartesian_error", "random-start"),
        ("mlp", "joint_error_observer", "paper"),  # the runner's observer fed with the actions it returned
    ],
)
def test_an_exported_policy_through_the_env_matches_evaluate(paper_robot, tmp_path, kind, observation, protocol):
    """Exactly equal with the evaluator's episodes one at a time (batch 1 both sides: a float32
    matmul of a (B, d) batch may round differently from B single rows)."""
    folder = tiny_export(tmp_path / "x", kind, observation, paper_robot.n)
    cfg = EvalConfig(episodes=3, steps=20, seed=5, protocol=protocol, batch_per_worker=1)
    res = evaluate(paper_robot, partial(load_exported, folder, "numpy"), cfg, latency_decisions=0)
    env = gym.make(REACH_ID, robot=paper_robot, steps=20, protocol=protocol)
    infos = run_env(env, 3, 5, PolicyRunner(load_exported(folder), paper_robot.n))
    assert_same_episodes(res, infos)
    assert len({round(i["final_error_m"], 6) for i in infos}) == 3  # three different episodes


def test_a_failing_policy_fails_the_same_way(paper_robot, tmp_path):
    class NaNAfter3:
        observation, window = "cartesian", 1

        def reset(self, batch_size=1):
            self.t = 0

        def __call__(self, obs):
            self.t += 1
            return np.full((len(obs), 3), np.nan if self.t > 3 else 0.0, np.float32)

    cfg = EvalConfig(episodes=1, steps=10, seed=0)
    res = evaluate(paper_robot, lambda robot: NaNAfter3(), cfg, latency_decisions=0)
    env = gym.make(REACH_ID, robot=paper_robot, steps=10)
    infos = run_env(env, 1, 0, PolicyRunner(NaNAfter3(), 3))
    assert_same_episodes(res, infos)
    assert infos[0]["failed"] == "non-finite action at step 3" and len(infos[0]["errors"]) == 5
    with pytest.raises(RuntimeError, match="call reset"):
        env.unwrapped.step(np.zeros(3))


def test_bad_input_is_one_clear_error(paper_robot, tmp_path):
    with pytest.raises(InputError, match="protocol"):
        gym.make(REACH_ID, protocol="sideways")
    with pytest.warns(UserWarning, match="not in the possible render_modes"):  # gymnasium's, before ours
        with pytest.raises(InputError, match="render_mode"):
            gym.make(REACH_ID, render_mode="human")
    with pytest.raises(InputError, match="robot MJCF not found"):
        gym.make(REACH_ID, robot=tmp_path / "none.xml")
    env = gym.make(REACH_ID, robot=paper_robot, steps=2)
    env.reset(seed=0)
    with pytest.raises(InputError, match="shape"):
        env.step(np.zeros(4))
    with pytest.raises(InputError, match="unknown reset options"):
        env.reset(options={"episodes": 3})
    with pytest.raises(InputError, match="inputs"):  # a 3-joint policy on the 7-DOF arm
        PolicyRunner(load_exported(tiny_export(tmp_path / "p", "mlp", "cartesian", 3)), 7)


def test_the_example_runs_an_exported_policy(paper_robot, tmp_path, monkeypatch, capsys):
    folder = tiny_export(tmp_path / "x", "mlp", "joint_error", paper_robot.n)
    args = [str(EXAMPLE), str(folder), "--episodes", "2", "--steps", "6", "--seed", "4"]
    monkeypatch.setattr(sys, "argv", args)
    runpy.run_path(str(EXAMPLE), run_name="__main__")
    out = capsys.readouterr().out
    cfg = EvalConfig(episodes=2, steps=6, seed=4, batch_per_worker=1)
    res = evaluate(paper_robot, partial(load_exported, folder, "numpy"), cfg, latency_decisions=0)
    for ep in res.episodes:
        assert f"episode {ep.index}: final error {100 * ep.final_error:.4f} cm" in out


def test_registration_is_lazy_and_lightning_free():
    """``import mpc_clone.envs`` registers the id without importing the environment (MuJoCo, the
    core); making and running it imports neither Lightning, torch nor MLflow."""
    import subprocess

    code = (
        "import sys, gymnasium as gym\n"
        "import mpc_clone.envs\n"
        "assert 'mpc_clone.envs.reach' not in sys.modules and 'mujoco' not in sys.modules\n"
        "env = gym.make('mpc_clone/Reach-v0', steps=2)\n"
        "env.reset(seed=0); env.step(env.unwrapped.expert_action())\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'lightning', 'torch', 'mlflow'})\n"
        "print(heavy)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "[]"


def test_the_module_prefixed_id_imports_the_module(paper_robot):
    env = gym.make(f"mpc_clone.envs:{REACH_ID}", robot=paper_robot, steps=2)
    assert env.unwrapped.robot is paper_robot
