"""`generate --backend ray`: Ray tasks write shards whose per-step arrays equal a local run's; resume.
On a local Ray (slow: its start-up and workers) and with the tasks run in this process."""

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


class InProcessRay:
    """The part of Ray that generate_ray uses, run in this process: a task runs when submitted."""

    @staticmethod
    def is_initialized() -> bool:
        return True

    @staticmethod
    def cluster_resources() -> dict:
        return {"CPU": 2.0}

    @staticmethod
    def remote(num_cpus: int = 1):
        return lambda fn: type("Remote", (), {"remote": staticmethod(lambda *args: fn(*args))})

    @staticmethod
    def wait(pending: list, num_returns: int = 1):
        return pending[:num_returns], pending[num_returns:]

    @staticmethod
    def get(done: list) -> list:
        return list(done)

    class util:  # noqa: N801 (the names generate_ray reads to record a shard's node)
        @staticmethod
        def get_node_ip_address() -> str:
            return "127.0.0.1"

    @staticmethod
    def get_runtime_context():
        return type("Context", (), {"get_node_id": staticmethod(lambda: "in-process")})()


@pytest.fixture(params=["in_process", pytest.param("ray", marks=[pytest.mark.slow, pytest.mark.xdist_group("ray")])])
def backend(request, monkeypatch):
    """Ray's tasks in this process (the fast twin), or a local Ray of 2 CPUs (the session's)."""
    if request.param == "in_process":
        import os
        import sys

        from mpc_clone.ray_backend import WORKER_ENV

        monkeypatch.setitem(sys.modules, "ray", InProcessRay)
        saved = {k: os.environ.get(k) for k in WORKER_ENV}  # init_ray sets them for Ray's workers
        yield request.param
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    else:
        request.getfixturevalue("ray_local")
        yield request.param


def test_ray_generation_equals_local_and_resumes(backend, local_file, tmp_path, paper_robot):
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
