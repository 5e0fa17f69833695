"""Relabelled state noise: perturbed demonstration states labelled by the expert at those states."""

import numpy as np
import pytest

from mpc_clone.core.dataset import iter_episodes, validate
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.relabel import RelabelConfig, relabel


def test_copies_are_perturbed_labelled_at_the_new_state_and_deterministic(tiny_dataset, tmp_path, paper_robot):
    cfg = RelabelConfig(q_noise=0.05, qd_noise=0.1, copies=2, seed=3)
    res = relabel(tiny_dataset, tmp_path / "a.h5", cfg)
    assert res.written == 40 and res.labels == 40 * 30
    source = {r.key: r for r in iter_episodes(tiny_dataset)}
    copies = list(iter_episodes(tmp_path / "a.h5"))
    assert {r.key[1] for r in copies} == {1, 2} and len({r.key for r in copies}) == 40
    spec = ExpertSpec()
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    for rec in copies[:3]:
        src = source[("expert", 0, rec.key[2], rec.key[3])]
        dq = rec.states[:, :3] - src.states[:, :3]
        assert 0.02 < dq.std() < 0.08 and paper_robot.within_limits(rec.states[:, :3].max(0))
        expert.set_joint_target(rec.q_target)
        for t in (0, 7, 29):  # the label is the expert's action at the perturbed state
            sim.reset(rec.states[t, :3].astype(float), rec.states[t, 3:].astype(float))
            expert.set_joint_target(rec.q_target)
            np.testing.assert_allclose(rec.actions[t], expert.act(sim).u, atol=2e-3)
        np.testing.assert_allclose(rec.ee_pos[5], paper_robot.fk(rec.states[5, :3].astype(float)), atol=1e-6)
    relabel(tiny_dataset, tmp_path / "b.h5", RelabelConfig(q_noise=0.05, qd_noise=0.1, copies=2, seed=3, workers=2))
    b = {r.key: r for r in iter_episodes(tmp_path / "b.h5")}
    for rec in copies:
        np.testing.assert_array_equal(rec.states, b[rec.key].states)
        np.testing.assert_array_equal(rec.actions, b[rec.key].actions)
    info = validate([tiny_dataset, tmp_path / "a.h5"])
    assert info.origins == {"expert": 20, "relabel": 40}


@pytest.mark.parametrize(
    "kwargs, message",
    [({"q_noise": 0.0, "qd_noise": 0.0}, "not all zero"), ({"copies": 0}, "--copies"), ({"q_noise": -1}, ">= 0")],
)
def test_bad_relabel_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RelabelConfig(**kwargs)
