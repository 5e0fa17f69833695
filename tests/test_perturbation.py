"""Plant perturbations (core/perturbation.py, core/plant.py): the none preset changes nothing, draws
are reproducible and worker-count independent, every axis has its effect on the plant and only
there, the spec is recorded in headers, JSON and cache keys, and bad specs are one line."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, replace

import h5py
import mujoco
import numpy as np
import pytest

from mpc_clone.core.dataset import validate
from mpc_clone.core.episodes import EVAL_STREAM
from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, evaluate, expert_factory
from mpc_clone.core.evaluation.cache import CACHE_FORMAT, expert_cache_key
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.generation import Profile, generate
from mpc_clone.core.perturbation import (
    NONE,
    PRESETS,
    PerturbationSpec,
    parse_perturbation,
    perturbation_from_record,
)
from mpc_clone.core.plant import PerturbedSim, make_plant
from mpc_clone.core.sim import ArmSim
from mpc_clone.workflows.cli import main

Q0 = np.array([0.3, -0.4, 0.6])


def _sim(robot, actuation="computed_torque", **fields) -> PerturbedSim:
    spec = ExpertSpec(actuation=actuation)
    return PerturbedSim(spec.make_sim(robot), PerturbationSpec(name="t", **fields).draw(robot, 0, 0, EVAL_STREAM))


def _run(sim: ArmSim, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True states after each step, applied torques, and what the controller saw."""
    sim.reset(Q0)
    true, torques, seen = [], [], []
    for u in commands:
        seen.append(sim.state())
        torques.append(sim.step(u).torque)
        true.append(np.concatenate([sim.data.qpos[sim.robot.qpos_idx], sim.data.qvel[sim.robot.dof_idx]]))
    return np.array(true), np.array(torques), np.array(seen)


COMMANDS = np.random.default_rng(3).normal(0.0, 2.0, (12, 3))


# ---------------------------------------------------------------------- none changes nothing
def test_none_builds_the_plain_simulation_and_a_neutral_draw_is_bit_identical(paper_robot):
    spec = ExpertSpec()
    sim = make_plant(spec, paper_robot, NONE, 0, 0, EVAL_STREAM)
    assert type(sim) is ArmSim and PerturbationSpec(name="renamed").is_none
    for actuation in ("computed_torque", "bias"):
        a = _run(ExpertSpec(actuation=actuation).make_sim(paper_robot), COMMANDS)
        b = _run(_sim(paper_robot, actuation), COMMANDS)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_none_keeps_the_expert_cache_key_and_the_numbers(paper_robot):
    from mpc_clone import __version__

    cfg = EvalConfig(episodes=2, steps=15, seed=4, workers=1)
    old = {k: v for k, v in asdict(cfg).items() if k not in ("workers", "batch_per_worker", "record_qpos", "expert")}
    for k in ("record_trajectories", "perturbation", "stream", "task"):  # fields newer than the key
        old.pop(k)
    old.update(robot=paper_robot.sha256, expert=cfg.expert.to_dict(), version=__version__, format=CACHE_FORMAT)
    old_key = hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()[:20]
    assert expert_cache_key(paper_robot, cfg) == old_key
    real = replace(cfg, perturbation=PRESETS["realistic"])
    assert expert_cache_key(paper_robot, real) != expert_cache_key(paper_robot, cfg)
    nominal = evaluate(paper_robot, expert_factory(cfg.expert), cfg, latency_decisions=0)
    perturbed = evaluate(paper_robot, expert_factory(cfg.expert), real, latency_decisions=0)
    assert nominal.summary["perturbation_fingerprint"] is None and nominal.summary["perturbation"]["name"] == "none"
    assert perturbed.summary["perturbation_fingerprint"] == PRESETS["realistic"].fingerprint()
    assert perturbation_from_record(perturbed.summary["perturbation"]) == PRESETS["realistic"]
    assert [e.errors for e in nominal.episodes] != [e.errors for e in perturbed.episodes]


