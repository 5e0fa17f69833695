"""The study's datasets, generated on Ray as `generate --backend ray` does."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from rich.console import Console

from mpc_clone.core.generation import PROFILE_EXPERTS, PROFILES
from mpc_clone.core.robot import Robot
from mpc_clone.workflows.generate import run_generate_ray

# the study's datasets: name -> (profile, DART noise, episodes field of the budget, seed)
DATASETS = {
    # the paper's own data: q = 0 starts, stop at 2 cm, reached only, bias actuation (N*m labels)
    "paper": ("paper", 0.0, "paper_episodes", 0),
    # fidelity: coverage episodes of the plain expert, and with DART noise (sigma 1, the measured best)
    "coverage": ("coverage", 0.0, "coverage_episodes", 0),
    "dart": ("coverage", 1.0, "coverage_episodes", 0),
    # tracking (``--task``): the task's references, the tracking expert, DART sigma 1 (README "Moving references")
    "track": ("coverage", 1.0, "track_episodes", 0),
}


def tracking_expert():
    """The expert of a moving task's data: the linear MPC with the exact hold and stiffer weights
    (the demo's ``TRACKING_EXPERT``: Euler lags a moving reference)."""
    from mpc_clone.core.experts.registry import expert_spec
    from mpc_clone.workflows.demo import TRACKING_EXPERT

    return expert_spec("linear", TRACKING_EXPERT, linear=PROFILE_EXPERTS["coverage"])


def dataset_plan(name: str, budget, fidelity_expert=None, task=None):
    """The profile, episodes, seed and expert of the study's dataset ``name``: the fidelity
    datasets (``coverage``, ``dart``) with ``fidelity_expert`` (the coverage profile's linear expert
    when ``None``), ``track`` on ``task`` with :func:`tracking_expert`."""
    profile_name, dart, field, seed = DATASETS[name]
    profile = replace(PROFILES[profile_name], dart_noise=dart)
    expert = PROFILE_EXPERTS[profile_name]
    if name == "track":
        profile, expert = replace(profile, task=task), tracking_expert()
    elif fidelity_expert is not None and name != "paper":
        expert = fidelity_expert
    return profile, int(getattr(budget, field)), seed, expert


def make_datasets(
    work: Path, names: list[str], budget, robot: Robot, address: str | None, console: Console, fidelity_expert=None,
    task=None,
):  # fmt: skip
    """Generate (or complete: always resumable) the datasets ``names`` under ``work/data``
    (:func:`dataset_plan`)."""
    paths = {}
    for name in names:
        out = work / "data" / name
        profile, episodes, seed, expert = dataset_plan(name, budget, fidelity_expert, task)
        what = (f" ({profile.task.label})" if name == "track" else "") + (" (DART 1.0)" if profile.dart_noise else "")
        console.print(f"[bold]data[/] {name}: {episodes} {profile.name} episodes{what}")
        run_generate_ray(
            console, robot, out=out, episodes=episodes, seed=seed, resume=out.exists(), profile=profile,
            expert=expert, address=address,
        )  # fmt: skip
        paths[name] = str(out)
    return paths
