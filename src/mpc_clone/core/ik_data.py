"""IK solutions of sampled targets: the training data of a learned IK (Cartesian-goal policies).

Target ``i`` of a seed comes from the arm's target sampler with its own random stream, so the
same seed gives the same pairs with any number of workers, and the pairs never replay the
evaluation targets. Every target is kept only as the samplers keep them (IK converged within the
joint limits, collision-free), and its joint solution is the one the expert would use.
"""

from __future__ import annotations

import numpy as np

from mpc_clone.core.episodes import episode_rng
from mpc_clone.core.ik import IKParams, IKSolver
from mpc_clone.core.parallel import make_pool
from mpc_clone.core.robot import Robot
from mpc_clone.core.targets import make_sampler

IK_STREAM = 5  # random stream of IK-training targets (beside those of mpc_clone.core.episodes)

_W: dict = {}


def _init(robot: Robot, region: str, params: IKParams) -> None:
    _W["sampler"] = make_sampler(region, IKSolver(robot, params))


def _sample(job: tuple[int, list[int]]) -> tuple[np.ndarray, np.ndarray, int]:
    seed, indices = job
    sampler = _W["sampler"]
    p, q, draws = [], [], 0
    for i in indices:
        t = sampler.sample(episode_rng(seed, i, IK_STREAM))
        p.append(t.position)
        q.append(t.ik.q)
        draws += int(getattr(t, "draws", 1))
    return np.array(p), np.array(q), draws


def ik_pairs(
    robot: Robot, count: int, seed: int = 0, region: str = "auto", params: IKParams | None = None, workers: int = 1
) -> tuple[np.ndarray, np.ndarray, int]:
    """``(targets (N, 3), joint solutions (N, n), IK solves spent)`` for ``count`` targets."""
    params = params or IKParams()
    chunks = [list(range(s, min(s + 500, count))) for s in range(0, count, 500)]
    if workers <= 1:
        _init(robot, region, params)
        parts = [_sample((seed, c)) for c in chunks]
    else:
        with make_pool(workers, _init, (robot, region, params)) as pool:
            parts = pool.map(_sample, [(seed, c) for c in chunks])
    return np.concatenate([p for p, _, _ in parts]), np.concatenate([q for _, q, _ in parts]), sum(d for *_, d in parts)