# ---------------------------------------------------------------------- draws
def test_draws_depend_on_seed_stream_and_index_only(paper_robot):
    spec = PRESETS["harsh"]
    a, b = spec.draw(paper_robot, 7, 3, EVAL_STREAM), spec.draw(paper_robot, 7, 3, EVAL_STREAM)
    assert a.summary() == b.summary() and a.pushes == b.pushes and a.noise_seed == b.noise_seed
    for other in (spec.draw(paper_robot, 7, 4, EVAL_STREAM), spec.draw(paper_robot, 8, 3, EVAL_STREAM),
                  spec.draw(paper_robot, 7, 3, 0)):  # fmt: skip
        assert other.summary() != a.summary()
    lo, hi = spec.mass_scale
    moving = a.body_scale[paper_robot.arm_bodies]
    assert np.all((moving >= lo) & (moving <= hi)) and np.all(a.body_scale[~paper_robot.arm_bodies] == 1.0)
    assert spec.delay_steps[0] <= a.delay_steps <= spec.delay_steps[1]


def test_perturbed_evaluation_is_worker_count_independent(paper_robot):
    cfg = EvalConfig(episodes=2, steps=12, seed=2, workers=1, batch_per_worker=1, perturbation=PRESETS["harsh"])
    one = evaluate(paper_robot, expert_factory(cfg.expert), cfg, latency_decisions=0)
    two = evaluate(paper_robot, expert_factory(cfg.expert), replace(cfg, workers=2), latency_decisions=0)
    assert [e.errors for e in one.episodes] == [e.errors for e in two.episodes]


# ---------------------------------------------------------------------- each axis
def test_payload_and_mass_change_the_plants_gravity_torque_not_the_controllers(paper_robot):
    sim = _sim(paper_robot, payload_kg=0.5)
    sim.reset(Q0)
    nominal = ExpertSpec().make_sim(paper_robot)
    nominal.reset(Q0)
    np.testing.assert_allclose(sim.bias(), nominal.bias(), atol=1e-12)  # what the expert reads
    plant = sim.data.qfrc_bias[paper_robot.dof_idx]
    # the extra weight at the site: tau = J^T (m g) on the arm joints
    jac = np.zeros((3, paper_robot.model.nv))
    mujoco.mj_jacSite(sim.model, sim.data, jac, None, paper_robot.site_id)
    expected = jac[:, paper_robot.dof_idx].T @ np.array([0.0, 0.0, 0.5 * 9.81])
    np.testing.assert_allclose(plant - nominal.bias(), expected, atol=1e-9)
    body = int(paper_robot.model.site_bodyid[paper_robot.site_id])
    assert sim.model.body_mass[body] == pytest.approx(paper_robot.model.body_mass[body] + 0.5)
    heavy = _sim(paper_robot, mass_scale=(1.3, 1.3))
    moving = paper_robot.arm_bodies
    assert np.allclose(heavy.model.body_mass[moving], 1.3 * paper_robot.model.body_mass[moving])
    assert not np.allclose(_run(heavy, COMMANDS)[0], _run(nominal, COMMANDS)[0], atol=1e-4)


def test_delay_executes_the_command_of_one_period_before(paper_robot):
    late, late_tau, _ = _run(_sim(paper_robot, delay_steps=(1, 1)), COMMANDS)
    shifted = np.vstack([np.zeros((1, 3)), COMMANDS[:-1]])
    now, now_tau, _ = _run(_sim(paper_robot), shifted)
    np.testing.assert_array_equal(late, now)
    np.testing.assert_array_equal(late_tau, now_tau)
    assert not np.allclose(late_tau, _run(_sim(paper_robot), COMMANDS)[1])


def test_noise_changes_only_what_the_controller_sees(paper_robot):
    noisy = _sim(paper_robot, q_noise=1e-3, qd_noise=1e-2)
    true_a, tau_a, seen = _run(noisy, COMMANDS)
    exact = _sim(paper_robot)
    true_b, tau_b, clean = _run(exact, COMMANDS)
    np.testing.assert_array_equal(true_a, true_b)  # the plant integrates the same
    np.testing.assert_array_equal(tau_a, tau_b)
    err = seen - clean
    assert 2e-4 < np.std(err[:, :3]) < 3e-3 and 2e-3 < np.std(err[:, 3:]) < 3e-2
    np.testing.assert_array_equal(noisy.ee_pos(), exact.ee_pos())  # success is measured on the true plant
    q_seen = noisy.state()[:3]
    np.testing.assert_allclose(noisy.observed_ee_pos(), paper_robot.fk(q_seen), atol=1e-9)
    assert np.linalg.norm(noisy.observed_ee_pos() - noisy.ee_pos()) > 0


