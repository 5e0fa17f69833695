"""The robustness sweep (core/robustness.py, workflows/robustness*.py): the level table builds valid
specs around the presets, a sweep runs the expert and a policy on the same episodes and draws of
each cell through the one evaluator, its JSON, figure and MLflow run hold every cell, and bad input
is one line and exit 2 before any episode, leaving nothing behind."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import partial

import mlflow
import pytest

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, evaluate, expert_factory
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.perturbation import PRESETS, RANGE_FIELDS, PerturbationSpec, parse_perturbation
from mpc_clone.core.robustness import (
    AXES,
    DEFAULT_AXES,
    SweepController,
    build_cells,
    cell_result,
    parse_levels,
    run_sweep,
    wilson_interval,
)
from mpc_clone.lightning_modules.checkpoint_io import policy_fingerprint
from mpc_clone.workflows.cli import main

TINY = ["--episodes", "3", "--steps", "12", "--workers", "1"]


# ---------------------------------------------------------------------- the level table
def test_every_level_is_none_with_one_axis_set_and_reruns_with_perturb():
    cells = build_cells()
    axis_cells = [c for c in cells if c.axis != "preset"]
    assert {c.axis for c in axis_cells} == set(DEFAULT_AXES)
    assert [c.name for c in cells if c.axis == "preset"] == ["none", "mild", "realistic", "harsh"]
    assert cells[0].name == "none" and cells[0].x == 0.0
    for c in axis_cells:
        a = AXES[c.axis]
        changed = {k for k, v in c.spec.to_dict().items() if k != "name" and v != PRESETS["none"].to_dict()[k]}
        assert changed == {a.field, *a.companions}, c.name
        # the cell's name is the inline --perturb form of the same plant (only the spec's name differs)
        assert replace(parse_perturbation(",".join([c.name, *_inline(a.companions)])), name=c.name) == c.spec
        assert c.x > 0
    # levels rise along each axis
    for axis in DEFAULT_AXES:
        xs = [c.x for c in axis_cells if c.axis == axis]
        assert xs == sorted(xs) and len(set(xs)) == len(xs) >= 2


def _inline(fields: dict) -> list[str]:
    return [f"{k}={v[0]}:{v[1]}" if isinstance(v, tuple) else f"{k}={v}" for k, v in fields.items()]


def test_the_realistic_presets_value_of_each_axis_is_a_level_of_its_table():
    realistic = PRESETS["realistic"]
    for axis in DEFAULT_AXES:
        a = AXES[axis]
        value = getattr(realistic, a.field)
        if value in ((0.0, 0.0), (1.0, 1.0), (0, 0), 0.0):  # an axis the preset leaves alone
            continue
        levels = [getattr(c.spec, a.field) for c in build_cells(axis, (), "")]
        assert value in levels, axis
    # the magnitudes the figure plots: +-30 % mass, 20 % payload, 1 mrad
    named = {c.name: c.x for c in build_cells()}
    assert named["mass_scale=0.7:1.3"] == 30 and named["payload_rel=0.2"] == 20 and named["q_noise=0.001"] == 1


def test_user_axes_levels_and_presets():
    cells = build_cells("payload_rel,delay_steps", ["payload_rel=0.1,0.3"], "realistic")
    assert [c.name for c in cells] == ["payload_rel=0.1", "payload_rel=0.3", "delay_steps=1", "delay_steps=2",
                                       "realistic"]  # fmt: skip
    assert cells[1].spec.payload_rel == (0.3, 0.3) and cells[-1].spec == PRESETS["realistic"]
    # one flag may hold several axes; a range level; an axis outside the default list joins the sweep
    got = parse_levels(["payload_rel=0.1,delay_steps=1,3", "mass_scale=0.8:1.2"])
    assert got == {"payload_rel": [(0.1, 0.1)], "delay_steps": [(1.0, 1.0), (3.0, 3.0)], "mass_scale": [(0.8, 1.2)]}
    extra = build_cells(None, ["payload_kg=0.15"], "")
    assert extra[-1].name == "payload_kg=0.15" and extra[-1].spec.payload_kg == (0.15, 0.15)
    assert {c.axis for c in build_cells("", (), None)} == {"preset"}
    assert all(f in RANGE_FIELDS for f in ("payload_rel", "delay_steps"))


@pytest.mark.parametrize(
    "axes, levels, presets, message",
    [
        ("payload,delay_steps", [], None, "--axes: unknown axis 'payload'"),
        (None, ["payload_rel"], None, "--levels 'payload_rel': give AXIS=V1,V2"),
        (None, ["payload_rel=a"], None, "'a' is not a level of payload_rel"),
        (None, ["payload_rel=0.1,,0.2"], None, "an empty level of payload_rel"),
        (None, ["q_noise=0.001:0.002"], None, "q_noise takes one number per level"),
        (None, ["payload_rel=-0.1"], None, "--levels payload_rel=-0.1: perturbation field payload_rel: must be >= 0"),
        (None, ["delay_steps=1.5"], None, "delay_steps: whole control periods"),
        (None, ["bogus=1"], None, "unknown axis 'bogus'"),
        ("delay_steps", ["payload_rel=0.1"], None, "--levels: axis payload_rel is not one of --axes"),
        (None, ["payload_rel=0.1,0.1"], None, "payload_rel=0.1 is given twice"),
        (None, [], "realistic,extreme", "--presets: unknown preset 'extreme'"),
        ("", [], "", "leave no plant to sweep"),
    ],
)
def test_bad_cells_are_one_input_error(axes, levels, presets, message):
    with pytest.raises(InputError) as info:
        build_cells(axes, levels, presets)
    assert message in str(info.value)


def test_wilson_interval_is_two_sided_inside_the_unit_interval():
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.7225, abs=1e-4)  # the 95 % Wilson interval of 10/10
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(1 - lo)
    assert wilson_interval(0, 4) == (0.0, pytest.approx(0.4899, abs=1e-4))
    for n in (1, 3, 10, 1000):  # exactly the rate at 0 and n successes, never beyond it
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


# ---------------------------------------------------------------------- a sweep
class _HoldPolicy:
    """A policy that asks for zero acceleration: its error shows the plant it runs on."""

    observation = "joint_error"
    window = 1
    name = "hold"

    def __call__(self, obs):
        import numpy as np

        return np.zeros((len(obs), 3))


def _hold(robot):
    return _HoldPolicy()


def test_the_sweep_is_the_evaluator_on_each_cells_plant(paper_robot, tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path / "cache"))
    cells = build_cells("payload_rel,delay_steps", ["payload_rel=0.3", "delay_steps=2"], "none")
    spec = ExpertSpec()
    cfg = EvalConfig(episodes=3, steps=15, seed=4, workers=1, protocol="random-start")
    sweep = [SweepController("expert", None, spec), SweepController("hold", _hold, spec)]
    rows = run_sweep(paper_robot, sweep, cells, cfg)
    assert [r["name"] for r in rows] == ["none", "payload_rel=0.3", "delay_steps=2"]
    for row, cell in zip(rows, cells, strict=True):
        ccfg = replace(cfg, perturbation=cell.spec)
        for name, factory in (("expert", expert_factory(spec)), ("hold", _hold)):
            direct = cell_result(json.loads(evaluate(paper_robot, factory, ccfg, name, 0).to_json()))
            assert row["results"][name]["final_error_m"] == direct["final_error_m"], (cell.name, name)
            assert row["results"][name]["success_rate"] == direct["success_rate"]
    # the plants differ between cells: the zero-acceleration policy sags further under a payload
    hold = {r["name"]: r["results"]["hold"]["final_error_m"] for r in rows}
    assert hold["payload_rel=0.3"] != hold["none"]


@pytest.fixture(scope="module")
def policy(fitted_checkpoint):
    return fitted_checkpoint("mlp_small", "joint_error").last


def test_the_command_writes_both_controllers_per_cell_the_figure_and_a_run(policy, paper_robot, tmp_path, capsys):
    out, fig, uri = tmp_path / "sweep.json", tmp_path / "sweep.png", f"sqlite:///{tmp_path}/mlflow.db"
    argv = ["robustness", policy, *TINY, "--axes", "payload_rel", "--levels", "payload_rel=0.2",
            "--presets", "none,realistic", "--seed", "3", "--out", str(out), "--figure", str(fig),
            "--tracking-uri", uri]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "payload_rel=0.2" in text and "realistic" in text and "logged to MLflow run" in text
    sweep = json.loads(out.read_text())
    names = [c["name"] for c in sweep["settings"]["controllers"]]
    assert names[0] == "expert" and len(names) == 2 and sweep["settings"]["controllers"][1]["observation"]
    record = sweep["settings"]["controllers"][1]
    assert record["fingerprint"] == policy_fingerprint(policy)  # robustness-merge compares it
    assert [c["name"] for c in sweep["cells"]] == ["none", "payload_rel=0.2", "realistic"]
    spec = ExpertSpec()
    cfg = EvalConfig(episodes=3, steps=12, seed=3, workers=1)
    for cell in sweep["cells"]:
        assert set(cell["results"]) == set(names)
        assert cell["perturbation"]["name"] == cell["name"]
        # the expert's cell is the expert evaluated on that cell's plant
        plant = replace(cfg, perturbation=PerturbationSpec.from_dict(cell["perturbation"]))
        direct = json.loads(evaluate(paper_robot, expert_factory(spec), plant, "expert", 0).to_json())
        got = cell["results"]["expert"]
        assert got["final_error_m"] == [e["final_error"] for e in direct["per_episode"]]
        assert got["success_rate"] == direct["success_rate"] and got["episodes"] == 3
        assert got["chatter"] == direct["chatter"]
        lo, hi = got["success_wilson95"]["0.01"]
        assert 0 <= lo <= got["success_rate"]["0.01"] <= hi <= 1
    # the policy's cells are its own evaluation, not the expert's
    assert sweep["cells"][0]["results"][names[1]]["final_error_m"] != sweep["cells"][0]["results"]["expert"][
        "final_error_m"
    ]
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("robustness").experiment_id])
    assert run.data.tags["kind"] == "robustness" and run.data.params["episodes"] == "3"
    key = "payload_rel_0.2/expert/success_0.01"
    assert run.data.metrics[key] == sweep["cells"][1]["results"]["expert"]["success_rate"]["0.01"]
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "robustness")}
    assert artifacts == {"robustness/sweep.json", "robustness/sweep.png"}


def test_a_checkpoints_fingerprint_is_its_weights_and_settings_not_its_run(policy, tmp_path):
    """A refit of one recipe on one dataset differs from the first only in its MLflow run and callback
    state: the same fingerprint; another weight is another policy."""
    import torch

    ckpt = torch.load(policy, map_location="cpu", weights_only=False)
    ckpt["mpc_clone"]["mlflow_run_id"], ckpt["callbacks"] = "another-run", {}
    torch.save(ckpt, tmp_path / "relogged.ckpt")
    assert (tmp_path / "relogged.ckpt").read_bytes() != open(policy, "rb").read()
    assert policy_fingerprint(tmp_path / "relogged.ckpt") == policy_fingerprint(policy)
    ckpt["state_dict"]["extra"], ckpt["state_dict"]["half"] = None, torch.ones(2, dtype=torch.bfloat16)
    torch.save(ckpt, tmp_path / "odd.ckpt")  # entries that are no float32 tensor are hashed too
    assert policy_fingerprint(tmp_path / "odd.ckpt") != policy_fingerprint(policy)
    for change in ("weights", "settings"):
        changed = torch.load(policy, map_location="cpu", weights_only=False)
        if change == "weights":
            key = next(iter(changed["state_dict"]))
            changed["state_dict"][key] = changed["state_dict"][key] + 1e-6
        else:
            changed["mpc_clone"]["observation"] = "joint_error_observer"
        torch.save(changed, tmp_path / f"{change}.ckpt")
        assert policy_fingerprint(tmp_path / f"{change}.ckpt") != policy_fingerprint(policy), change


def test_the_expert_alone_and_a_policy_alone(policy, tmp_path, capsys):
    out = tmp_path / "alone.json"
    assert main(["robustness", policy, "--no-expert", *TINY, "--axes", "", "--presets", "none",
                 "--out", str(out)]) == 0  # fmt: skip
    sweep = json.loads(out.read_text())
    assert [c["name"] for c in sweep["settings"]["controllers"]] != ["expert"]
    assert len(sweep["settings"]["controllers"]) == 1 and len(sweep["cells"]) == 1
    # the same policy twice gets two names
    out2 = tmp_path / "twice.json"
    assert main(["robustness", policy, policy, *TINY, "--axes", "", "--presets", "none", "--out", str(out2)]) == 0
    names = [c["name"] for c in json.loads(out2.read_text())["settings"]["controllers"]]
    assert len(set(names)) == 3 and names[2] == f"{names[1]}#2"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--axes", "payload"], "--axes: unknown axis 'payload'"),
        (["--levels", "payload_rel=0.1:x"], "is not a level of payload_rel"),
        (["--presets", "gentle"], "--presets: unknown preset 'gentle'"),
        (["missing.ckpt"], "not found: missing.ckpt"),
        (["--no-expert"], "nothing to sweep"),
        (["expert"], "the expert is swept by default"),
        (["--no-expert", "x.ckpt", "--expert", "nmpc"], "--no-expert leaves the expert out"),
        (["--episodes", "0"], "episodes must be >= 1"),
        (["--seed", "-1"], "--seed must be >= 0"),
        (["--figure", "f.jpg"], "--figure f.jpg: a .png file"),
        (["--tracking-uri", "mlruns"], "--tracking-uri mlruns: an MLflow store URI"),
        (["--expert-option", "offset_free=maybe"], "offset_free"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_written(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "sweep.json"
    assert main(["robustness", *TINY, *argv, "--out", str(out)]) == 2
    text = capsys.readouterr().out.strip()
    assert message in text and "Traceback" not in text and len(text.splitlines()) <= 3, text
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == []


def test_an_existing_out_is_refused_before_any_episode(tmp_path, capsys):
    out = tmp_path / "sweep.json"
    out.write_text("{}")
    assert main(["robustness", *TINY, "--out", str(out)]) == 2
    assert "pass --overwrite" in capsys.readouterr().out and out.read_text() == "{}"


def test_a_policy_of_another_plant_is_refused(policy, tmp_path, capsys):
    argv = ["robustness", policy, *TINY, "--expert-option", "control_period=0.02", "--out", str(tmp_path / "s.json")]
    assert main(argv) == 2
    text = capsys.readouterr().out
    assert "runs on another plant than the expert (control_period" in text and not (tmp_path / "s.json").exists()


def test_the_factory_of_a_policy_is_picklable_for_workers(policy, paper_robot):
    """Workers > 1 build their own policy: the sweep hands the evaluator the evaluate command's factory."""
    from mpc_clone.core.parallel import check_picklable
    from mpc_clone.workflows.evaluate import resolve_controller

    _robot, factory, _name, _spec = resolve_controller(policy, None, "ee_site", None)
    check_picklable(factory, "workers=2")
    assert isinstance(factory, partial)


