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
    from dataclasses import replace

    import torch

    from mpc_clone.core.generation import PROFILE_EXPERTS, PROFILES
    from mpc_clone.workflows.generate import run_generate
    from mpc_clone.workflows.study import data, tune_runner
    from mpc_clone.workflows.study.trials import run_trial

    state = {"interrupt_after": None, "ran": []}

    def local_datasets(work, names, budget, robot, address, console, fidelity_expert=None):
        paths = {}
        for name in names:
            profile, dart, field, seed = data.DATASETS[name]
            out = work / "data" / f"{name}.h5"
            fidelity = fidelity_expert is not None and name != "paper"
            run_generate(console, robot, out=out, episodes=int(getattr(budget, field)), seed=seed, workers=1,
                         resume=out.exists(), profile=replace(PROFILES[profile], dart_noise=dart),
                         expert=fidelity_expert if fidelity else PROFILE_EXPERTS[profile])  # fmt: skip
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
    """The in-process twin of both Ray tests below: the parent and child runs, the report, and an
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
    for r in runs:
        assert r.data.tags["mlflow.parentRunId"] == parent
        assert {"test/mse", "eval/success0.02", "eval/paper_success0.02", "data/train_samples"} <= set(r.data.metrics)
    assert client.get_run(parent).info.status == "FINISHED"
    exp = client.get_experiment_by_name("inproc")
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    every = client.search_runs([exp.experiment_id])
    experts = [r for r in every if r.data.tags.get("study_key", "").startswith("expert/")]
    assert experts and all(r.data.tags["mlflow.parentRunId"] == parent for r in experts)
    text = (tmp_path / "docs" / "RESULTS.md").read_text()
    assert "| MLP_Small |" in text and "| MLP_Medium |" in text and "Wall time" in text
    assert (tmp_path / "docs" / "figures" / "fig7_architectures.png").is_file()


def _children(tmp, name: str):
    from mpc_clone import tracking as tr

    state = json.loads((tmp / "work" / "study.json").read_text())
    parent = state["parent_run_id"]
    runs = [r for r in tr.children(f"sqlite:///{tmp}/mlflow.db", name, parent) if r.data.tags["study_part"] != "online"]
    return parent, runs


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_tiny_study_two_trials_at_once_with_mlflow_children(ray_local, tmp_path, capsys):
    import mlflow

    assert main(_args(tmp_path, "mlp_small,mlp_medium", "tiny")) == 0
    parent, runs = _children(tmp_path, "tiny")
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    assert client.get_run(parent).info.status == "FINISHED"
    exp = client.get_experiment_by_name("tiny")
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    keys = sorted(r.data.tags["study_key"] for r in runs)
    assert keys == ["arch/mlp_medium/cartesian/s0", "arch/mlp_small/cartesian/s0"]
    assert len({r.info.run_id for r in runs}) == 2
    for r in runs:
        assert r.data.tags["mlflow.parentRunId"] == parent and r.data.tags["study_done"] == "1"
        assert r.info.status == "FINISHED"
        assert {"test/mse", "eval/success0.02", "eval/paper_success0.02", "data/train_samples"} <= set(r.data.metrics)
    # two trials at once (2 CPUs, one per trial). Whether their runs overlap in time is the OS's
    # scheduling, not the study's: a loaded machine can start the second after the first ended, so
    # the test checks what the study asked Ray Tune for, not wall-clock overlap
    assert "Ray 2 CPUs, 2 trials at once" in capsys.readouterr().out
    # the expert is a child run too, and the report has the rows
    experts = [
        r for r in client.search_runs([exp.experiment_id]) if r.data.tags.get("study_key", "").startswith("expert/")
    ]
    assert experts and all(r.data.tags["mlflow.parentRunId"] == parent for r in experts)
    text = (tmp_path / "docs" / "RESULTS.md").read_text()
    assert "| MLP_Small |" in text and "| MLP_Medium |" in text and "Wall time" in text
    assert (tmp_path / "docs" / "figures" / "fig7_architectures.png").is_file()


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_killed_study_resumes_without_duplicated_or_lost_runs(ray_local, tmp_path):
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
    assert (tmp_path / "docs" / "RESULTS.md").is_file()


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
