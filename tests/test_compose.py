"""Cartesian-goal policies: branches found in the IK data, a learned IK, and the composition
exported as one policy that the evaluator runs on the paper's Cartesian input."""

from dataclasses import replace
from functools import partial

import numpy as np
import pytest
import torch

from mpc_clone.core.evaluation import EvalConfig, evaluate
from mpc_clone.core.exported import load_exported
from mpc_clone.core.generation import PROFILES, generate
from mpc_clone.core.ik_data import ik_pairs
from mpc_clone.core.numpy_policy import chain_fk
from mpc_clone.lightning_modules.components.ik_head import discover_branches, fit_branch_ik
from mpc_clone.workflows.compose import compose, fk_arrays
from mpc_clone.workflows.train import cli_main, config_path


def test_branches_are_the_components_where_the_ik_solution_jumps():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (3000, 3))
    q = np.stack([p[:, 0], p[:, 1], p[:, 2]], 1)
    q[p[:, 0] < 0, 1] += 2.0  # a second branch: the solution jumps across the plane x = 0
    labels = discover_branches(p, q)
    assert set(labels) == {0, 1}
    assert np.all(labels[p[:, 0] < -0.05] == labels[np.argmin(p[:, 0])])
    assert np.all(labels[p[:, 0] > 0.05] != labels[np.argmin(p[:, 0])])
    assert set(discover_branches(p, np.stack([p[:, 0]] * 3, 1))) == {0}  # smooth everywhere: one branch


def test_the_learned_ik_reaches_on_the_paper_arm(paper_robot):
    p, q, solves = ik_pairs(paper_robot, 1000, seed=0)
    assert solves >= 1000 and q.shape == (1000, 3)
    again, _, _ = ik_pairs(paper_robot, 600, seed=0, workers=2)
    np.testing.assert_array_equal(p[:600], again)  # the same pairs for any worker count
    net, info = fit_branch_ik(p, q, paper_robot.lower, paper_robot.upper, epochs=8)
    assert info["branches"] == 2  # the forward and backward shoulder branches of the paper's IK
    test_p, _, _ = ik_pairs(paper_robot, 100, seed=1)
    with torch.no_grad():
        q_hat = net(torch.as_tensor(test_p, dtype=torch.float32)).numpy().astype(float)
    err = np.array([np.linalg.norm(paper_robot.fk(a) - b) for a, b in zip(q_hat, test_p, strict=True)])
    # a few epochs on 1000 pairs: centimetres, not the tens of centimetres of averaged branches
    assert np.median(err) < 0.06 and err.max() < 0.2
    assert paper_robot.within_limits(q_hat.max(0)) and paper_robot.within_limits(q_hat.min(0))


@pytest.fixture(scope="module")
def two_link_checkpoint(two_link_path, tmp_path_factory):
    from mpc_clone.core.robot import Robot

    root = tmp_path_factory.mktemp("compose")
    data = root / "two_link.h5"
    robot = Robot(two_link_path, site="tip")
    generate(data, 12, seed=0, robot=robot, profile=replace(PROFILES["coverage"], steps=40))
    args = ["fit", "--config", config_path("mlp_small"), "--data.path", str(data), "--trainer.max_epochs", "2"]
    args += ["--trainer.limit_val_batches", "1", "--trainer.callbacks.every_n_epochs", "null"]
    args += ["--trainer.callbacks.episodes", "2", "--trainer.callbacks.workers", "1"]
    args += ["--trainer.callbacks.latency_decisions", "0", "--checkpoint.monitor", "val/loss"]
    args += ["--checkpoint.root", str(root / "ck"), "--trainer.logger.init_args.tracking_uri", f"sqlite:///{root}/m.db"]
    return cli_main(args).trainer.checkpoint_callback.best_model_path, robot


def test_compose_exports_one_cartesian_policy_on_a_second_arm(two_link_checkpoint, tmp_path):
    ckpt, robot = two_link_checkpoint
    manifest = compose(ckpt, tmp_path / "c", ik_samples=400, ik_epochs=3, workers=1, parity_decisions=200)
    assert manifest["observation"] == "cartesian" and manifest["input_dim"] == 2 * 2 + 3
    assert manifest["kind"] == "composed" and not manifest["needs_ik_target"]
    assert max(manifest["parity"]["max_abs_diff"].values()) <= 1e-5
    assert manifest["ik"]["samples"] == 400 and manifest["ik"]["branches"] >= 1
    assert manifest["ik"]["fk_weight"] == 1.0  # the hand-position loss, by default (its own FK of this arm)
    cfg = EvalConfig(episodes=3, steps=20)
    results = [
        evaluate(robot, partial(load_exported, tmp_path / "c", fmt), cfg, latency_decisions=0)
        for fmt in ("numpy", "onnx", "torchscript")
    ]
    assert all(r.summary["observation"] == "cartesian" and r.summary["failed_episodes"] == 0 for r in results)
    finals = [[e.final_error for e in r.episodes] for r in results]
    np.testing.assert_allclose(finals[0], finals[1], atol=1e-5)
    np.testing.assert_allclose(finals[0], finals[2], atol=1e-5)
    # the refinement by default; ONNX and TorchScript compute the goal's angles once per goal
    assert manifest["ik"]["refine"]["steps"] == 10 and manifest["ik"]["refine"]["posture"] == "home"
    obs = np.zeros((2, 7), np.float32)
    obs[:, 4:] = [[0.3, 0.1, 0.2], [0.2, -0.2, 0.2]]
    for fmt in ("onnx", "torchscript"):
        policy = load_exported(tmp_path / "c", fmt)
        policy.reset(2)
        first, _ = policy(obs), policy._goal[1].copy()
        assert policy._goal_state(obs)[1]  # the same goal: reused
        obs[:, :2] += 0.1  # the arm moved, the goal did not
        np.testing.assert_allclose(policy(obs), load_exported(tmp_path / "c", fmt)(obs), atol=1e-6)
        obs[:, :2] -= 0.1
        np.testing.assert_allclose(policy(obs), first, atol=1e-6)


