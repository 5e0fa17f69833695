"""A moving task's evaluation episodes, drawn once and read back from the cache: the same specs
bit for bit, a key per everything they depend on, a damaged file drawn again."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from mpc_clone.core.episodes import episode_specs
from mpc_clone.core.evaluation.config import EvalConfig, specs_for
from mpc_clone.core.evaluation.references import reference_key
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.robot import Robot
from mpc_clone.core.targets import make_sampler
from mpc_clone.core.task import TaskSpec


def _same(a, b) -> None:
    assert (a.index, a.seed) == (b.index, b.seed)
    np.testing.assert_array_equal(a.q0, b.q0)
    np.testing.assert_array_equal(a.qd0, b.qd0)
    ta, tb = a.target, b.target
    np.testing.assert_array_equal(ta.position, tb.position)
    np.testing.assert_array_equal(ta.ik.q, tb.ik.q)
    assert (ta.ik.converged, ta.ik.residual, ta.ik.iterations) == (tb.ik.converged, tb.ik.residual, tb.ik.iterations)
    assert (ta.draws, ta.rejected, ta.rejected_pairs, ta.step) == (tb.draws, tb.rejected, tb.rejected_pairs, tb.step)
    ra, rb = ta.reference, tb.reference
    for name in ("positions", "joints", "velocities", "accelerations"):
        np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name))
    assert (ra.segments, ra.lead_in, ra.preview) == (rb.segments, rb.lead_in, rb.preview)


def test_moving_references_are_drawn_once_and_read_back_bit_for_bit(tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path))
    robot = Robot()
    cfg = EvalConfig(episodes=3, seed=4, task=TaskSpec.parse("jump"))
    sampler = make_sampler(cfg.sampler, IKSolver(robot, cfg.expert.ik))
    drawn, _ = episode_specs(robot, sampler, cfg.seed, [0, 2], cfg.initial, stream=cfg.stream, task=cfg.task,
                             steps=cfg.steps, dt=cfg.control_period)  # fmt: skip
    first, t_first = specs_for(robot, cfg, [0, 2])
    folder = tmp_path / "references" / reference_key(robot, cfg)
    assert sorted(p.name for p in folder.iterdir()) == ["0.npz", "2.npz"]
    again, t_again = specs_for(robot, cfg, [2, 0])  # read back, in any order
    for a, b in zip(drawn, first, strict=True):
        _same(a, b)
    _same(again[0], drawn[1])
    _same(again[1], drawn[0])
    assert t_again == t_first > 0  # the IK time per target is the time the drawing took
    # a damaged file is drawn again (and rewritten); reach episodes are never kept
    (folder / "2.npz").write_bytes(b"not an npz")
    _same(specs_for(robot, cfg, [2])[0][0], drawn[1])
    assert np.load(folder / "2.npz", allow_pickle=False)["ref_positions"].shape[1] == 3
    specs_for(robot, replace(cfg, task=TaskSpec()), [0, 1])
    assert sorted(p.name for p in (tmp_path / "references").iterdir()) == [folder.name]


def test_the_key_names_everything_a_reference_depends_on():
    robot = Robot()
    cfg = EvalConfig(task=TaskSpec.parse("circle"))
    key = reference_key(robot, cfg)
    assert reference_key(robot, replace(cfg, episodes=7, workers=2)) == key  # not what the episodes are
    for other in (
        replace(cfg, seed=1),
        replace(cfg, protocol="random-start"),
        replace(cfg, task=TaskSpec.parse("circle:radius=0.08")),
        replace(cfg, steps=120),
        replace(cfg, stream=5),
        replace(cfg, sampler="joint"),
    ):
        assert reference_key(robot, other) != key
    assert reference_key(Robot(allow_contact=[("base", "link1")]), cfg) != key
