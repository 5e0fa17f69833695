"""The command line's layout: one module per sub-command, settings from dataclasses, one fit builder."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import yaml

from mpc_clone.workflows.cli import COMMANDS, build_parser, main
from mpc_clone.workflows.settings_parser import normalise, parse_settings, settings_parser


def test_every_command_is_a_module_named_after_it():
    from importlib import import_module

    for c in COMMANDS:
        module = import_module(f"mpc_clone.workflows.{c.module}")
        if c.kind == "argparse":
            assert callable(module.add_arguments) and callable(module.run), c.name
            assert c.module.split(".")[-1] == c.name.replace("-", "_")  # export-data: export_data.py
        elif c.kind == "settings":
            assert callable(module.main), c.name
    for name in ("expert", "generate", "latency", "train"):
        import_module(f"mpc_clone.workflows.benchmark.{name}")


def test_the_parser_imports_only_the_chosen_command():
    code = (
        "import sys; from mpc_clone.workflows.cli import build_parser\n"
        "build_parser(['generate']).parse_args(['generate', '--out', 'x.h5', '--episodes', '1', '--seed', '0'])\n"
        "build_parser(['--help'])\n"
        "heavy = [m for m in ('torch', 'lightning', 'mlflow', 'ray', 'onnxruntime') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"


def test_the_study_circle_through_the_cli_is_gone():
    """cli -> study/run -> tune_runner -> cli: the console lives in its own module now."""
    import ast
    from pathlib import Path

    import mpc_clone.workflows.study.tune_runner as tune_runner

    tree = ast.parse(Path(tune_runner.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "mpc_clone.workflows.cli" not in imported and "mpc_clone.workflows.console" in imported


@pytest.mark.parametrize("command", ["study", "dagger", "demo"])
def test_print_config_round_trips_through_the_settings_file(command, tmp_path, capsys):
    flag = "--settings" if command == "dagger" else "--config"
    argv = {
        "study": ["--parts", "architectures,loss", "--quick", "--budget.scale-sizes", "100,0", "--max-concurrent", "2"],
        "dagger": ["--checkpoint", "c.ckpt", "--data", "a.h5", "b.h5", "--config", "fit.yaml", "--betas", "0.5,0",
                   "--warm-start", "--max-epochs", "3"],
        "demo": ["--dart-noise", "0.5", "--joints", "joint1,joint2", "--non-arm", "free"],
    }[command]  # fmt: skip
    assert main([command, *argv, "--print_config"]) == 0
    printed = capsys.readouterr().out
    (tmp_path / "s.yaml").write_text(printed)
    assert main([command, flag, str(tmp_path / "s.yaml"), "--print_config"]) == 0
    assert capsys.readouterr().out == printed
    cfg = yaml.safe_load(printed)
    expected = {
        "study": {"parts": ["architectures", "loss"], "quick": True, "max_concurrent": 2},
        "dagger": {"data": ["a.h5", "b.h5"], "betas": [0.5, 0.0], "warm_start": True, "max_epochs": 3},
        "demo": {"dart_noise": 0.5, "joints": ["joint1", "joint2"], "non_arm": "free"},
    }[command]
    assert {k: cfg[k] for k in expected} == expected
    if command == "study":
        assert cfg["budget"]["scale_sizes"] == [100, 0] and "budget_json" not in cfg


def test_documented_spellings_reach_the_settings():
    from mpc_clone.workflows.dagger import PYTHON_ONLY, DaggerSettings

    parser = settings_parser(DaggerSettings, "dagger", "", "--settings", skip=PYTHON_ONLY)
    argv = ["--checkpoint", "c", "--data", "a.h5", "b.h5", "--config", "f.yaml", "--betas=0.5,0.25,0"]
    argv += ["--select-tolerance", "0.005", "--warm-start", "--protocols", "paper"]
    s = parse_settings(parser, DaggerSettings, argv, skip=PYTHON_ONLY)
    assert s.data == ["a.h5", "b.h5"] and s.betas == [0.5, 0.25, 0.0] and s.warm_start is True
    assert s.select_tolerance == 0.005 and s.protocols == ["paper"] and s.extra_args == []
    assert normalise(DaggerSettings, ["--warm-start", "false"]) == ["--warm_start", "false"]
    assert normalise(DaggerSettings, ["--data", "[x.h5, y.h5]"]) == ["--data", "[x.h5, y.h5]"]
    assert normalise(DaggerSettings, ["--betas", "0.5", "--seed", "1"]) == ["--betas", json.dumps([0.5]), "--seed", "1"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["study", "--runs", "x"], "--runs: invalid value 'x' (expected int)"),
        (["study", "--budget.epochs", "0"], "--budget.epochs must be >= 1, got 0"),
        (["study", "--budget-json", "{}"], "unrecognized arguments: --budget-json"),
        (["study", "--config", "missing.yaml"], "--config: file not found"),
        (["dagger", "--data", "a.h5"], "--checkpoint, --config are required"),
        (["dagger", "--checkpoint", "c", "--data", "a", "--config", "f", "--betas", "x"], "--betas takes float values"),
        (["demo", "--dart-noise", "x"], "--dart-noise: invalid value 'x' (expected float)"),
        (["demo", "--observation", "nonsense"], "--observation must be one of"),
        (["generate", "--out", "x.h5"], "the following arguments are required: --episodes, --seed"),
        (["evaluate", "--policy", "expert", "--episodes", "x"], "argument --episodes: invalid int value: 'x'"),
        (["nonsense"], "argument COMMAND: invalid choice: 'nonsense'"),
    ],
)
def test_mistakes_in_the_arguments_are_one_line_naming_the_flag(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    out = capsys.readouterr().out
    assert message in out and len(out.strip().splitlines()) == 1, out
    assert list(tmp_path.iterdir()) == []


def test_the_fit_builder_names_each_option_once():
    from mpc_clone.workflows.fit_command import fit_command

    args = fit_command(
        ["a.yaml", "b.yaml"], ["x.h5", "y.h5"], observation="joint_error", max_epochs=3, eval_episodes=0,
        every_n_epochs=0, tags={"round": 1}, warm_start="w.ckpt", quiet=True, extra=["--trainer.fast_dev_run", "1"],
    )  # fmt: skip
    assert args[:5] == ["fit", "--config", "a.yaml", "--config", "b.yaml"]
    pairs = dict(zip(args[5::2], args[6::2], strict=False))
    assert pairs["--data.path"] == '["x.h5", "y.h5"]' and pairs["--data.observation"] == "joint_error"
    assert pairs["--trainer.callbacks.episodes"] == "1"  # the final evaluation needs an episode
    assert pairs["--trainer.callbacks.every_n_epochs"] == "null"  # 0: no periodic evaluation
    assert json.loads(pairs["--trainer.logger.init_args.tags"]) == {"round": "1"}
    assert "--trainer.callbacks+=mpc_clone.callbacks.WarmStart" in args
    assert "--trainer.callbacks.checkpoint=w.ckpt" in args
    assert args[-2:] == ["--trainer.fast_dev_run", "1"] and "--seed_everything" not in args


def test_help_lists_every_command():
    text = build_parser().format_help()
    for c in COMMANDS:
        assert c.name in text
