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
}


def make_datasets(
    work: Path, names: list[str], budget, robot: Robot, address: str | None, console: Console, fidelity_expert=None
):
    """Generate (or complete: always resumable) the datasets ``names`` under ``work/data``; the
    fidelity datasets (``coverage``, ``dart``) with ``fidelity_expert`` (the coverage profile's
    linear expert when ``None``)."""
    paths = {}
    for name in names:
        profile_name, dart, field, seed = DATASETS[name]
        out = work / "data" / name
        profile = replace(PROFILES[profile_name], dart_noise=dart)
        episodes = int(getattr(budget, field))
        expert = fidelity_expert if fidelity_expert is not None and name != "paper" else PROFILE_EXPERTS[profile_name]
        console.print(f"[bold]data[/] {name}: {episodes} {profile_name} episodes{' (DART 1.0)' if dart else ''}")
        run_generate_ray(
            console, robot, out=out, episodes=episodes, seed=seed, resume=out.exists(), profile=profile,
            expert=expert, address=address,
        )  # fmt: skip
        paths[name] = str(out)
    return paths