def test_ctrl_c_ends_the_sweep_with_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import mpc_clone.core.robustness as robustness

    real, seen = robustness.evaluate_expert_cached, []

    def once_then_interrupted(robot, cfg, **kwargs):  # the second cell's evaluation is interrupted
        if seen:
            raise KeyboardInterrupt
        seen.append(cfg.perturbation.name)
        return real(robot, cfg, **kwargs)

    monkeypatch.setattr(robustness, "evaluate_expert_cached", once_then_interrupted)
    out, fig = tmp_path / "s.json", tmp_path / "s.png"
    argv = ["robustness", *TINY, "--axes", "delay_steps", "--presets", "", "--out", str(out), "--figure", str(fig)]
    assert main(argv) == 130
    text = " ".join(capsys.readouterr().out.split())
    assert seen == ["delay_steps=1"]
    assert "interrupted: robustness stopped after 3 of 6 episodes; nothing written" in text
    assert not out.exists() and not fig.exists()


def test_chatter_is_kept_per_cell_tabled_and_logged(paper_robot, capsys):
    """A cell keeps its evaluation's chatter; the table shows its p95 and the run logs it (a result
    cached before chatter was measured shows a dash and logs none)."""
    from rich.console import Console

    from mpc_clone.core.robustness import cell_result
    from mpc_clone.workflows.robustness_report import metrics, render_table

    cfg = EvalConfig(episodes=2, steps=40, seed=3, workers=1)
    summary = json.loads(evaluate(paper_robot, expert_factory(ExpertSpec()), cfg, "expert", 0).to_json())
    assert summary["chatter"]["episodes"] == 2
    kept = cell_result(summary)
    old = cell_result({k: v for k, v in summary.items() if k != "chatter"})
    assert kept["chatter"] == summary["chatter"] and old["chatter"] is None
    old["controller"] = "cached"
    payload = {"settings": {"episodes": 2, "steps": 40, "protocol": "paper", "seed": 3,
                            "controllers": [{"name": "expert"}, {"name": "cached"}]},
               "cells": [{"name": "none", "results": {"expert": kept, "cached": old}}]}  # fmt: skip
    render_table(Console(width=250, force_terminal=False), payload)
    row = next(line for line in capsys.readouterr().out.splitlines() if line.strip("│ ").startswith("none"))
    assert f"{summary['chatter']['p95']:.3f}" in row and "—" in row
    logged = metrics(payload)
    assert logged["none/expert/chatter_p95"] == summary["chatter"]["p95"] and "none/cached/chatter_p95" not in logged
