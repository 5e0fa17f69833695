"""`mpc-clone demo`: the whole pipeline on an embedded default, in minutes, with no server.

1. generate a modest coverage dataset of expert demonstrations with DART noise (resumed/reused if present),
   on the paper's reach task or, with ``--task``, on moving references (a tracking policy end to end);
2. fit MLP_Deep with LightningCLI (the packaged configs/mlp_deep.yaml), logged to MLflow;
3. the ClosedLoopEvalCallback evaluates the best checkpoint in closed loop beside the expert;
4. print the summary table against the paper's numbers.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from rich.console import Console

from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.core.evaluation import TOLERANCES
from mpc_clone.core.evaluation.cache import ExpertAhead
from mpc_clone.core.evaluation.config import EvalConfig, eval_config_from_header
from mpc_clone.core.generation import PROFILES
from mpc_clone.core.observation import OBS_MODES
from mpc_clone.core.robot import DEFAULT_NON_ARM, NON_ARM_MODES, Robot
from mpc_clone.core.task import TaskSpec
from mpc_clone.workflows import options
from mpc_clone.workflows.generate import run_generate


@dataclass
class DemoSettings:
    """The settings of mpc-clone demo (its embedded default): flags, and keys of a --config YAML file.

    Args:
        data: the dataset to make (reused, or completed, when it is there).
        episodes: expert episodes of the dataset (300: 45,000 labelled steps).
        dart_noise: DART noise on the executed action, rad/s^2 (0: plain expert rollouts; the label
            is the MPC's clean action at the visited state; 1.0 measured 0.99-1.01x the expert's
            mean final error with this recipe).
        seed: seed of the data's targets and starts.
        workers: worker processes of the data and the evaluation.
        max_epochs: epochs of the fit (cosine decay to the end; the last epoch's weights are the
            policy: no periodic evaluation).
        batch_size: training batch (512 with lr 0.003: 4x fewer steps than the base config's 64,
            the same closed loop, README "The demo").
        lr: AdamW's learning rate.
        fit_threads: PyTorch threads of the fit (1: the expert's reference episodes run on the other
            core meanwhile; with that core busy, 3 epochs took 18-23 s on 1 thread and 57-63 s on
            2 on the 2-core machine the recipe was measured on).
        eval_episodes: closed-loop episodes of the final evaluation (report seed 0).
        observation: the policy's input; ``auto``: on reach joint_error_observer ([q, qd, q_des - q,
            d_hat], IK once per target, the offset-free expert's disturbance estimate) with that
            expert, joint_error ([q, qd, q_des - q], the recipe measured best in closed loop for the
            plain one, README "Fidelity") with any other; joint_track (the reference and its
            preview) on a moving task; cartesian is the paper's.
        task: what the arm follows (``reach``, the paper's task, or a moving one: ``circle``,
            ``spline``, ``jump``, ``waypoints``, ``figure8`` with parameters, see ``--task``).
        expert_options: JSON settings of the linear expert; unless given, on reach the offset-free
            expert (REACH_EXPERT; ``'{"offset_free": false}'`` is the plain one), on a moving task
            the tracking expert (TRACKING_EXPERT: the exact-hold model and stiffer weights, README
            "Moving references").
        experiment: MLflow experiment.
        tracking_uri: MLflow store (default sqlite:///mlruns/mlflow.db).
        robot: MJCF arm (default: the paper's 3-DOF arm).
        site: end-effector site name.
        joints: the arm's joints (default: every actuated hinge on the chain to the site).
        non_arm: actuated joints that are not the arm's: hold (their own actuator) or free.
        allow_contact: body pairs ``BODY_A:BODY_B`` whose contacts belong to the model (left out of
            the target, path and stall checks; README "Real robot models").
    """

    data: str = "data/demo.h5"
    episodes: int = 300
    dart_noise: float = 1.0
    seed: int = 0
    workers: int = 2
    max_epochs: int = 15
    batch_size: int = 512
    lr: float = 0.003
    fit_threads: int = 1
    eval_episodes: int = 200
    observation: str = "auto"
    task: str | None = None
    expert_options: str | None = None
    experiment: str = "demo"
    tracking_uri: str | None = None
    robot: str | None = None
    site: str = "ee_site"
    joints: list[str] | None = None
    non_arm: str = DEFAULT_NON_ARM
    allow_contact: list[str] | None = None

    def check(self) -> Robot:
        """Every value and the dataset's place, before any work; returns the robot."""
        for flag in ("episodes", "workers", "max_epochs", "eval_episodes", "batch_size", "fit_threads"):
            options.at_least(getattr(self, flag), 1, f"--{flag.replace('_', '-')}")
        options.seed(self.seed)
        options.non_negative(self.dart_noise, "--dart-noise")
        if not self.lr > 0:
            raise InputError(f"--lr must be > 0, got {self.lr}")
        if self.observation not in ("auto", *OBS_MODES):
            raise InputError(f"--observation must be one of auto, {', '.join(OBS_MODES)}, got {self.observation!r}")
        self.expert_spec()  # a bad --task or --expert-options: one line, before any work
        if self.non_arm not in NON_ARM_MODES:
            raise InputError(f"--non-arm must be one of {', '.join(NON_ARM_MODES)}, got {self.non_arm!r}")
        options.writable_file(self.data_path, "--data", overwrite=True)  # there already: resumed
        return options.load_robot(
            self.robot, self.site, options.joint_names(self.joints), self.non_arm, self.allow_contact
        )

    @property
    def task_spec(self) -> TaskSpec:
        return TaskSpec.parse(self.task)

    @property
    def profile(self):
        """The data's generation profile: coverage, with the demo's DART noise and task."""
        return replace(PROFILES["coverage"], dart_noise=self.dart_noise, task=self.task_spec)

    @property
    def obs_mode(self) -> str:
        if self.observation != "auto":
            return self.observation
        if not self.task_spec.is_reach:
            return "joint_track"
        return "joint_error_observer" if getattr(self.expert_spec(), "offset_free", False) else "joint_error"

    @property
    def data_path(self) -> str:
        """``--data``; the default file is per task (``data/demo-circle.h5``): tasks do not mix in a file."""
        if self.data == DemoSettings.data and not self.task_spec.is_reach:
            return f"data/demo-{self.task_spec.kind}.h5"
        return self.data

    def expert_spec(self):
        """The linear expert of the data (the offset-free one on reach, the tracking expert on a moving task)."""
        from mpc_clone.core.experts.registry import expert_spec, parse_options

        text = self.expert_options
        if text is None:
            text = json.dumps(REACH_EXPERT if self.task_spec.is_reach else TRACKING_EXPERT)
        return expert_spec("linear", parse_options(text, []))


# the linear expert of a reach demo: the offset-free one, its observer's defaults (README "When the
# model is wrong": 0.2 mm from the target on the nominal plant, where the plain expert stops 3.3 mm off)
REACH_EXPERT = {"offset_free": True}
# the linear expert of a tracking demo: the exact-hold double integrator (Euler lags a moving
# reference) and 10x the position weights (README "Moving references" measures both)
TRACKING_EXPERT = {"discretization": "zoh", "q_weight": [2000.0, 20.0], "qn_weight": [10000.0, 100.0]}


def final_evaluation(s: DemoSettings) -> tuple[Robot, EvalConfig]:
    """The robot and episodes of the fit's final evaluation: the callback's own builder on the
    data's header, with its configs/base.yaml settings, so that the expert computed ahead has the
    cache key the callback reads (tests/test_cli.py holds them equal)."""
    from mpc_clone.core.dataset import read_header

    return eval_config_from_header(
        read_header(s.data_path), episodes=s.eval_episodes, steps=FINAL_EVAL["steps"], seed=FINAL_EVAL["seed"],
        protocol=FINAL_EVAL["protocol"], tolerances=TOLERANCES,
    )  # fmt: skip


# the closed-loop callback's final evaluation in configs/base.yaml (tests/test_cli.py holds the two equal)
FINAL_EVAL = {"steps": 150, "seed": 0, "protocol": "paper"}
FINAL_EVAL_LATENCY = 2000  # its latency_decisions (the callback's default)


def main(argv: list[str], console: Console) -> None:
    """``mpc-clone demo ...``: the settings from the flags (and ``--config FILE``), then the demo."""
    from mpc_clone.workflows.settings_parser import parse_settings, settings_parser

    parser = settings_parser(DemoSettings, "mpc-clone demo", __doc__.split("\n\n")[0])
    run_demo(console, parse_settings(parser, DemoSettings, argv))


def run_demo(console: Console, s: DemoSettings) -> dict:
    robot = s.check()
    options.report_contacts(console, robot)  # contacts that belong to the model, named once
    t0 = time.perf_counter()
    task = s.task_spec
    path = Path(s.data_path)
    console.rule(f"[bold]1/3 expert demonstrations{'' if task.is_reach else f' ({task.label})'}")
    try:
        run_generate(
            console, robot, out=path, episodes=s.episodes, seed=s.seed, workers=s.workers,
            resume=path.exists(), profile=s.profile, expert=s.expert_spec(),
        )  # fmt: skip
    except Interrupted as exc:
        raise Interrupted(f"{exc} (the demo resumes its data when run again)") from exc
    t_data = time.perf_counter() - t0

    # the final evaluation's expert starts now, in one background process: it fills the core that
    # the fit's set-up and its one thread leave idle; the callback reads its cache at the end
    with ExpertAhead(*final_evaluation(s), latency_decisions=FINAL_EVAL_LATENCY):
        console.rule("[bold]2/3 fit MLP_Deep (LightningCLI, MLflow)")
        # imported now, beside the expert's process (before the data they kept a core idle)
        import torch

        from mpc_clone.callbacks import ClosedLoopEvalCallback
        from mpc_clone.core import interrupts
        from mpc_clone.workflows.fit_command import fit_command
        from mpc_clone.workflows.train import cli_main, config_path

        # the last epoch's weights (no periodic evaluation to select on)
        args = fit_command(
            [config_path("mlp_deep")], str(path), observation=s.obs_mode, max_epochs=s.max_epochs,
            batch_size=s.batch_size, eval_episodes=s.eval_episodes, eval_workers=1, every_n_epochs=0,
            experiment=s.experiment,
            run_name=f"demo_mlp_deep_{s.obs_mode}{'' if task.is_reach else '_' + task.kind}",
            tracking_uri=s.tracking_uri,
            extra=["--model.init_args.optimizer.init_args.lr", str(s.lr), "--checkpoint.monitor", "null"],
        )  # fmt: skip
        threads = torch.get_num_threads()
        torch.set_num_threads(s.fit_threads)
        try:
            cli = cli_main(args)
        except (KeyboardInterrupt, SystemExit) as exc:
            if not interrupts.was_interrupt(exc):
                raise
            raise Interrupted(f"the data {path} is kept; run the demo again to fit (its data is reused)") from exc
        finally:
            torch.set_num_threads(threads)
        t_fit = time.perf_counter() - t0 - t_data

    from mpc_clone.tracking import default_tracking_uri
    from mpc_clone.workflows.evaluate import render_table
    from mpc_clone.workflows.tracking_view import render_tracking

    console.rule("[bold]3/3 closed loop (best checkpoint, same episodes as the expert)")
    callback = next(c for c in cli.trainer.callbacks if isinstance(c, ClosedLoopEvalCallback))
    assert callback.result is not None and callback.expert is not None
    render_table(console, callback.result.summary, callback.expert)
    render_tracking(console, callback.result.summary, callback.expert)  # a moving task's (nothing on reach)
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
