"""`mpc-clone study`: MLflow parent/child runs, the report, interrupt or kill and resume; on a local
Ray (2 trials at once, a SIGKILLed driver: slow) and with Ray's two jobs done in this process
(the datasets by the local backend, the trials one after another by what each Tune trial runs)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mpc_clone.workflows.cli import main

# a tiny budget: a few episodes, one epoch, a handful of closed-loop episodes
TINY = {"paper_episodes": 12, "epochs": 1, "eval_big": 2, "eval_small": 2, "eval_fidelity": 2, "batch_size": 64}


def _args(tmp, configs: str, name: str) -> list[str]:
    budget = [a for k, v in TINY.items() for a in (f"--budget.{k.replace('_', '-')}", str(v))]  # the nested field
    return [
        "study", "--parts", "architectures", "--configs", configs, "--runs", "1", "--out", str(tmp / "docs"),
        "--work", str(tmp / "work"), "--experiment", name, "--tracking-uri", f"sqlite:///{tmp}/mlflow.db", *budget,
    ]  # fmt: skip


@pytest.fixture
def study_in_process(monkeypatch):
    """The study's driver as it is, with Ray's two jobs done in this process: the datasets by the
    local backend of `generate` (the same profiles, seeds and experts), the trials one after
    another by :func:`run_trial` (what each Tune trial runs). ``state["interrupt_after"] = n``
    makes a Ctrl-C arrive once n trials have finished."""
    import torch

    from mpc_clone.workflows.generate import run_generate
    from mpc_clone.workflows.study import data, tune_runner
    from mpc_clone.workflows.study.trials import run_trial

    state = {"interrupt_after": None, "ran": []}

    def local_datasets(work, names, budget, robot, address, console, fidelity_expert=None, task=None):
        paths = {}
        for name in names:
            profile, episodes, seed, expert = data.dataset_plan(name, budget, fidelity_expert, task)
            out = work / "data" / f"{name}.h5"
            run_generate(console, robot, out=out, episodes=episodes, seed=seed, workers=1, resume=out.exists(),
                         profile=profile, expert=expert)  # fmt: skip
            paths[name] = str(out)
        return paths

    def trials_in_turn(specs, name, storage, max_concurrent, resume, console):
        out = {"_failed": []}
        for spec in specs:
            if state["interrupt_after"] is not None and len(state["ran"]) >= state["interrupt_after"]:
                raise KeyboardInterrupt
            out[spec["key"]] = run_trial(spec)
            state["ran"].append(out[spec["key"]])
        return out

    monkeypatch.setattr("mpc_clone.ray_backend.init_ray", lambda address=None: {"CPU": 1.0})
    monkeypatch.setattr("mpc_clone.ray_backend.cluster_cpus", lambda: 1)
    monkeypatch.setattr(data, "make_datasets", local_datasets)
    monkeypatch.setattr(tune_runner, "run_trials", trials_in_turn)
    threads = torch.get_num_threads()
    yield state
    torch.set_num_threads(threads)  # a trial sets its CPUs' worth


def test_a_study_interrupted_after_a_trial_resumes_without_duplicated_or_lost_runs(study_in_process, tmp_path,
                                                                                   capsys):  # fmt: skip
    """The in-process twin of the Ray test below: the parent and child runs, the report, and an
    interrupt once the first trial finished: the parent ends KILLED, no report; --resume keeps the
    finished trial (not run again), runs the other, writes the report and ends FINISHED."""
    import mlflow

    configs = "mlp_small,mlp_medium"
    study_in_process["interrupt_after"] = 1
    assert main(_args(tmp_path, configs, "inproc")) == 130
    assert "continue it with --resume" in " ".join(capsys.readouterr().out.split())
    parent, runs = _children(tmp_path, "inproc")
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    assert client.get_run(parent).info.status == "KILLED"
    (first,) = runs
    assert first.data.tags["study_done"] == "1" and first.info.status == "FINISHED"
    assert not (tmp_path / "docs" / "RESULTS.md").exists()

    study_in_process["interrupt_after"] = None
    assert main(_args(tmp_path, configs, "inproc") + ["--resume"]) == 0
    _, runs = _children(tmp_path, "inproc")
    keys = sorted(r.data.tags["study_key"] for r in runs)
    assert keys == ["arch/mlp_medium/cartesian/s0", "arch/mlp_small/cartesian/s0"]  # none lost, none twice
    assert all(r.data.tags["study_done"] == "1" and r.info.status == "FINISHED" for r in runs)
    assert first.info.run_id in {r.info.run_id for r in runs}
    resumed = [r for r in study_in_process["ran"] if r["resumed"]]
    assert [r["run_id"] for r in resumed] == [first.info.run_id]  # found done, not fitted again
    _finished_study(tmp_path, "inproc", parent, runs, ("MLP_Small", "MLP_Medium"))


def _finished_study(tmp, name: str, parent: str, runs, rows: tuple[str, ...]) -> None:
    """What a finished study leaves: its parent run FINISHED, the experiment tagged as model
    development, every trial and the expert's runs children of the parent with their metrics, the
    report with a row per config and its figure."""
    import mlflow

    client = mlflow.MlflowClient(f"sqlite:///{tmp}/mlflow.db")
    for r in runs:
        assert r.data.tags["mlflow.parentRunId"] == parent
        assert {"test/mse", "eval/success0.02", "eval/paper_success0.02", "data/train_samples"} <= set(r.data.metrics)
    assert client.get_run(parent).info.status == "FINISHED"
    exp = client.get_experiment_by_name(name)
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    every = client.search_runs([exp.experiment_id])
    experts = [r for r in every if r.data.tags.get("study_key", "").startswith("expert/")]
    assert experts and all(r.data.tags["mlflow.parentRunId"] == parent for r in experts)
    text = (tmp / "docs" / "RESULTS.md").read_text()
    assert all(f"| {row} |" in text for row in rows) and "Wall time" in text
    assert (tmp / "docs" / "figures" / "fig7_architectures.png").is_file()


def _children(tmp, name: str):
    from mpc_clone import tracking as tr

    state = json.loads((tmp / "work" / "study.json").read_text())
    parent = state["parent_run_id"]
    runs = [r for r in tr.children(f"sqlite:///{tmp}/mlflow.db", name, parent) if r.data.tags["study_part"] != "online"]
    return parent, runs


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_killed_study_resumes_without_duplicated_or_lost_runs(ray_local, tmp_path, capsys):
    """A study on a local Ray, SIGKILLed once a trial has finished and another is under way, then
    resumed: none lost, none twice; the parent and child runs, two trials at once, the expert's
    runs and the report (the tiny study of the in-process twin, here on Ray)."""
    configs = "mlp_small,mlp_medium,win5_mlp_small,gru_shallow"
    cmd = [sys.executable, "-m", "mpc_clone.workflows.cli", *_args(tmp_path, configs, "killed")]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    first = None
    try:
        deadline = time.time() + 240
        while time.time() < deadline and first is None:
            time.sleep(1)
            if (tmp_path / "work" / "study.json").is_file() and (tmp_path / "mlflow.db").is_file():
                try:
                    _, runs = _children(tmp_path, "killed")
                except Exception:  # the store is being created
                    continue
                done = [r for r in runs if r.data.tags.get("study_done") == "1"]
                if done and len(runs) > len(done):  # one finished, another under way
                    first = done[0]
        assert first is not None, "no trial finished in time"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and everything in its session, mid-trial
        proc.wait()
    assert not (tmp_path / "docs" / "RESULTS.md").exists()
    resume = _args(tmp_path, configs, "killed") + ["--resume"]
    assert main(resume) == 0
    _, runs = _children(tmp_path, "killed")
    keys = [r.data.tags["study_key"] for r in runs]
    assert sorted(keys) == sorted(f"arch/{c}/cartesian/s0" for c in configs.split(","))  # none lost, none twice
    assert all(r.data.tags["study_done"] == "1" and r.info.status == "FINISHED" for r in runs)
    assert first.info.run_id in {r.info.run_id for r in runs}  # the finished trial was not run again
    parent = json.loads((tmp_path / "work" / "study.json").read_text())["parent_run_id"]
    _finished_study(tmp_path, "killed", parent, runs, ("MLP_Small", "GRU_Shallow"))
    # two trials at once (2 CPUs, one per trial). Whether their runs overlap in time is the OS's
    # scheduling, not the study's: a loaded machine can start the second after the first ended, so
    # the test checks what the study asked Ray Tune for, not wall-clock overlap
    assert "Ray 2 CPUs, 2 trials at once" in capsys.readouterr().out


def test_a_resumed_study_reads_its_finished_latency_from_its_own_store(tmp_path, monkeypatch):
    """The latency part of a resumed study is read back from its finished MLflow run, in the
    study's store: mlflow's process-wide default would open (and create) ./mlflow.db instead."""
    from rich.console import Console

    from mpc_clone import tracking as tr
    from mpc_clone.workflows.study.run import _latency
    from mpc_clone.workflows.study.settings import StudySettings

    s = StudySettings(parts=("latency",), tracking_uri=f"sqlite:///{tmp_path}/store/mlflow.db", experiment="e")
    parent = tr.create_parent(s.uri, "e", "study", {})
    saved = {"rows": {"onnx": {"p50": 9.7}}, "block": 1000}
    tr.log_child(s.uri, "e", parent, "latency/mlp_deep/cartesian/s0", "latency", {"latency/onnx_p50_us": 9.7},
                 texts={"study/latency.json": json.dumps(saved)})  # fmt: skip
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    assert _latency(s, parent, Console(quiet=True)) == saved
    assert not any(work.iterdir()), "a store was created in the working directory"


def test_a_quick_study_never_writes_over_the_committed_report(tmp_path):
    from pathlib import Path

    from mpc_clone.workflows.study.settings import StudySettings

    assert StudySettings().out_dir == Path("docs")
    assert StudySettings(quick=True, work=str(tmp_path)).out_dir == tmp_path.resolve() / "report"
    assert StudySettings(quick=True, out=str(tmp_path / "x")).out_dir == tmp_path / "x"


def test_a_trial_child_run_is_left_for_the_runner_to_mark_done(tmp_path):
    """A sklearn or compose trial's run holds its results but is marked done only by run_trial, so
    a trial killed after logging is still redone on --resume."""
    from mpc_clone import tracking as tr
    from mpc_clone.workflows.study.trials import _open_child

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    parent = tr.create_parent(uri, "e", "study", {})
    spec = {"uri": uri, "experiment": "e", "parent": parent, "key": "baseline/ridge/cartesian/s0", "part": "baselines"}
    rid = _open_child(spec, {"test/mse": 1.5}, {"rows": 10}, {"model": "ridge"}, {"eval/x.json": "{}"})
    run = tr.client_for(uri).get_run(rid)
    assert run.data.metrics["test/mse"] == 1.5 and run.data.params["rows"] == "10"
    assert run.data.tags[tr.KEY] == spec["key"] and run.data.tags["mlflow.parentRunId"] == parent
    assert tr.DONE not in run.data.tags and tr.finished_run(uri, "e", parent, spec["key"]) is None


def test_a_tracking_study_clones_beside_its_expert_on_the_moving_task(study_in_process, tmp_path):
    """``--task circle``: the task's data (its references, the tracking expert), a joint_track trial
    evaluated on the task beside the expert on the same episodes, the report's tracking section
    and figure, and none of the paper's tables."""
    from mpc_clone.core.dataset import read_header

    budget = {"track_episodes": 3, "track_epochs": 1, "eval_track": 2, "eval_small": 2}
    args = [
        "study", "--task", "circle", "--configs", "mlp_deep", "--runs", "1", "--out", str(tmp_path / "docs"),
        "--work", str(tmp_path / "work"), "--experiment", "track", "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db",
        *[a for k, v in budget.items() for a in (f"--budget.{k.replace('_', '-')}", str(v))],
    ]  # fmt: skip
    assert main(args) == 0
    header = read_header(str(tmp_path / "work" / "data" / "track.h5"))
    assert json.loads(header["task"])["kind"] == "circle" and '"discretization": "zoh"' in header["expert_params"]
    _, runs = _children(tmp_path, "track")
    (run,) = runs
    assert run.data.tags["study_key"] == "track/mlp_deep/joint_track/s0" and run.data.tags["task"] == "circle"
    assert run.data.tags["observation"] == "joint_track"
    assert {"eval/tracking_rmse_m", "eval/tracking_max_error_m", "eval/time_within0.01"} <= set(run.data.metrics)
    text = (tmp_path / "docs" / "RESULTS.md").read_text()
    assert text.startswith("# Results: the tracking study, circle") and "## Tracking: circle" in text
    assert "| MPC expert (the labeller) | — |" in text and "| MLP_Deep | 1 |" in text
    assert "## Table" not in text and "## Deviations" not in text
    assert (tmp_path / "docs" / "figures" / "tracking.png").is_file()


