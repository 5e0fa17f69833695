"""The study's datasets, generated on Ray (`generate --backend ray`), and that command's output."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from rich.console import Console

from mpc_clone.core.generation import PROFILE_EXPERTS, PROFILES
from mpc_clone.core.robot import Robot
from mpc_clone.ray_backend import RayGenerateResult, generate_ray


def run_generate_ray(console: Console, robot: Robot, **kwargs) -> RayGenerateResult:
    """``generate --backend ray``: shards written by Ray tasks, with a progress bar over shards."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]generate (ray)"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    ) as bar:
        task = bar.add_task("shards", total=None)
        res = generate_ray(robot=robot, on_progress=lambda d, t: bar.update(task, completed=d, total=t), **kwargs)
    console.print(
        f"wrote {res.written} episodes ({res.samples} samples) into {res.shards} shards in {res.path}"
        f"{f', skipped {res.skipped}' if res.skipped else ''}"
        f"{f', {res.skipped_shards} shards were complete already' if res.skipped_shards else ''}"
        f" in {res.elapsed_s:.1f} s: {res.samples_per_s:.0f} samples/s. Read it as one dataset:"
        f" mpc-clone check {res.path}"
    )
    return res


# the study's datasets: name -> (profile, DART noise, episodes field of the budget, seed)
DATASETS = {
    # the paper's own data: q = 0 starts, stop at 2 cm, reached only, bias actuation (N*m labels)
    "paper": ("paper", 0.0, "paper_episodes", 0),
    # fidelity: coverage episodes of the plain expert, and with DART noise (sigma 1, the measured best)
    "coverage": ("coverage", 0.0, "coverage_episodes", 0),
    "dart": ("coverage", 1.0, "coverage_episodes", 0),
}


def make_datasets(work: Path, names: list[str], budget, robot: Robot, address: str | None, console: Console):
    """Generate (or complete: always resumable) the datasets ``names`` under ``work/data``."""
    paths = {}
    for name in names:
        profile_name, dart, field, seed = DATASETS[name]
        out = work / "data" / name
        profile = replace(PROFILES[profile_name], dart_noise=dart)
        episodes = int(getattr(budget, field))
        console.print(f"[bold]data[/] {name}: {episodes} {profile_name} episodes{' (DART 1.0)' if dart else ''}")
        run_generate_ray(
            console, robot, out=out, episodes=episodes, seed=seed, resume=out.exists(), profile=profile,
            expert=PROFILE_EXPERTS[profile_name], address=address,
        )  # fmt: skip
        paths[name] = str(out)
    return paths
