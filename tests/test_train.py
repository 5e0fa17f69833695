"""LightningCLI end to end: fit on a tiny HDF5, MLflow read back, test into the same run, composed
configs, links from the data into the injected net, checkpoints that load outside the CLI."""

import contextlib
import io
import os
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import mlflow
import pytest
import torch
import yaml
from lightning.pytorch.callbacks import RichProgressBar

from mpc_clone.lightning_modules.checkpoint_io import load_module
from mpc_clone.workflows.cli import main
from mpc_clone.workflows.train import cli_main, config_path

CONFIG_DIR = Path(__file__).parent.parent / "configs"
BASE = CONFIG_DIR / "base.yaml"
CONFIGS = sorted(p for p in CONFIG_DIR.glob("*.yaml") if p != BASE)  # the variants


def _uri(tmp_path):
    return f"sqlite:///{tmp_path}/mlruns/mlflow.db"


def _fit_args(config, data, tmp_path, *extra):
    return [
        "fit",
        "--config", str(config),
        "--data.path", str(data),
        "--trainer.max_epochs", "1",
        "--trainer.limit_train_batches", "2",
        "--trainer.limit_val_batches", "1",
        "--trainer.logger.init_args.tracking_uri", _uri(tmp_path),
        "--checkpoint.root", str(tmp_path / "checkpoints"),
        # a small closed-loop evaluation: what it logs is tested in test_closed_loop_callback.py
        "--trainer.callbacks.episodes", "4", "--trainer.callbacks.workers", "1",
        "--trainer.callbacks.latency_decisions", "50",
        *extra,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def fitted(tiny_dataset, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit")
    cli_main(_fit_args(CONFIG_DIR / "mlp_deep.yaml", tiny_dataset, tmp))
    client = mlflow.MlflowClient(_uri(tmp))
    exp = client.get_experiment_by_name("paper-architectures")
    (run,) = client.search_runs([exp.experiment_id])
    return tmp, client, run


def test_fit_leaves_a_complete_mlflow_run(fitted):
    tmp, client, run = fitted
    assert run.info.status == "FINISHED" and run.info.run_name == "mlp_deep"
    assert "val/mse" in run.data.metrics and "val/direction_accuracy" in run.data.metrics
    assert "train/loss" in run.data.metrics
    params = run.data.params
    assert params["config/model.init_args.net.init_args.hidden_dims"] == "[256, 128, 64, 32]"
    assert params["config/model.init_args.optimizer.class_path"] == "torch.optim.AdamW"
    assert params["config/trainer.callbacks.0.class_path"] == "mpc_clone.callbacks.ClosedLoopEvalCallback"
    assert params["config/data.view"] == "flat"
    tags = run.data.tags
    assert tags["model"] == "MLP" and tags["view"] == "flat" and tags["loss"] == "mse"
    assert tags["observation"] == "joint_error" and tags["goal_anchor"] == "True"  # the default, decided from the data
    assert len(tags["dataset"]) == 16
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert "config.yaml" in artifacts
    ckpts = [p for p in artifacts if p not in ("config.yaml",)]
    logged = [f.path for d in ckpts for f in client.list_artifacts(run.info.run_id, d)]
    assert any(p.endswith("last.ckpt") for p in logged) and any("best" in p for p in logged)
    local = list((tmp / "checkpoints" / run.info.run_id).glob("*.ckpt"))
    assert {p.name for p in local} >= {"last.ckpt"}
    config = yaml.safe_load(
        client.download_artifacts(run.info.run_id, "config.yaml", str(tmp)) and (tmp / "config.yaml").read_text()
    )
    assert config["model"]["class_path"] == "mpc_clone.lightning_modules.BCPolicy"
    assert config["model"]["init_args"]["net"]["class_path"] == "mpc_clone.lightning_modules.MLP"


def test_test_writes_into_the_fit_run(fitted, tiny_dataset):
    tmp, client, run = fitted
    ckpt = next((tmp / "checkpoints" / run.info.run_id).glob("best*.ckpt"))
    args = ["test", "--config", str(CONFIG_DIR / "mlp_deep.yaml"), "--data.path", str(tiny_dataset)]
    args += ["--ckpt_path", str(ckpt)]
    assert main(args) == 0
    again = client.get_run(run.info.run_id)
    assert "test/mse" in again.data.metrics and "test/rmse" in again.data.metrics
    runs = client.search_runs([run.info.experiment_id])
    assert len(runs) == 1  # no new run
    assert "config_test.yaml" in {a.path for a in client.list_artifacts(run.info.run_id)}


def test_checkpoint_carries_what_the_policy_expects(fitted):
    tmp, _, run = fitted
    ckpt = torch.load(next((tmp / "checkpoints" / run.info.run_id).glob("last.ckpt")), weights_only=False)
    meta = ckpt["mpc_clone"]
    assert meta["mlflow_run_id"] == run.info.run_id
    assert meta["mlflow_tracking_uri"] == _uri(tmp) and meta["mlflow_experiment"] == "paper-architectures"
    assert meta["observation"] == "joint_error" and meta["view"] == "flat" and meta["window"] == 1
    assert meta["actuation"] == "computed_torque" and len(meta["robot_sha256"]) == 64
    assert meta["net_class"] == "mpc_clone.lightning_modules.components.mlp.MLP"
    # the linked sizes reached the injected net, and the checkpoint rebuilds it outside the CLI
    net = ckpt["hyper_parameters"]["net"]["init_args"]
    assert (net["input_dim"], net["output_dim"], net["hidden_dims"]) == (9, 3, [256, 128, 64, 32])
    module = load_module(tmp / "checkpoints" / run.info.run_id / "last.ckpt")
    assert (module.input_dim, module.output_dim, module.window, module.view) == (9, 3, 1, "flat")
    assert module.hparams.observation == "joint_error" and module.arch == "MLP"
    # the default goal anchor (None) was decided from the data (the linear expert rests at 0) and recorded
    assert ckpt["hyper_parameters"]["goal_anchor"] is True and module.goal_anchor
    torch.testing.assert_close(module.state_dict()["obs_norm.std"], ckpt["state_dict"]["obs_norm.std"])
    # Lightning's own loader works too for a CLI checkpoint (its _instantiator record)
    from mpc_clone.lightning_modules import BCPolicy

    again = BCPolicy.load_from_checkpoint(tmp / "checkpoints" / run.info.run_id / "last.ckpt")
    obs = torch.randn(4, 9) * 0.3
    torch.testing.assert_close(again.eval()(obs), module.eval()(obs))


def test_missing_checkpoint_is_one_clear_error(tiny_dataset, capsys):
    args = ["test", "--config", str(CONFIG_DIR / "mlp_deep.yaml"), "--data.path", str(tiny_dataset)]
    assert main(args + ["--ckpt_path", "/no/such.ckpt"]) == 2
    assert "checkpoint not found: /no/such.ckpt" in capsys.readouterr().out


def test_paper_configs_exist_and_ship_in_the_package():
    names = {p.stem for p in CONFIGS}
    expected = {f"{w}mlp_{k}" for w in ("", "win5_") for k in ("small", "medium", "deep", "deep_scaled")}
    expected |= {f"gru_{k}" for k in ("shallow", "medium", "deep", "wide")}
    assert expected <= names
    packaged = files("mpc_clone.configs")
    for path in [BASE, *CONFIGS]:
        assert (packaged / path.name).read_text() == path.read_text(), path.name
    assert Path(config_path("mlp_deep")).read_text() == (CONFIG_DIR / "mlp_deep.yaml").read_text()


@pytest.fixture(scope="module")
def printed():
    """``printed(*args) -> str``: what ``fit ARGS --print_config`` prints, computed once per module
    for each ``args`` (a LightningCLI parser costs about a second to build)."""
    done: dict[tuple[str, ...], str] = {}

    def print_config(*args: str) -> str:
        if args not in done:
            out = io.StringIO()
            with pytest.raises(SystemExit) as exit_, contextlib.redirect_stdout(out):
                cli_main(["fit", *args, "--print_config"])
            assert exit_.value.code == 0
            done[args] = out.getvalue()
        return done[args]

    return print_config


def _flat(tree, prefix: str = "") -> dict[str, object]:
    """``{"a.b.0.c": leaf}`` of a parsed YAML document (lists by index)."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else None
    if items is None:
        return {prefix: tree}
    out: dict[str, object] = {}
    for key, value in items:
        out |= _flat(value, f"{prefix}.{key}" if prefix else str(key))
    return out


TABLE_III = {  # name: (net class, sizes, data view, batch size)
    "mlp_small": ("MLP", {"hidden_dims": [64, 32]}, "flat", 64),
    "mlp_medium": ("MLP", {"hidden_dims": [128, 64]}, "flat", 64),
    "mlp_deep": ("MLP", {"hidden_dims": [256, 128, 64, 32]}, "flat", 64),
    "mlp_deep_scaled": ("MLP", {"hidden_dims": [512, 256, 128, 64]}, "flat", 64),
    "gru_shallow": ("GRUNet", {"hidden": 64, "layers": 1}, "sequence", 16),
    "gru_medium": ("GRUNet", {"hidden": 128, "layers": 2}, "sequence", 16),
    "gru_deep": ("GRUNet", {"hidden": 128, "layers": 4}, "sequence", 16),
    "gru_wide": ("GRUNet", {"hidden": 256, "layers": 2}, "sequence", 16),
}
TABLE_III |= {f"win5_{k}": (n, s, "window", 64) for k, (n, s, _, _) in list(TABLE_III.items()) if n == "MLP"}


@pytest.mark.parametrize("name", sorted(TABLE_III))
def test_a_variant_alone_is_the_base_plus_the_variant(name, tiny_dataset, printed):
    data = ("--data.path", str(tiny_dataset))
    alone = yaml.safe_load(printed("--config", str(CONFIG_DIR / f"{name}.yaml"), *data))
    both = yaml.safe_load(printed("--config", str(BASE), "--config", str(CONFIG_DIR / f"{name}.yaml"), *data))
    assert both == alone
    net_class, sizes, view, batch_size = TABLE_III[name]
    net = alone["model"]["init_args"]["net"]
    assert net["class_path"] == f"mpc_clone.lightning_modules.{net_class}"
    assert {k: net["init_args"][k] for k in sizes} == sizes
    assert (alone["data"]["view"], alone["data"]["batch_size"]) == (view, batch_size)
    assert alone["data"]["window"] == 5 and alone["trainer"]["logger"]["init_args"]["run_name"] == name
    # what the base holds, every variant has, unless the variant file sets it: one edit of
    # configs/base.yaml changes them all
    variant = _flat(yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text()))
    printed_flat = _flat(alone)
    inherited = {k: v for k, v in _flat(yaml.safe_load(BASE.read_text())).items() if k not in variant}
    inherited.pop("data.path")  # given on the command line
    assert len(inherited) >= 20
    assert {k: printed_flat.get(k, "<missing>") for k in inherited} == inherited
    assert len(alone["trainer"]["callbacks"]) == len(yaml.safe_load(BASE.read_text())["trainer"]["callbacks"])


def test_the_base_config_holds_the_measured_recipe():
    """The recipe measured best in closed loop (README "Fidelity"), once: joint-error input, no
    noise, cosine decay, closed-loop selection on the validation seed, the final evaluation."""
    base = yaml.safe_load(BASE.read_text())
    (callback,) = base["trainer"]["callbacks"]
    assert callback["class_path"] == "mpc_clone.callbacks.ClosedLoopEvalCallback"
    expected = {"episodes": 200, "steps": 150, "seed": 0, "protocol": "paper", "every_n_epochs": 5}
    expected |= {"periodic_episodes": 50, "workers": 2, "validation_seed": 1000}
    assert callback["init_args"] == expected
    assert base["trainer"]["logger"]["class_path"] == "mpc_clone.callbacks.MpcMLFlowLogger"
    assert base["trainer"]["logger"]["init_args"]["experiment_name"] == "paper-architectures"
    model = base["model"]["init_args"]
    assert model["optimizer"] == {"class_path": "torch.optim.AdamW", "init_args": {"lr": 0.001, "weight_decay": 0.01}}
    assert (model["loss"], base["trainer"]["max_epochs"]) == ("mse", 15)
    assert model["lr_scheduler"]["class_path"] == "mpc_clone.lightning_modules.CosineToEnd"
    data = base["data"]
    assert (data["observation"], data["state_noise_std"], data["action_noise_std"]) == ("joint_error", 0.0, 0.0)
    assert base["checkpoint"] == {"monitor": "val/mean_final_error_m", "mode": "min"}


def test_the_paper_recipe_is_one_more_config(tiny_dataset, printed):
    paper = CONFIG_DIR / "recipes" / "paper.yaml"
    cfg = yaml.safe_load(
        printed("--config", str(CONFIG_DIR / "mlp_deep.yaml"), "--config", str(paper), "--data.path", str(tiny_dataset))
    )
    assert (cfg["data"]["observation"], cfg["data"]["state_noise_std"], cfg["data"]["action_noise_std"]) == (
        "cartesian",
        0.01,
        0.005,
    )
    assert cfg["model"]["init_args"]["lr_scheduler"] is None and cfg["trainer"]["max_epochs"] == 50
    assert cfg["checkpoint"]["monitor"] == "val/loss"
    assert config_path("recipes/paper") and Path(config_path("recipes/paper")).read_text() == paper.read_text()


def test_later_configs_and_flags_override_earlier_ones(tiny_dataset, printed):
    args = ["--config", str(CONFIG_DIR / "mlp_deep.yaml"), "--config", str(CONFIG_DIR / "gru_wide.yaml")]
    cfg = yaml.safe_load(printed(*args, "--data.path", str(tiny_dataset), "--model.optimizer.lr", "0.01"))
    assert cfg["model"]["init_args"]["net"]["class_path"] == "mpc_clone.lightning_modules.GRUNet"
    assert cfg["data"]["view"] == "sequence" and cfg["trainer"]["logger"]["init_args"]["run_name"] == "gru_wide"
    assert cfg["model"]["init_args"]["optimizer"]["init_args"]["lr"] == 0.01
    sched = ["--model.lr_scheduler", "torch.optim.lr_scheduler.CosineAnnealingLR", "--model.lr_scheduler.T_max", "7"]
    small = ("--config", str(CONFIG_DIR / "mlp_small.yaml"), "--data.path", str(tiny_dataset))
    cfg = yaml.safe_load(printed(*small, *sched))
    assert cfg["model"]["init_args"]["lr_scheduler"]["init_args"]["T_max"] == 7


def test_the_data_sizes_and_window_are_linked_into_the_model(tiny_dataset, tmp_path):
    base = ["--config", str(CONFIG_DIR / "mlp_deep.yaml"), "--data.path", str(tiny_dataset)]
    base += ["--trainer.logger.init_args.tracking_uri", _uri(tmp_path)]
    for extra, (d, window, view) in {
        (): (9, 1, "flat"),
        ("--data.view", "window"): (33, 5, "window"),
        ("--data.view", "window", "--data.window", "3", "--data.observation", "cartesian_error"): (24, 3, "window"),
    }.items():
        cli = cli_main([*base, *extra], run=False)
        model = cli.model
        assert (model.input_dim, model.window, model.view) == (d, window, view)
        assert model.net.layers[0].in_features == d and model.net.layers[-1].out_features == 3
        assert model.hparams.observation == cli.datamodule.observation


def test_disabling_the_progress_bar_drops_the_rich_default(tiny_dataset, tmp_path):
    base = ["--config", str(CONFIG_DIR / "mlp_small.yaml"), "--data.path", str(tiny_dataset)]
    base += ["--trainer.logger.init_args.tracking_uri", _uri(tmp_path)]
    with_bar = cli_main(base, run=False).trainer.callbacks
    without = cli_main([*base, "--trainer.enable_progress_bar", "false"], run=False).trainer.callbacks
    assert any(isinstance(c, RichProgressBar) for c in with_bar)
    assert not any(isinstance(c, RichProgressBar) for c in without)


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_print_config_round_trips(config, tiny_dataset, tmp_path, printed):
    text = printed("--config", str(config), "--data.path", str(tiny_dataset))
    cfg = yaml.safe_load(text)
    assert cfg["data"]["path"] == str(tiny_dataset)
    dumped = tmp_path / "printed.yaml"
    dumped.write_text(text)
    # the printed config is accepted by fit unchanged (one batch each way: fast_dev_run)
    cli = cli_main(
        ["fit", "--config", str(dumped), "--trainer.fast_dev_run", "true"]
        + ["--trainer.logger.init_args.tracking_uri", _uri(tmp_path), "--checkpoint.root", str(tmp_path)]
        # fast_dev_run drops the logger, so checkpoints go to the default root: keep them out of the checkout
        + ["--trainer.default_root_dir", str(tmp_path)]
    )
    assert cli.model.input_dim == cli.datamodule.obs_dim and cli.model.window == cli.datamodule.window
    assert cli.model.view == cli.datamodule.view
    assert cli.trainer.state.finished


def test_view_mismatch_is_refused(tiny_dataset, tmp_path):
    args = _fit_args(CONFIG_DIR / "mlp_deep.yaml", tiny_dataset, tmp_path, "--data.view", "sequence")
    with pytest.raises(ValueError, match="trains on the 'flat' view"):
        cli_main(args)


def _validate(fitted, tiny_dataset) -> list[str]:
    tmp, _, run = fitted
    ckpt = str(next((tmp / "checkpoints" / run.info.run_id).glob("last.ckpt")))
    base = ["validate", "--config", str(CONFIG_DIR / "mlp_deep.yaml"), "--data.path", str(tiny_dataset)]
    return base + ["--ckpt_path", ckpt, "--data.batch_size", "30"]  # 60 validation steps: 2 batches


def test_ddp_in_this_process_gives_the_same_metrics(fitted, tiny_dataset, tmp_path, monkeypatch):
    """The DDP strategy in-process (one gloo rank: the distributed sampler, the metric reductions
    and the process group are real), the fast twin of the 2-process test below."""
    import torch.distributed as dist

    _, client, run = fitted
    monkeypatch.chdir(tmp_path)
    assert main(_validate(fitted, tiny_dataset)) == 0
    ddp = ["--trainer.strategy", "ddp", "--trainer.devices", "1", "--trainer.accelerator", "cpu"]
    environ = dict(os.environ)
    try:
        assert main(_validate(fitted, tiny_dataset) + ddp) == 0
        assert dist.is_initialized() and dist.get_world_size() == 1 and dist.get_backend() == "gloo"
    finally:
        # Lightning leaves the process group up (later fits would sync through it) and its
        # MASTER_*/WORLD_SIZE/LOCAL_RANK variables set (a DDP subprocess would wait for ranks that
        # it takes to be launched by someone else)
        if dist.is_initialized():
            dist.destroy_process_group()
        os.environ.clear()
        os.environ.update(environ)
    history = client.get_metric_history(run.info.run_id, "val/mse")
    assert history[-1].value == pytest.approx(history[-2].value, rel=1e-6)


@pytest.mark.slow
def test_ddp_on_two_cpu_processes_gives_the_same_metrics(fitted, tiny_dataset, monkeypatch):
    """`validate` of one checkpoint: 1 process vs DDP on 2 (gloo) processes, same val/mse."""
    tmp, client, run = fitted
    monkeypatch.chdir(tmp)
    assert main(_validate(fitted, tiny_dataset)) == 0  # the single process: this one
    ddp = ["--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu"]
    shell = [sys.executable, "-m", "mpc_clone.workflows.cli"]
    res = subprocess.run(shell + _validate(fitted, tiny_dataset) + ddp, capture_output=True, text=True, timeout=300,
                         cwd=tmp)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    history = client.get_metric_history(run.info.run_id, "val/mse")
    single, ddp_value = history[-2].value, history[-1].value
    assert ddp_value == pytest.approx(single, rel=1e-5)
    # and the same config trains under DDP
    experiment = ["--trainer.logger.init_args.experiment_name", "ddp-check"]
    fit = shell + _fit_args(CONFIG_DIR / "mlp_deep.yaml", tiny_dataset, tmp, *ddp, *experiment)
    res = subprocess.run(fit, capture_output=True, text=True, timeout=300, cwd=tmp)
    assert res.returncode == 0, res.stderr[-3000:]
    exp = client.get_experiment_by_name("ddp-check")
    (ddp_run,) = client.search_runs([exp.experiment_id])
    assert "val/mse" in ddp_run.data.metrics