def test_tracking_study_settings_and_its_trials(tmp_path):
    """A moving task's study: its part and configs by default, its own work, report and
    experiment; the paper's parts refused with it, its part refused without it; its trials."""
    from pathlib import Path

    from mpc_clone.core.errors import InputError
    from mpc_clone.workflows.study import plan
    from mpc_clone.workflows.study.settings import QUICK, TRACK_CONFIGS, StudySettings

    s = StudySettings(task="circle:radius=0.08", quick=True, budget=QUICK, work=str(tmp_path))
    assert s.parts == ("tracking",) and s.configs == TRACK_CONFIGS and s.tracking
    assert StudySettings(task="circle").out_dir == Path("docs/tracking/circle")
    assert StudySettings(task="circle").work_dir.name == "study-circle"
    assert StudySettings(task="spline", quick=True).experiment_name == "study-spline-quick"
    assert StudySettings.from_json(s.to_json()).task == "circle:radius=0.08"  # --resume keeps the task
    with pytest.raises(InputError, match="moving task's study has the part tracking only"):
        StudySettings(task="circle", parts=("architectures",))
    with pytest.raises(InputError, match="--parts tracking needs a moving --task"):
        StudySettings(parts=("tracking",))
    with pytest.raises(InputError, match="--task: kind must be one of"):
        StudySettings(task="square")
    with pytest.raises(InputError, match="labels its data with the tracking expert"):
        StudySettings(task="circle", fidelity_expert="nmpc")
    specs = {t["key"]: t for t in plan.independent(s, {"track": "/d/track"}, "p0", {})}
    assert sorted(specs) == [f"track/{m}/joint_track/s{r}" for m in sorted(TRACK_CONFIGS) for r in (0, 1)]
    mlp, gru = specs["track/mlp_deep/joint_track/s0"], specs["track/gru_deep/joint_track/s1"]
    assert mlp["epochs"] == QUICK.track_epochs and mlp["batch_size"] == 512 and gru["batch_size"] is None
    assert mlp["eval_episodes"] == QUICK.eval_track and mlp["data"] == "/d/track" and mlp["tags"]["task"] == "circle"
    assert plan.dependent(s, {"track": "/d/track"}, "p0") == []
    from mpc_clone.workflows.study.trials import fit_args

    args = fit_args(mlp | {"work": str(tmp_path), "uri": s.uri, "experiment": "e", "parent": "p0"})
    assert args[args.index("--model.init_args.optimizer.init_args.lr") + 1] == "0.003"
    assert args[args.index("--data.observation") + 1] == "joint_track"