def test_gain_friction_damping_and_pushes_act_on_the_plant(paper_robot):
    base_true, base_tau, _ = _run(_sim(paper_robot, actuation="bias"), COMMANDS)
    weak = _sim(paper_robot, actuation="bias", gain_scale=(0.8, 0.8))
    _, weak_tau, _ = _run(weak, COMMANDS[:1])
    np.testing.assert_allclose(weak_tau[0], 0.8 * base_tau[0], rtol=2e-2)
    for fields in ({"extra_friction": (0.02, 0.02)}, {"extra_damping": (0.05, 0.05)}):
        sim = _sim(paper_robot, actuation="bias", **fields)
        assert np.all(sim.model.dof_frictionloss >= paper_robot.model.dof_frictionloss)
        assert np.all(sim.model.dof_damping >= paper_robot.model.dof_damping)
        assert not np.allclose(_run(sim, COMMANDS)[0], base_true, atol=1e-5)
    pushed = _sim(paper_robot, actuation="bias", push_prob=1.0, push_steps=1, push_force=(0.1, 0.1))
    assert pushed.draw.pushes and pushed.draw.pushes[0][0] == 0
    force = np.array(pushed.draw.pushes[0][2])
    weight = paper_robot.model.body_mass[paper_robot.arm_bodies].sum() * 9.81
    assert np.linalg.norm(force) == pytest.approx(0.1 * weight)
    assert not np.allclose(_run(pushed, COMMANDS)[0], base_true, atol=1e-4)


# ---------------------------------------------------------------------- records
SHORT = Profile("coverage", steps=5)


def test_generate_records_the_perturbation_and_resume_checks_it(paper_robot, tmp_path, capsys):
    plain, perturbed = tmp_path / "plain.h5", tmp_path / "dr.h5"
    generate(plain, 2, seed=1, robot=paper_robot, profile=SHORT)
    generate(perturbed, 2, seed=1, robot=paper_robot, profile=SHORT, perturbation=PRESETS["realistic"])
    with h5py.File(plain) as f:
        assert "perturbation" not in f.attrs
    info = validate(perturbed)
    assert perturbation_from_record(info.header["perturbation"]) == PRESETS["realistic"]
    assert validate(plain).header["perturbation"] == ""
    assert info.fingerprint != validate(plain).fingerprint
    with h5py.File(plain) as a, h5py.File(perturbed) as b:
        assert not np.array_equal(a["episodes/000000/states"][()], b["episodes/000000/states"][()])
    with pytest.raises(InputError, match="perturbation"):
        generate(perturbed, 2, seed=1, robot=paper_robot, profile=SHORT, perturbation=PRESETS["mild"], resume=True)
    capsys.readouterr()
    assert main(["check", str(perturbed)]) == 0 and "perturbed per episode" in capsys.readouterr().out
    assert main(["check", str(plain)]) == 0 and "nominal" in capsys.readouterr().out


# ---------------------------------------------------------------------- the flag
def test_perturb_forms(tmp_path):
    assert parse_perturbation(None) is NONE and parse_perturbation("harsh") == PRESETS["harsh"]
    inline = parse_perturbation("realistic,delay_steps=2,payload_kg=0.1:0.3")
    assert inline.delay_steps == (2, 2) and inline.payload_kg == (0.1, 0.3) and inline.mass_scale == (0.7, 1.3)
    path = tmp_path / "p.yaml"
    path.write_text("base: mild\nq_noise: 0.002\nmass_scale: [0.8, 1.2]\n")
    spec = parse_perturbation(str(path))
    assert spec.q_noise == 0.002 and spec.mass_scale == (0.8, 1.2) and spec.gain_scale == PRESETS["mild"].gain_scale
    (tmp_path / "p.json").write_text(json.dumps(spec.to_dict()))
    assert parse_perturbation(str(tmp_path / "p.json")) == spec


