"""Tasks as data (core/task.py) and the linear expert tracking a moving reference with preview."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_clone.core.episodes import EVAL_STREAM, episode_rng, make_episode
from mpc_clone.core.errors import InputError
from mpc_clone.core.expert import ExpertSpec, run_expert_episode
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.mpc import LinearMPC, MPCParams
from mpc_clone.core.targets import REACH_TOL, UnreachableTargetError, make_sampler
from mpc_clone.core.task import REACH, TaskSpec

DT, STEPS = 0.05, 80
TRACKING = ExpertSpec(mpc=MPCParams(discretization="zoh"), offset_free=True)


@pytest.fixture(scope="module")
def sampler(paper_robot):
    return make_sampler("auto", IKSolver(paper_robot, ExpertSpec().ik))


def draw(sampler, text: str, index: int = 0, steps: int = STEPS):
    return TaskSpec.parse(text).reference(sampler, episode_rng(0, index, EVAL_STREAM), steps, DT)


def test_parse_and_record():
    t = TaskSpec.parse("circle:radius=0.05,frequency=0.25,plane=xy")
    assert (t.kind, t.radius, t.frequency, t.plane) == ("circle", 0.05, 0.25, "xy")
    assert TaskSpec.from_dict(t.to_dict()) == t
    assert TaskSpec.parse(None) is REACH and TaskSpec.parse("reach").is_reach
    assert REACH.to_dict() == {"kind": "reach"}
    assert t.fingerprint() != TaskSpec.parse("circle").fingerprint()
    assert t.label == "circle (radius=0.05, frequency=0.25, plane=xy)"
    assert TaskSpec.parse("waypoints:waypoints=4").waypoints == 4


@pytest.mark.parametrize(
    "text, words",
    [
        ("square", "kind must be one of"),
        ("circle:radius", "key=value"),
        ("circle:colour=red", "known key"),
        ("circle:radius=big", "radius must be a number"),
        ("circle:radius=-1", "radius must be a positive"),
        ("jump:jump_at=1.5", "jump_at"),
        ("waypoints:waypoints=1", "waypoints must be a whole number >= 2"),
        ("circle:plane=xw", "plane must be one of"),
    ],
)
def test_bad_task_is_one_error(text, words):
    with pytest.raises(InputError, match=words):
        TaskSpec.parse(text)


def test_same_seed_same_reference(sampler):
    _, a = draw(sampler, "circle:radius=0.05", 3)
    _, b = draw(sampler, "circle:radius=0.05", 3)
    _, c = draw(sampler, "circle:radius=0.05", 4)
    for name, arr in a.to_arrays().items():
        np.testing.assert_array_equal(arr, b.to_arrays()[name])
    assert not np.allclose(a.positions, c.positions)


def test_circle_reference_is_the_circle_and_reachable(paper_robot, sampler):
    task = TaskSpec.parse("circle:radius=0.05,frequency=0.5")
    target, ref = task.reference(sampler, episode_rng(0, 1, EVAL_STREAM), STEPS, DT)
    assert target.reference is ref and np.allclose(target.position, ref.positions[0])
    lead = ref.lead_in
    assert lead == round(task.lead_in / DT)
    moving = ref.positions[lead:]
    centre = (moving.max(axis=0) + moving.min(axis=0)) / 2  # a full turn is in the reference
    np.testing.assert_allclose(np.linalg.norm(moving - centre, axis=1), 0.05, atol=2e-3)
    np.testing.assert_array_equal(ref.positions[:lead], np.repeat(ref.positions[:1], lead, axis=0))
    fk = np.array([paper_robot.fk(q) for q in ref.joints])
    assert np.max(np.linalg.norm(fk - ref.positions, axis=1)) < REACH_TOL
    assert all(paper_robot.within_limits(q) for q in ref.joints)
    assert np.all(ref.velocities[:lead] == 0) and np.abs(ref.velocities[lead + 20]).max() > 0
    assert np.abs(ref.accelerations).max() <= task.accel_limit
    assert len(ref) == STEPS + 32 and ref.preview


def test_spline_respects_its_speed(sampler):
    task = TaskSpec.parse("spline:speed=0.3,accel=0.8")
    _, ref = task.reference(sampler, episode_rng(0, 2, EVAL_STREAM), 150, DT)
    speed = np.linalg.norm(np.diff(ref.positions, axis=0), axis=1) / DT
    assert speed.max() <= 0.3 * 1.05 and speed.max() > 0.05


def test_jump_and_waypoints_are_held_segments(sampler):
    target, jump = draw(sampler, "jump")
    assert jump.segments == (0, STEPS // 2) and not jump.preview
    assert np.allclose(jump.positions[: STEPS // 2], target.position)
    assert not np.allclose(jump.positions[STEPS // 2], target.position)
    # nobody sees a jump coming: a window repeats the current point
    before = STEPS // 2 - 3
    np.testing.assert_array_equal(jump.joint_window(before, 5), np.repeat(jump.joint_window(before, 1), 5, 0))
    _, wp = draw(sampler, "waypoints:waypoints=4")
    assert wp.segments == (0, 20, 40, 60) and not wp.preview
    assert len({tuple(np.round(wp.positions[s], 6)) for s in wp.segments}) == 4


def test_unreachable_task_is_refused_with_reasons(sampler):
    task = TaskSpec.parse("circle:radius=3,max_draws=4")
    with pytest.raises(UnreachableTargetError, match=r"no feasible reference after 4 draws \(refused by ik: 4\)"):
        task.reference(sampler, episode_rng(0, 0, EVAL_STREAM), STEPS, DT)


def test_reach_episodes_are_what_they_were(paper_robot, sampler):
    a = make_episode(paper_robot, sampler, 0, 5, stream=EVAL_STREAM)
    b = make_episode(paper_robot, sampler, 0, 5, stream=EVAL_STREAM, task=REACH, steps=10, dt=0.1)
    assert a.target.reference is None and np.array_equal(a.target.position, b.target.position)


def test_per_step_reference_of_constant_rows_is_the_fixed_reference():
    n, p = 3, MPCParams()
    x0 = np.array([0.1, -0.2, 0.3, 0.0, 0.1, 0.0])
    ref = np.array([0.5, 0.4, -0.3, 0, 0, 0])
    fixed = LinearMPC(n, p).solve(x0, ref)
    seq = LinearMPC(n, p).solve(x0, np.tile(ref, (p.horizon + 1, 1)))
    np.testing.assert_allclose(seq.u, fixed.u, atol=1e-5)
    # a zero feed-forward changes nothing
    np.testing.assert_allclose(LinearMPC(n, p).solve(x0, ref, u_ref=np.zeros((p.horizon, n))).u, fixed.u, atol=1e-9)


def _track_sine(mpc: LinearMPC, preview: bool, feed_forward: bool) -> float:
    """RMSE of a double integrator (exact hold) driven by ``mpc`` along q = sin(t)."""
    p, dt = mpc.params, mpc.params.dt
    t = np.arange(200 + p.horizon + 1) * dt
    q, qd, qdd = np.sin(t), np.cos(t), -np.sin(t)
    x, errs = np.array([0.0, 1.0]), []
    for k in range(200):
        i = np.arange(k, k + p.horizon + 1) if preview else np.full(p.horizon + 1, k)
        u = mpc.solve(x, np.stack([q[i], qd[i]], axis=1), u_ref=qdd[i[:-1], None] if feed_forward else None).u[0]
        x = np.array([x[0] + dt * x[1] + 0.5 * dt * dt * u, x[1] + dt * u])
        errs.append(x[0] - q[k + 1])
    return float(np.sqrt(np.mean(np.square(errs[20:]))))


def test_preview_and_feed_forward_track_a_moving_reference():
    mpc = LinearMPC(1, MPCParams(discretization="zoh"))
    lagging = _track_sine(mpc, preview=False, feed_forward=False)
    previewed = _track_sine(mpc, preview=True, feed_forward=True)
    assert previewed < 1e-3 < lagging / 10


def test_expert_tracks_a_circle_with_preview(paper_robot, sampler):
    robot = paper_robot
    target, ref = draw(sampler, "circle:radius=0.05,frequency=0.25", 0, 100)
    errors = {}
    for name, spec in (("euler", ExpertSpec()), ("tracking", TRACKING)):
        tr = run_expert_episode(spec.make_expert(robot), spec.make_sim(robot), target.position, robot.home.copy(),
                                steps=100, ik=target.ik, reference=ref)  # fmt: skip
        assert len(tr) == 100 and np.array_equal(tr.targets, ref.positions[:100])
        e = np.linalg.norm(tr.targets - tr.ee_pos, axis=1)[ref.lead_in :]
        errors[name] = float(np.sqrt(np.mean(e**2)))
    assert errors["tracking"] < 0.005 and errors["tracking"] < 0.7 * errors["euler"]


def test_an_expert_assuming_a_delay_reads_the_reference_where_its_plan_starts(paper_robot, sampler, monkeypatch):
    """The offset-free expert's MPC starts from the state D periods ahead (the commands in flight):
    its reference window and feed-forward start at step t + D, not t."""
    from mpc_clone.core.task import Reference

    _, ref = draw(sampler, "circle:radius=0.05,frequency=0.25", 0, 20)
    starts = []

    def spy(name: str):
        original = getattr(Reference, name)

        def window(self, t: int, k: int) -> np.ndarray:
            starts.append((name, t))
            return original(self, t, k)

        return window

    for name in ("joint_window", "accel_window"):
        monkeypatch.setattr(Reference, name, spy(name))
    for delay in (0, 2):
        spec = ExpertSpec(mpc=MPCParams(discretization="zoh"), offset_free=True, assumed_delay=delay)
        starts.clear()
        run_expert_episode(spec.make_expert(paper_robot), spec.make_sim(paper_robot), ref.positions[0],
                           paper_robot.home.copy(), steps=5, reference=ref)  # fmt: skip
        assert starts == [(w, t + delay) for t in range(5) for w in ("joint_window", "accel_window")]


def test_labels_at_recorded_states_follow_the_reference(paper_robot, sampler):
    """label_states puts each state at its own control step: the labels of an episode's states are
    the decisions the expert took there (the plain expert: no observer history)."""
    from mpc_clone.core.expert import label_states

    spec = ExpertSpec(mpc=MPCParams(discretization="zoh"))
    target, ref = draw(sampler, "circle:radius=0.05,frequency=0.25", 0, 70)
    expert, sim = spec.make_expert(paper_robot), spec.make_sim(paper_robot)
    home = paper_robot.home.copy()
    tr = run_expert_episode(expert, sim, target.position, home, steps=70, ik=target.ik, reference=ref)
    labels, solved = label_states(expert, sim, target, tr.states)
    assert solved.all()
    np.testing.assert_allclose(labels, tr.actions, atol=1e-4)
