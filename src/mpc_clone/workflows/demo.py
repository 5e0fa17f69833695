"""`mpc-clone demo`: the whole pipeline on an embedded default, in minutes, with no server.

1. generate a modest coverage dataset of expert demonstrations with DART noise (resumed/reused if present);
2. fit MLP_Deep with LightningCLI (the packaged configs/mlp_deep.yaml), logged to MLflow;
3. the ClosedLoopEvalCallback evaluates the best checkpoint in closed loop beside the expert;
4. print the summary table against the paper's numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from rich.console import Console

from mpc_clone.core.generation import PROFILES
from mpc_clone.core.robot import Robot
from mpc_clone.tracking import default_tracking_uri
from mpc_clone.workflows.data_cli import run_generate


@dataclass
class DemoSettings:
    """The embedded default; every field has a CLI flag."""

    data: str = "data/demo.h5"
    episodes: int = 400  # 60,000 labelled steps
    # DART: noise on the executed action (rad/s^2), the label the MPC's clean action at the visited
    # state; measured with the recipe below: 0.99-1.01x the expert's mean final error
    dart_noise: float = 1.0
    seed: int = 0
    workers: int = 2
    max_epochs: int = 15
    eval_episodes: int = 200
    # joint_error ([q, qd, q_des - q], IK once per target) with the base config's cosine decay and
    # no input noise is the recipe measured best in closed loop (README "Fidelity"); the paper's
    # own input is "cartesian"
    observation: str = "joint_error"
    experiment: str = "demo"
    tracking_uri: str | None = None


def run_demo(console: Console, robot: Robot, s: DemoSettings) -> dict:
    from mpc_clone.callbacks import ClosedLoopEvalCallback
    from mpc_clone.workflows.evaluate_cli import render_table
    from mpc_clone.workflows.train_cli import cli_main, config_path

    t0 = time.perf_counter()
    console.rule("[bold]1/3 expert demonstrations")
    path = Path(s.data)
    profile = replace(PROFILES["coverage"], dart_noise=s.dart_noise)
    run_generate(
        console, robot, out=path, episodes=s.episodes, seed=s.seed, workers=s.workers, resume=path.exists(),
        profile=profile,
    )  # fmt: skip
    t_data = time.perf_counter() - t0

    console.rule("[bold]2/3 fit MLP_Deep (LightningCLI, MLflow)")
    args = ["fit", "--config", config_path("mlp_deep"), "--data.path", str(path)]
    args += ["--trainer.max_epochs", str(s.max_epochs), "--trainer.callbacks.episodes", str(s.eval_episodes)]
    args += ["--trainer.logger.init_args.experiment_name", s.experiment]
    args += ["--trainer.logger.init_args.run_name", f"demo_mlp_deep_{s.observation}"]
    args += ["--data.observation", s.observation]
    if s.tracking_uri:
        args += ["--trainer.logger.init_args.tracking_uri", s.tracking_uri]
    cli = cli_main(args)
    t_fit = time.perf_counter() - t0 - t_data

    console.rule("[bold]3/3 closed loop (best checkpoint, same episodes as the expert)")
    callback = next(c for c in cli.trainer.callbacks if isinstance(c, ClosedLoopEvalCallback))
    assert callback.result is not None and callback.expert is not None
    render_table(console, callback.result.summary, callback.expert)
    total = time.perf_counter() - t0
    run_id = cli.trainer.logger.run_id
    exp_id = cli.trainer.logger.experiment_id
    uri = s.tracking_uri or default_tracking_uri()  # where the logger wrote ($MLFLOW_TRACKING_URI too)
    console.print(
        f"demo done in {total:.0f} s (data {t_data:.0f} s, fit + evaluation {t_fit:.0f} s); MLflow run {run_id}"
        f" in experiment '{s.experiment}'.\nBrowse: mlflow ui --backend-store-uri {uri} --host 127.0.0.1, then"
        f" http://127.0.0.1:5000/#/experiments/{exp_id}?workflowType=machine_learning (MLflow 3 opens on its"
        " GenAI view otherwise: or click 'Model training' once)"
    )
    return {"summary": callback.result.summary, "expert": callback.expert, "run_id": run_id, "wall_time_s": total}