def test_compose_refuses_a_cartesian_policy(tmp_path, fitted_checkpoint):
    from mpc_clone.core.exported import ExportError

    ckpt = fitted_checkpoint("mlp_small", "cartesian").best
    with pytest.raises(ExportError, match="joint-goal policy"):
        compose(ckpt, tmp_path / "c", ik_samples=100, ik_epochs=1, workers=1)


def test_compose_and_export_of_one_checkpoint_both_stay_in_its_mlflow_run(two_link_checkpoint, tmp_path):
    import json
    from pathlib import Path

    import mlflow

    from mpc_clone.lightning_modules.checkpoint_io import checkpoint_meta
    from mpc_clone.workflows.export import export

    ckpt, _ = two_link_checkpoint
    export(ckpt, tmp_path / "e", parity_decisions=50)
    compose(ckpt, tmp_path / "c", ik_samples=200, ik_epochs=1, workers=1, parity_decisions=50,
            register="two-link-composed")  # fmt: skip
    meta = checkpoint_meta(ckpt)
    client = mlflow.MlflowClient(meta["mlflow_tracking_uri"], registry_uri=meta["mlflow_tracking_uri"])
    # both are MLflow models of the run (its Models column): "policy" and "composed"; the composed one registered
    outputs = client.get_run(meta["mlflow_run_id"]).outputs.model_outputs
    names: dict[str, set[str]] = {}  # the session's other compose tests log theirs on this run too
    for o in outputs:
        names.setdefault(client.get_logged_model(o.model_id).name, set()).add(o.model_id)
    assert {"policy", "composed"} <= set(names)
    mv = client.get_model_version("two-link-composed", "1")
    assert mv.run_id == meta["mlflow_run_id"] and mv.source in {f"models:/{m}" for m in names["composed"]}
    for folder, kind in (("export", "mlp"), ("compose", "composed")):
        names = {a.path for a in client.list_artifacts(meta["mlflow_run_id"], folder)}
        assert f"{folder}/manifest.json" in names
        text = mlflow.artifacts.download_artifacts(
            run_id=meta["mlflow_run_id"], artifact_path=f"{folder}/manifest.json",
            dst_path=str(tmp_path / folder), tracking_uri=meta["mlflow_tracking_uri"],
        )  # fmt: skip
        assert json.loads(Path(text).read_text())["kind"] == kind


def test_the_differentiable_forward_kinematics_is_mujocos_on_every_shipped_arm():
    """ChainFK (PyTorch, batched, from Robot.chain()) puts the hand where MuJoCo's mj_kinematics
    does, to 1e-12 m, on the paper arm, the 7-DOF arm beside its table and the servo arm (a held
    gripper off the chain); and its gradient is the MuJoCo Jacobian's."""
    import numpy as np
    import torch

    from mpc_clone.core.robot import Robot
    from mpc_clone.lightning_modules.components.fk import ChainFK

    assets = "src/mpc_clone/core/assets"
    for path in (None, f"{assets}/arm7dof_table.xml", f"{assets}/servo6dof/arm.xml"):
        robot = Robot(path)
        fk = ChainFK(robot.chain()).double()
        q = np.random.default_rng(0).uniform(robot.lower, robot.upper, (20, robot.n))
        ours = fk(torch.as_tensor(q)).numpy()
        np.testing.assert_allclose(ours, [robot.fk(x) for x in q], atol=1e-12)
        x = torch.as_tensor(q[0], dtype=torch.float64).requires_grad_(True)
        jac = torch.autograd.functional.jacobian(lambda v, fk=fk: fk(v[None])[0], x).numpy()
        np.testing.assert_allclose(jac, robot.jacobian(q[0])[1], atol=1e-9)
        # the exported NumPy form (chain_fk on fk_arrays: what refine_ik steps on), batched
        p_np, jac_np = chain_fk(q, fk_arrays(robot.chain()))
        np.testing.assert_allclose(p_np, ours, atol=1e-12)
        np.testing.assert_allclose(jac_np, [robot.jacobian(x)[1] for x in q], atol=1e-12)


