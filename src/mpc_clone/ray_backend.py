"""Ray as an execution backend: a local Ray sized to the machine, or an existing cluster.

Not part of the robotics core (``mpc_clone.core`` never imports Ray; tests/test_layers.py holds
it): it builds on the core's generation, and the workflows (``generate --backend ray``, the study)
use it. Ray is imported inside the functions only: importing this module never starts or loads Ray.

:func:`generate_ray` splits the episodes of a run into tasks; task ``i`` writes shard ``i`` of
``N`` with :func:`mpc_clone.core.generation.generate` (``shard=(i, N)``), in the existing file
format, so a shard directory is read like any dataset (``mpc-clone check DIR``). Every task builds
its own expert (CasADi functions and OSQP solvers do not pickle); the driver builds it once first
and lets it decide at the first episode's start, so a bad expert (a user's controller that cannot
be imported, or decides nothing usable) is one error before Ray starts. Episode ``i`` depends only on
``(seed, i)``, so the per-step arrays equal a local run's of the same seed, whatever ``N`` and
however many nodes.
"""

from __future__ import annotations

import os
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpc_clone.core.dataset import resume_mismatch
from mpc_clone.core.errors import InputError
from mpc_clone.core.generation import (
    DEFAULT_PROFILE,
    PROFILES,
    EpisodeMaker,
    GenerateResult,
    generate,
    run_expert,
    run_header,
)
from mpc_clone.core.perturbation import NONE, PerturbationSpec

# what every Ray worker process must see: one BLAS/torch thread per CPU Ray hands out, and Tune
# trials left in the driver's working directory (relative paths stay what they were)
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "RAY_CHDIR_TO_TRIAL_DIR": "0",
    "RAY_DEDUP_LOGS": "0",
}
SHARD_NAME = "shard-{i:04d}-of-{n:04d}.h5"
_SHARD_RE = re.compile(r"^shard-(\d{4})-of-(\d{4})\.h5$")


def init_ray(address: str | None = None, num_cpus: int | None = None) -> dict[str, Any]:
    """Connect to Ray once per process: ``address`` for an existing cluster, else a local Ray with
    ``num_cpus`` (default: this machine's) and no dashboard. Returns the cluster's resources."""
    import ray

    for key, value in WORKER_ENV.items():  # inherited by a local Ray's workers
        os.environ.setdefault(key, value)
    if not ray.is_initialized():
        if address:
            # a cluster's workers do not inherit this process's environment: pass it along
            ray.init(address=address, runtime_env={"env_vars": dict(WORKER_ENV)}, log_to_driver=False)
        else:  # "local": a new Ray of this process, never a cluster that `ray start` left running here
            ray.init(
                address="local",
                num_cpus=num_cpus or os.cpu_count() or 1,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
            )
    return dict(ray.cluster_resources())


def cluster_cpus() -> int:
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def _shard_task(
    out: str, episodes: int, seed: int, robot, shard: tuple[int, int], resume: bool, profile, expert, perturbation=NONE
):
    import ray

    res = generate(
        out, episodes, seed, robot, workers=1, shard=shard, resume=resume, profile=profile, expert=expert,
        perturbation=perturbation,
    )  # fmt: skip
    return {
        "shard": shard[0],
        # the Ray node that wrote it: "<ip> <node id>"
        "node": f"{ray.util.get_node_ip_address()} {ray.get_runtime_context().get_node_id()}",
        "written": res.written,
        "skipped": res.skipped,
        "already_done": res.already_done,
        "samples": res.samples,
        "failures": res.failures,
        "elapsed_s": res.elapsed_s,
        "reasons": res.reasons,
    }


def existing_shards(directory: Path) -> int | None:
    """The shard count ``N`` of the shard files already in ``directory`` (None when there are none)."""
    counts = {int(m.group(2)) for p in directory.glob("shard-*.h5") if (m := _SHARD_RE.match(p.name))}
    if len(counts) > 1:
        raise InputError(f"{directory} holds shards of different splits ({sorted(counts)}): use a fresh --out")
    return counts.pop() if counts else None


def _is_complete(path: Path, header: dict) -> bool:
    """Whether the shard ``path`` is complete; a complete shard of another run is refused (the
    check local ``generate --resume`` makes when it opens a file)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if not f.attrs.get("complete", False):
                return False
            why = resume_mismatch(f.attrs, header)
    except OSError:
        return False
    if why is not None:
        raise InputError(f"cannot resume {path}: {why}")
    return True


@dataclass
class RayGenerateResult(GenerateResult):
    """A local run's result, summed over the shard tasks, and the split."""

    shards: int = 1
    skipped_shards: int = 0  # shard files that were complete already (no task ran)
    nodes: dict[str, list[int]] = field(default_factory=dict)  # "<ip> <node id>" -> the shards its tasks wrote


