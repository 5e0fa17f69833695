"""The study's orchestration: data on Ray, the expert once, trials on Tune, latency, the report."""

from __future__ import annotations

import json
import os
import time
from typing import Any

from rich.console import Console

from mpc_clone import tracking as tr
from mpc_clone.core.errors import InputError, Interrupted
from mpc_clone.workflows import options
from mpc_clone.workflows.study.settings import StudySettings

STATE = "study.json"
# MLflow's own output the study replaces with its lines: the "View run ... at http://..." link MLflow
# prints for every run that ends on a tracking server, and a progress bar per artifact read back
QUIET_MLFLOW = {"MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT": "true", "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}


def _load_state(s: StudySettings) -> tuple[StudySettings, dict[str, Any] | None]:
    path = s.work_dir / STATE
    if not s.resume:
        return s, None
    if not path.is_file():
        raise InputError(f"--resume: no study to resume in {s.work_dir} (no {STATE}); run without --resume")
    state = json.loads(path.read_text())
    # the stored plan (and the command that started it) wins: same trials, same parent run; where
    # to run may change
    stored = StudySettings.from_json(
        json.dumps(state["settings"]), resume=True, address=s.address, max_concurrent=s.max_concurrent
    )
    return stored, state


def _needed_data(s: StudySettings) -> list[str]:
    if s.tracking:
        return ["track"]
    names = []
    if set(s.parts) - {"fidelity"}:
        names.append("paper")
    if "fidelity" in s.parts:
        names += ["coverage", "dart"]
    return names


def _expert_runs(s: StudySettings, data: dict[str, str], parent: str, console: Console) -> dict[str, dict]:
    """The expert on every evaluation set the trials use (computed once here, cached for the
    trials), each a child run; returns ``{data name: {episodes: summary}}``."""
    from mpc_clone.callbacks.closed_loop_eval import eval_metrics
    from mpc_clone.core.dataset import validate
    from mpc_clone.core.evaluation import evaluate_expert_cached
    from mpc_clone.core.evaluation.config import TOLERANCES, eval_config_from_header
    from mpc_clone.ray_backend import cluster_cpus
    from mpc_clone.workflows.demo import FINAL_EVAL

    b = s.plan_budget
    sets = {"paper": sorted({b.eval_big, b.eval_small, 1}), "coverage": [b.eval_fidelity, 1], "track": [b.eval_track]}
    out: dict[str, dict] = {}
    for name, sizes in sets.items():
        if name not in data:
            continue
        header = validate(data[name]).header
        out[name] = {}
        for n in sizes:
            # the closed-loop callback's final evaluation (configs/base.yaml, held equal to FINAL_EVAL by
            # tests/test_cli.py): its cache entry
            robot, cfg = eval_config_from_header(
                header, episodes=n, tolerances=TOLERANCES, workers=min(2, cluster_cpus()), **FINAL_EVAL
            )
            spec = cfg.expert
            with console.status(f"expert: {n} episodes ({name} plant, cached after the first time)"):
                full = evaluate_expert_cached(robot, cfg)
            summary = {k: v for k, v in full.items() if k != "per_episode"}  # paper_success_rate included
            out[name][n] = summary
            key = f"expert/{name}/n{n}"
            if n > 1 and tr.finished_run(s.uri, s.experiment_name, parent, key) is None:
                metrics = eval_metrics(summary)
                tr.log_child(
                    s.uri,
                    s.experiment_name,
                    parent,
                    key,
                    "online",
                    metrics,
                    params={"episodes": n, "actuation": spec.actuation},
                    tags={"model": "expert", "config": "expert"},
                    texts={"eval/expert.json": tr.dumps(summary)},
                )
    return out


def _train_sizes(data: dict[str, str]) -> dict[str, int]:
    """Training-split samples of each fidelity dataset (the fractions' reference)."""
    from mpc_clone.datamodules import MPCDataModule

    sizes = {}
    for name in ("coverage", "dart"):
        if name in data:
            sizes[name] = int(
                MPCDataModule(data[name], observation="joint_error").split_tensors("train")["obs"].shape[0]
            )
    return sizes


def _latency(s: StudySettings, parent: str, console: Console) -> dict[str, Any] | None:
    from mpc_clone.workflows.study.latency import latency_samples

    key = "latency/mlp_deep/cartesian/s0"
    done = tr.finished_run(s.uri, s.experiment_name, parent, key)
    if done is not None:
        from mpc_clone.tracking import artifact_text

        text = artifact_text(done.info.run_id, "study/latency.json", s.uri)
        if text is not None:
            return json.loads(text)
    src = tr.finished_run(s.uri, s.experiment_name, parent, "arch/mlp_deep/cartesian/s0")
    if src is None or not src.data.tags.get("best_checkpoint"):
        console.print("[yellow]latency: no MLP_Deep checkpoint (its trial failed): skipped")
        return None
    with console.status("latency: every implementation, one process, one thread, blocks rotated"):
        res = latency_samples(src.data.tags["best_checkpoint"], decisions=s.plan_budget.latency_decisions)
    metrics = {f"latency/{n}_{k}_us": r[k] for n, r in res["rows"].items() for k in ("p50", "p95", "p99", "mean")}
    tr.log_child(
        s.uri,
        s.experiment_name,
        parent,
        key,
        "latency",
        metrics,
        tags={"model": "MLP", "config": "mlp_deep"},
        texts={"study/latency.json": json.dumps(res)},
    )
    return res


def run_study(s: StudySettings, console: Console) -> dict[str, Any]:
    """Run (or with ``resume`` continue) the study and write the report."""
    from mpc_clone.ray_backend import cluster_cpus, init_ray

    t0 = time.time()
    for key, value in QUIET_MLFLOW.items():  # the study prints its own lines (a server prints a link per run)
        os.environ.setdefault(key, value)
    s, state = _load_state(s)
    work = s.work_dir
    options.writable_dir(work, "--work")
    options.writable_dir(s.out_dir, "--out")
    work.mkdir(parents=True, exist_ok=True)
    resources = init_ray(s.address)
    cpus = cluster_cpus()
    limit = s.max_concurrent or (min(cpus, 4) if s.uri.startswith("sqlite") else cpus)
    if state is None:
        params = {"parts": ",".join(s.parts), "runs": s.n_runs, "quick": s.quick, "work": str(work),
                  "task": s.task_spec.label}  # fmt: skip
        parent = tr.create_parent(s.uri, s.experiment_name, "study" + ("-quick" if s.quick else ""), params)
        state = {"parent_run_id": parent, "started": t0, "settings": json.loads(s.to_json()), "elapsed_s": 0.0}
    else:
        parent = state["parent_run_id"]
        tr.retry(tr.client_for(s.uri).update_run, parent, "RUNNING")  # it ended KILLED or FAILED
        console.print(f"resuming study {parent} from {work / STATE}")
    (work / STATE).write_text(json.dumps(state, indent=2))
    console.rule(
        f"[bold]study {parent}: parts {','.join(s.parts)}, {s.n_runs} runs, Ray {int(resources.get('CPU', 0))}"
        f" CPUs, {limit} trials at once"
    )
    try:
        return _run(s, state, parent, limit, t0, console)
    except BaseException as exc:  # the parent run ends KILLED or FAILED, never RUNNING (--resume reopens it)
        status = "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED"
        try:
            tr.retry(tr.client_for(s.uri).set_terminated, parent, status)
        except Exception:  # the store itself failing: the original error is the one to show
            pass
        if isinstance(exc, KeyboardInterrupt):
            what = str(exc) or "the study stopped"
            raise Interrupted(f"{what}; the study's state is in {work}: continue it with --resume") from exc
        raise


def _run(s: StudySettings, state: dict[str, Any], parent: str, limit: int, t0: float, console: Console) -> dict:
    """Data, the expert, both phases of trials, latency, then the report and the parent run's end."""
    from mpc_clone.core.robot import Robot
    from mpc_clone.workflows.study import plan
    from mpc_clone.workflows.study.data import make_datasets
    from mpc_clone.workflows.study.report import write_report
    from mpc_clone.workflows.study.tune_runner import run_trials

    work = s.work_dir
    try:  # the wall time of every segment of a killed, crashed or resumed study adds up in study.json
        data = make_datasets(
            work, _needed_data(s), s.plan_budget, Robot(), s.address, console, s.fidelity_spec(), s.task_spec
        )
        experts = _expert_runs(s, data, parent, console)
        sizes = _train_sizes(data) if "fidelity" in s.parts else {}
        failed: list[str] = []
        for phase, specs in (("phase1", plan.independent(s, data, parent, sizes)), ("phase2", None)):
            if specs is None:
                specs = plan.dependent(s, data, parent)
            console.rule(f"[bold]{phase}: {len(specs)} trials on Ray Tune")
            failed += run_trials(specs, phase, work / "tune", limit, s.resume, console)["_failed"]
        latency = _latency(s, parent, console) if "latency" in s.parts else None
    finally:
        elapsed = state.get("elapsed_s", 0.0) + (time.time() - t0)
        state["elapsed_s"] = elapsed
        state.setdefault("segments_s", []).append(time.time() - t0)
        (work / STATE).write_text(json.dumps(state, indent=2))
    segments = len(state["segments_s"])
    report = write_report(
        s, parent, data, experts, latency, elapsed, failed, console, segments=segments, concurrent=limit
    )
    client = tr.client_for(s.uri)
    out = s.out_dir
    for path in [out / "RESULTS.md", *sorted((out / "figures").glob("*.png"))]:
        if path.is_file():
            tr.retry(client.log_artifact, parent, str(path), "report" if path.suffix == ".md" else "report/figures")
    tr.retry(client.log_metric, parent, "wall_time_s", elapsed)
    tr.retry(client.set_terminated, parent, "FINISHED" if not failed else "FAILED")
    console.print(
        f"study done in {elapsed / 60:.1f} min; report {out / 'RESULTS.md'}; MLflow parent run {parent}"
        f"{f'; {len(failed)} failed trials: {failed}' if failed else ''}"
    )
    return {"parent_run_id": parent, "failed": failed, "elapsed_s": elapsed, "report": report, "settings": s}