def test_the_refinement_lands_the_hand_and_keeps_the_plain_answer_where_the_pull_misses():
    """refine_ik on the 7-DOF arm from guesses 0.1 rad off a solution: plain steps put the hand on
    the target; with the pull toward home the answer is the pull's where it lands within tol of
    the plain one, and the plain one otherwise (tol -1: always plain; tol inf: always the pull's)."""
    from mpc_clone.core.numpy_policy import refine_ik
    from mpc_clone.core.robot import Robot
    from mpc_clone.core.robot.mjcf import asset_path

    robot = Robot(asset_path("arm7dof_table.xml"))
    a = fk_arrays(robot.chain()) | {"ik_lower": robot.lower, "ik_upper": robot.upper, "ik_posture": robot.home}
    rng = np.random.default_rng(0)
    solution = rng.uniform(0.7 * robot.lower, 0.7 * robot.upper, (30, robot.n))
    p = chain_fk(solution, a)[0]
    guess = solution + rng.normal(0, 0.1, solution.shape)
    plain = refine_ik(guess, p, a, 10, 0.01)
    assert np.linalg.norm(chain_fk(plain, a)[0] - p, axis=1).max() < 1e-6
    assert not np.allclose(plain, solution, atol=1e-3)  # a redundant arm: another posture, the same hand
    pulled = refine_ik(guess, p, a, 10, 0.01, 0.3, polish=3, tol=np.inf)
    home_gap = np.linalg.norm(pulled - robot.home, axis=1) - np.linalg.norm(plain - robot.home, axis=1)
    assert np.median(home_gap) < 0  # nearer home
    np.testing.assert_array_equal(refine_ik(guess, p, a, 10, 0.01, 0.3, polish=3, tol=-1.0), plain)
    guarded = refine_ik(guess, p, a, 10, 0.01, 0.3, polish=3, tol=1e-4)
    miss = np.linalg.norm(chain_fk(guarded, a)[0] - p, axis=1)
    assert miss.max() <= 1e-4 + 1e-6
    assert all(np.array_equal(g, pl) or np.array_equal(g, pu) for g, pl, pu in zip(guarded, plain, pulled, strict=True))


def test_the_learned_ik_with_the_hand_position_loss_puts_the_hand_closer():
    """fit_branch_ik with the FK loss: on the same IK data and epochs its answers put the paper
    arm's hand closer to held-out targets than the joint-space loss alone, and it says so."""
    import numpy as np
    import torch

    from mpc_clone.core.ik_data import ik_pairs
    from mpc_clone.core.robot import Robot
    from mpc_clone.lightning_modules.components.fk import ChainFK
    from mpc_clone.lightning_modules.components.ik_head import fit_branch_ik

    robot = Robot()
    p, q, _ = ik_pairs(robot, 600, seed=0)
    held, _, _ = ik_pairs(robot, 200, seed=1)
    errors = {}
    for w in (0.0, 1.0):
        fk = ChainFK(robot.chain()).float() if w else None
        net, info = fit_branch_ik(p, q, robot.lower, robot.upper, epochs=8, hidden=[64, 64], fk=fk, fk_weight=w)
        with torch.no_grad():
            q_hat = net(torch.as_tensor(held, dtype=torch.float32)).numpy().astype(float)
        errors[w] = np.median([np.linalg.norm(robot.fk(a) - b) for a, b in zip(q_hat, held, strict=True)])
        assert ("fk_weight" in info) == bool(w)
    assert errors[1.0] < errors[0.0]


def test_a_negative_hand_position_weight_is_one_line_before_any_work(tmp_path, capsys):
    from mpc_clone.workflows.cli import main

    assert main(["compose", str(tmp_path / "none.ckpt"), "--out", str(tmp_path / "c"), "--ik-fk-weight", "-1"]) == 2
    out = capsys.readouterr()
    assert "--ik-fk-weight must be >= 0, got -1.0" in out.out + out.err and not (tmp_path / "c").exists()


def test_an_arm_without_a_hinge_and_slide_chain_is_one_error_naming_the_way_out(two_link_checkpoint, tmp_path,
                                                                              monkeypatch):  # fmt: skip
    from mpc_clone.core.exported import ExportError
    from mpc_clone.core.robot import Robot

    def no_chain(self):
        raise ValueError("joint 2 on the chain to the site is neither a hinge nor a slide")

    monkeypatch.setattr(Robot, "chain", no_chain)
    ckpt, _ = two_link_checkpoint
    with pytest.raises(ExportError, match="neither a hinge nor a slide.*use --ik-fk-weight 0"):
        compose(ckpt, tmp_path / "c", ik_samples=100, ik_epochs=1, workers=1)
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").iterdir())