@pytest.mark.parametrize(
    "value, message",
    [
        ("bogus", "unknown perturbation preset 'bogus'"),
        ("realistic,mass=2", "unknown perturbation field 'mass'"),
        ("mass_scale=1.3:0.7", "mass_scale: lower bound 1.3 above upper bound 0.7"),
        ("delay_steps=0.5", "delay_steps: whole control periods"),
        ("q_noise=-1", "q_noise: a number >= 0"),
        ("push_prob=2", "push_prob: a probability"),
        ("missing.yaml", "missing.yaml: not found"),
    ],
)
def test_bad_perturb_is_one_line_naming_the_flag(value, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--policy", "expert", "--episodes", "1", "--perturb", value, "--out", str(out)]) == 2
    text = capsys.readouterr().out.strip()
    assert message in text and "--perturb" in text and "Traceback" not in text and len(text.splitlines()) <= 3
    assert not out.exists()
    (tmp_path / "bad.yaml").write_text("mass_scale: [1, \n")
    assert main(["generate", "--out", str(tmp_path / "x.h5"), "--episodes", "1", "--seed", "0",
                 "--perturb", str(tmp_path / "bad.yaml")]) == 2  # fmt: skip
    assert "not valid YAML" in capsys.readouterr().out and not (tmp_path / "x.h5").exists()


def test_a_checkpoint_copies_the_datas_perturbation_only_when_perturbed():
    from types import SimpleNamespace

    from mpc_clone.callbacks.run_checkpoint import run_metadata

    def meta(header: dict) -> dict:
        trainer = SimpleNamespace(logger=None, is_global_zero=True, datamodule=SimpleNamespace(header=header))
        return run_metadata(trainer)

    record = PRESETS["realistic"].to_json()
    copied = meta({"actuation": "bias", "perturbation": record})["perturbation"]
    assert perturbation_from_record(copied) == PRESETS["realistic"]
    assert "perturbation" not in meta({"actuation": "bias", "perturbation": ""})


class _HoldPolicy:
    """A policy that always asks for zero acceleration (the plant's own sag shows the draw)."""

    observation = "joint_error"
    window = 1
    name = "hold"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), 3))


def _hold(robot):
    return _HoldPolicy()


def test_a_policy_runs_on_the_same_draws_as_the_expert_whatever_the_batching(paper_robot):
    payload = PerturbationSpec(name="p", payload_rel=(0, 1))
    cfg = EvalConfig(episodes=3, steps=10, seed=5, workers=1, protocol="random-start", perturbation=payload)
    a = evaluate(paper_robot, _hold, cfg, latency_decisions=0)
    b = evaluate(paper_robot, _hold, replace(cfg, batch_per_worker=1), latency_decisions=0)
    nominal = evaluate(paper_robot, _hold, replace(cfg, perturbation=NONE), latency_decisions=0)
    assert [e.errors for e in a.episodes] == [e.errors for e in b.episodes]
    assert all(x.errors != y.errors for x, y in zip(a.episodes, nominal.episodes, strict=True))
    # the plant of episode i is the draw of (seed, EVAL_STREAM, i), whoever drives it
    sims = [make_plant(cfg.expert, paper_robot, cfg.perturbation, 5, i, EVAL_STREAM) for i in range(3)]
    assert [s.draw.payload_kg for s in sims] == [cfg.perturbation.draw(paper_robot, 5, i, EVAL_STREAM).payload_kg
                                                 for i in range(3)]  # fmt: skip


@pytest.mark.parametrize("arm", ["servo6dof/arm.xml", "arm7dof_table.xml"])
def test_a_neutral_draw_is_the_plain_simulation_on_affine_servos_and_held_fingers(arm):
    from mpc_clone.core.robot import Robot, asset_path

    robot = Robot(asset_path(arm))
    plain = ExpertSpec().make_sim(robot)
    neutral = PerturbedSim(ExpertSpec().make_sim(robot), PerturbationSpec(name="t").draw(robot, 0, 0, EVAL_STREAM))
    plain.reset(robot.home)
    neutral.reset(robot.home)
    rng = np.random.default_rng(1)
    for _ in range(8):
        u = rng.normal(0.0, 1.0, robot.n)
        a, b = plain.step(u), neutral.step(u)
        np.testing.assert_array_equal(plain.data.qpos, neutral.data.qpos)
        np.testing.assert_allclose(a.torque, b.torque, rtol=0, atol=1e-12)  # applied = asked, to rounding
