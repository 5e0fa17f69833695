"""Where, when and how the report was made: the machine, the commit, the wall time, the data and the
budget, and what ``--runs 5`` would take on this machine."""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpc_clone.workflows.study.collect import Record

DEFAULT_RUNS = 5  # the study's default --runs (the paper's five runs per config)
# the trials whose number grows with --runs (Tables I-III)
RUN_PROPORTIONAL = ("arch", "loss", "baseline", "track")


def machine() -> str:
    """CPU, cores, RAM, OS and the versions of the libraries the numbers depend on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = next(x for x in Path("/proc/meminfo").read_text().splitlines() if x.startswith("MemTotal"))
        ram = f"{int(mem.split()[1]) / 2**20:.0f} GiB RAM"
    except (OSError, StopIteration):
        ram = "RAM unknown"
    import mlflow
    import ray
    import sklearn
    import torch

    return (
        f"{cpu}, {os.cpu_count()} cores, {ram}; {platform.system()} {platform.release()}; Python"
        f" {platform.python_version()}, torch {torch.__version__}, scikit-learn {sklearn.__version__}, Ray"
        f" {ray.__version__}, MLflow {mlflow.__version__}"
    )


def commit() -> str:
    """The checkout's short commit, marked when the tracked files have local changes."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
        return head.stdout.strip() + (" (with local changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


@dataclass(frozen=True)
class Provenance:
    """What the report's head states (plain values; :func:`header` renders them)."""

    command: str
    commit: str
    machine: str
    elapsed_s: float
    segments: int
    parts: tuple[str, ...]
    runs: int
    quick: bool
    experiment: str
    parent: str
    uri: str
    data: dict[str, str]
    budget: dict[str, Any]
    concurrent: int
    failed: tuple[str, ...] = ()
    task: str = "reach"  # a moving task: the tracking study


def _seconds(recs: list[Record], groups: tuple[str, ...] | None = None) -> float:
    return sum(
        r.get("trial_seconds", 0.0)
        for r in recs
        if (groups is None or r.group in groups) and math.isfinite(r.get("trial_seconds", 0.0))
    )


def header(p: Provenance, recs: list[Record]) -> list[str]:
    """The report's head paragraphs."""
    title = "the paper's study, regenerated" if p.task == "reach" else f"the tracking study, {p.task}"
    head = [
        f"# Results: {title}",
        "",
        f"Written by `{p.command}` (code at commit {p.commit}) on {p.machine}.",
        "",
        f"**Wall time: {p.elapsed_s / 60:.1f} min**"
        + (f" (in {p.segments} segments: the study was resumed {p.segments - 1} times)" if p.segments > 1 else "")
        + f" for parts {', '.join(p.parts)} with {p.runs} runs per config"
        f" ({'quick budget' if p.quick else 'full budget'}); trials on Ray Tune, a local Ray sized to the machine,"
        f" one CPU per trial. MLflow: experiment `{p.experiment}`, parent run `{p.parent}` (every training and"
        f" evaluation is a child run): `mlflow ui --backend-store-uri {p.uri} --host 127.0.0.1`.",
        "",
        "Datasets (generated on Ray, `generate --backend ray`): "
        + ", ".join(f"`{k}` {v}" for k, v in p.data.items())
        + f". Budget: {json.dumps(p.budget)}.",
    ]
    if recs and p.runs < DEFAULT_RUNS:
        scaled = _seconds(recs, RUN_PROPORTIONAL)
        # the extra CPU-minutes spread over the trials that run at once (not the machine's CPUs)
        extra = scaled * (DEFAULT_RUNS / p.runs - 1) / max(1, p.concurrent) / 60
        head += [
            f"Trials took {_seconds(recs) / 60:.0f} CPU-minutes in all. With the default `--runs {DEFAULT_RUNS}`, the"
            f" run-proportional trials ({'Tables I-III' if p.task == 'reach' else 'every trial'}:"
            f" {scaled / 60:.0f} CPU-minutes here) grow by"
            f" {DEFAULT_RUNS}/{p.runs}: about {p.elapsed_s / 60 + extra:.0f} min of wall time on this machine"
            " (measured per-trial times, extrapolated)."
        ]
    if p.failed:
        head += ["", f"**Failed trials ({len(p.failed)}):** {', '.join(p.failed)} (their rows are missing or partial)."]
    return [h for h in head if h]
