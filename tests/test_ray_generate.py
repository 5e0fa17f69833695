"""`generate --backend ray`: Ray tasks write shards whose per-step arrays equal a local run's; resume."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mpc_clone.core.dataset import iter_episodes, validate
from mpc_clone.core.generation import PROFILES, generate
from mpc_clone.workflows.cli import main

STEP_ARRAYS = ("states", "targets", "actions", "torques", "ee_pos", "valid", "saturated", "q_target")
GEN = ["--episodes", "6", "--seed", "5", "--steps", "30"]


@pytest.fixture(scope="module")
def local_file(tmp_path_factory, paper_robot):
    path = tmp_path_factory.mktemp("local") / "local.h5"
    generate(path, 6, seed=5, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=30))
    return path


def _same(a, b) -> None:
    x = {r.index: r for r in iter_episodes(a)}
    y = {r.index: r for r in iter_episodes(b)}
    assert sorted(x) == sorted(y) == list(range(6))
    for i in x:
        for key in STEP_ARRAYS:
            np.testing.assert_array_equal(getattr(x[i], key), getattr(y[i], key), err_msg=f"episode {i} {key}")


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray of 2 CPUs for this module (the commands reuse a Ray that is already up)."""
    import ray

    from mpc_clone.ray_backend import init_ray

    init_ray(num_cpus=2)
    yield
    ray.shutdown()


def test_ray_generation_equals_local_and_resumes(ray_local, local_file, tmp_path, paper_robot):
    out = tmp_path / "shards"
    assert main(["generate", "--backend", "ray", "--out", str(out), "--tasks", "3", *GEN]) == 0
    assert sorted(p.name for p in out.glob("*.h5")) == [f"shard-{i:04d}-of-0003.h5" for i in range(3)]
    _same(local_file, out)
    assert validate(out).complete and main(["check", str(out)]) == 0
    # an existing shard directory is never overwritten without --resume
    assert main(["generate", "--backend", "ray", "--out", str(out), *GEN]) == 2
    # nor resumed by another run: complete shards of seed 5 are not kept for seed 6
    other = ["--episodes", "6", "--seed", "6", "--steps", "30"]
    assert main(["generate", "--backend", "ray", "--out", str(out), "--resume", *other]) == 2
    # resume: a lost shard is rewritten, a partial one completed, complete ones skipped (the split is kept)
    (out / "shard-0001-of-0003.h5").unlink()
    partial = out / "shard-0002-of-0003.h5"
    partial.unlink()

    class Stop(Exception):
        pass

    def stop(progress):
        raise Stop

    with pytest.raises(Stop):  # killed after its first episode: an incomplete file with one episode
        generate(partial, 6, seed=5, robot=paper_robot, shard=(2, 3), profile=replace(PROFILES["coverage"], steps=30),
                 on_progress=stop)  # fmt: skip
    assert not validate(partial).complete and validate(partial).episodes == 1
    before = (out / "shard-0000-of-0003.h5").stat().st_mtime_ns
    assert main(["generate", "--backend", "ray", "--out", str(out), "--resume", *GEN]) == 0
    assert (out / "shard-0000-of-0003.h5").stat().st_mtime_ns == before
    _same(local_file, out)
    assert validate(out).complete
