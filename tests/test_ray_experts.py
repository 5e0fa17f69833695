"""`generate --backend ray` with the NMPC and with a user's controller: every Ray task builds the
expert from its spec (by import path for the controller) and writes what a local run writes."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_clone.core.dataset import iter_episodes, validate
from mpc_clone.workflows.cli import main

STEP_ARRAYS = ("states", "actions", "valid", "q_target")


@pytest.fixture(scope="module")
def ray_local():
    import ray

    from mpc_clone.ray_backend import init_ray

    init_ray(num_cpus=2)
    yield
    ray.shutdown()


@pytest.mark.parametrize(
    "expert",
    [
        ["--expert", "tests.test_user_expert:factory", "--expert-option", "kp=20"],
        ["--expert", "nmpc", "--expert-option", "horizon=5", "--expert-option", "degree=1"],
    ],
    ids=["user", "nmpc"],
)
def test_ray_tasks_label_with_the_runs_expert(ray_local, tmp_path, expert):
    gen = ["--episodes", "2", "--seed", "3", "--steps", "6", *expert]
    assert main(["generate", "--out", str(tmp_path / "local.h5"), *gen]) == 0
    assert main(["generate", "--backend", "ray", "--tasks", "2", "--out", str(tmp_path / "shards"), *gen]) == 0
    local, shards = validate(tmp_path / "local.h5"), validate(tmp_path / "shards")
    assert shards.header["expert_params"] == local.header["expert_params"]
    x = {r.index: r for r in iter_episodes(tmp_path / "local.h5")}
    y = {r.index: r for r in iter_episodes(tmp_path / "shards")}
    assert sorted(x) == sorted(y) == [0, 1]
    for i in x:
        for key in STEP_ARRAYS:
            np.testing.assert_array_equal(getattr(x[i], key), getattr(y[i], key), err_msg=f"episode {i} {key}")


def test_a_bad_expert_fails_before_any_ray_task(ray_local, tmp_path, capsys):
    out = tmp_path / "shards"
    argv = ["generate", "--backend", "ray", "--out", str(out), "--episodes", "2", "--seed", "0"]
    assert main([*argv, "--expert", "tests.test_user_expert:wrong_shape"]) == 2
    text = " ".join(capsys.readouterr().out.split())
    assert "expert tests.test_user_expert:wrong_shape: act returned shape (4,), expected (3,)" in text
    assert not list(out.glob("*.h5"))