def generate_ray(
    out: str | Path,
    episodes: int,
    seed: int,
    robot,
    tasks: int | None = None,
    resume: bool = False,
    profile=None,
    expert=None,
    address: str | None = None,
    on_progress=None,
    perturbation: PerturbationSpec = NONE,
) -> RayGenerateResult:
    """Write ``episodes`` expert episodes as ``tasks`` shard files into the directory ``out``.

    Args:
        out: directory of the shards (created; with ``resume``, complete shards are skipped and
            partial ones completed; without it, existing shards are an error).
        episodes: episodes of the whole run.
        seed: run seed.
        robot: the arm.
        tasks: shards (= Ray tasks); default twice the cluster's CPUs, at most ``episodes``; on
            resume the existing split is kept.
        resume: complete an interrupted run.
        profile: episode profile (name or :class:`~mpc_clone.core.generation.Profile`).
        expert: the expert (a spec of any kind, :mod:`mpc_clone.core.experts`), the profile's by default.
        address: Ray cluster address (local Ray when ``None``).
        on_progress: ``(shards done, shards)`` after each finished task.
        perturbation: the plant of each episode (domain randomisation), as in a local run.
    """
    import time

    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    out = Path(out)
    if out.suffix in (".h5", ".hdf5") or (out.exists() and not out.is_dir()):
        raise InputError(f"--backend ray writes a directory of shard files: {out} is a file name, give a directory")
    prof = profile if profile is not None else DEFAULT_PROFILE
    prof = PROFILES[prof] if isinstance(prof, str) else prof
    out.mkdir(parents=True, exist_ok=True)
    have = existing_shards(out)
    if have is not None and not resume:
        raise InputError(f"{out} already holds shard files: use --resume to complete them, or a fresh --out")
    spec = run_expert(prof, expert)
    EpisodeMaker(robot, seed, prof, spec, perturbation).preflight(0)  # the expert and the region, before Ray starts
    init_ray(address)
    import ray

    n = have or max(1, min(episodes, tasks or 2 * cluster_cpus()))
    if tasks and have and tasks != have:
        raise InputError(f"{out} holds a split into {have} shards; --tasks {tasks} differs")
    t0 = time.perf_counter()
    remote = ray.remote(num_cpus=1)(_shard_task)
    refs, skipped_shards = [], 0
    for i in range(n):
        path = out / SHARD_NAME.format(i=i, n=n)
        if path.exists() and _is_complete(path, run_header(robot, prof, spec, seed, episodes, (i, n), perturbation)):
            skipped_shards += 1
            continue
        refs.append(
            remote.remote(str(path.resolve()), episodes, seed, robot, (i, n), path.exists(), prof, expert, perturbation)
        )
    results = []
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        results.extend(ray.get(done))
        if on_progress is not None:
            on_progress(skipped_shards + len(results), n)
    return RayGenerateResult(
        path=out,
        shards=n,
        written=sum(r["written"] for r in results),
        skipped=sum(r["skipped"] for r in results),
        already_done=sum(r["already_done"] for r in results),
        samples=sum(r["samples"] for r in results),
        failures=sum(r["failures"] for r in results),
        elapsed_s=time.perf_counter() - t0,
        reasons=dict(sum((Counter(r["reasons"]) for r in results), Counter())),
        skipped_shards=skipped_shards,
        nodes={n: sorted(r["shard"] for r in results if r["node"] == n) for n in sorted({r["node"] for r in results})},
    )


def ray_mapper(address: str | None = None, actors: int | None = None):
    """A ``mapper(init, initargs, fn, jobs)`` that runs ``fn(job)`` on Ray actors, each of which
    ran ``init(*initargs)`` once (its own policy and expert: solvers do not pickle), and yields the
    outputs in the order of ``jobs``; ``actors`` at most (default: the cluster's CPUs). The local
    worker pool's contract (:func:`mpc_clone.core.certify.run_certify`), on a local Ray or a cluster."""

    def mapper(init, initargs, fn, jobs):
        init_ray(address)
        import ray
        from ray.util import ActorPool

        @ray.remote(num_cpus=1)
        class Worker:
            def __init__(self):
                init(*initargs)

            def run(self, job):
                return fn(job)

        n = max(1, min(len(jobs), actors or cluster_cpus(), cluster_cpus()))
        pool = ActorPool([Worker.remote() for _ in range(n)])
        yield from pool.map(lambda actor, job: actor.run.remote(job), jobs)

    return mapper
