"""The expert protocol: every kind built from its spec, rebuilt from its record, reset per episode,
one clear error for a user's controller that cannot be imported or decides something unusable."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from mpc_clone.core.episodes import make_episode
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertError, ExpertProtocol, ExpertSpecProtocol, joint_goal, preflight, target_of
from mpc_clone.core.experts.episode import label_states, run_expert_episode
from mpc_clone.core.experts.registry import (
    describe,
    expert_spec,
    expert_spec_from_dict,
    expert_spec_from_header,
    parse_options,
)
from mpc_clone.core.experts.user import UserExpertSpec
from mpc_clone.core.ik import IKSolver
from mpc_clone.core.mpc import MPCParams, cost_weights
from mpc_clone.core.nmpc import NMPCParams
from mpc_clone.core.nmpc_expert import NMPCExpertSpec
from mpc_clone.core.targets import make_sampler

HERE = "tests.test_expert_protocol"


# ---------------------------------------------------------------------- controllers of this file
class Hold:
    """Zero acceleration: the arm keeps its velocity (a legal, if useless, expert)."""

    def __init__(self, robot, gain: float = 0.0):
        self.n, self.gain, self.resets = robot.n, float(gain), 0

    def reset(self, target):
        self.resets += 1
        self.q = np.asarray(target.ik.q)

    def act(self, sim):
        x = sim.state()
        return self.gain * (self.q - x[: self.n]) - 2.0 * np.sqrt(self.gain) * x[self.n :]


def make_hold(robot, gain: float = 0.0):
    return Hold(robot, gain)


def make_short(robot):
    class Short(Hold):
        def act(self, sim):
            return np.zeros(self.n - 1)

    return Short(robot)


def make_nan(robot):
    class NaN(Hold):
        def act(self, sim):
            return np.full(self.n, np.nan)

    return NaN(robot)


def make_broken(robot):
    raise RuntimeError("no gains configured")


def make_actless(robot):
    return object()


class Counted(Hold):
    acts = 0

    def act(self, sim):
        Counted.acts += 1
        return super().act(sim)


def make_counted(robot):
    return Counted(robot, 4.0)


class Costed(Hold):
    def stage_cost(self, x, ee, u, target):
        return float(np.sum((ee - target.position) ** 2))

    def terminal_cost(self, x, ee, target):
        return 10.0


def make_costed(robot):
    return Costed(robot, 4.0)


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def episode(paper_robot):
    return make_episode(paper_robot, make_sampler("auto", IKSolver(paper_robot)), seed=0, index=2, stream=1)


# ---------------------------------------------------------------------- the linear expert, unchanged
def test_the_linear_experts_record_and_fingerprint_are_what_they_were():
    """Dataset headers, the expert cache and checkpoints written before the protocol still match."""
    spec = ExpertSpec()
    assert "kind" not in spec.to_dict() and spec.kind == "linear"
    assert spec.fingerprint() == "9b870f2d552b85a3"
    assert ExpertSpec(actuation="bias", torque_constraint=False).fingerprint() == "211829bb84ad8666"
    assert expert_spec_from_dict(spec.to_dict()) == spec
    assert expert_spec_from_dict({"kind": "linear", **spec.to_dict()}) == spec
    with pytest.raises(ExpertError, match="unknown expert kind"):
        expert_spec_from_dict({"kind": "quantum"})


def test_reset_aims_the_linear_expert_at_the_ik_answer(paper_robot, episode):
    spec = ExpertSpec()
    a, b = spec.make_expert(paper_robot), spec.make_expert(paper_robot)
    sim = spec.make_sim(paper_robot)
    a.reset(episode.target)
    b.set_joint_target(episode.target.ik.q)
    sim.reset(episode.q0, episode.qd0)
    assert np.array_equal(a.act(sim).u, b.act(sim).u)


def test_the_linear_cost_is_the_mpcs_joint_space_objective(paper_robot, episode):
    cost = ExpertSpec().closed_loop_cost(paper_robot)
    q, r, qn = cost_weights(paper_robot.n, MPCParams())
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=6), rng.normal(size=3)
    dx = x - np.concatenate([episode.target.ik.q, np.zeros(3)])
    assert cost.stage(x, None, u, episode.target) == pytest.approx(dx @ q @ dx + u @ r @ u, rel=1e-12)
    assert cost.terminal(x, None, episode.target) == pytest.approx(dx @ qn @ dx, rel=1e-12)


# ---------------------------------------------------------------------- the NMPC
def test_the_nmpc_cost_is_its_own_stage_and_terminal_cost(paper_robot, episode):
    """The closed-loop cost in NumPy equals the CasADi stage and terminal costs the NMPC minimises."""
    from mpc_clone.core.dynamics import ArmDynamics
    from mpc_clone.core.nmpc_ocp import transcribe

    params = NMPCParams(horizon=2, posture_weight=3.0)
    ocp = transcribe(paper_robot, ArmDynamics(paper_robot), params)
    cost = NMPCExpertSpec(nmpc=params).closed_loop_cost(paper_robot)
    rng = np.random.default_rng(1)
    p = episode.target.position
    for _ in range(5):
        x, u = np.concatenate([rng.uniform(-1, 1, 3), rng.normal(size=3)]), rng.normal(size=3)
        ee = paper_robot.fk(x[:3])
        stage = float(ocp.stage_cost(x, u, p, episode.target.ik.q))  # the goal-posture term included
        assert cost.stage(x, ee, u, episode.target) == pytest.approx(stage, rel=1e-9)
        assert cost.terminal(x, ee, episode.target) == pytest.approx(float(ocp.terminal_cost(x, p)), rel=1e-9)


def test_the_nmpc_from_the_flag_and_from_its_header(paper_robot):
    spec = expert_spec("nmpc", {"horizon": 6, "solver": "sqp", "control_period": 0.04}, actuation="computed_torque")
    assert isinstance(spec, NMPCExpertSpec) and isinstance(spec, ExpertSpecProtocol)
    assert (spec.nmpc.horizon, spec.nmpc.solver, spec.nmpc.dt, spec.actuation) == (6, "sqp", 0.04, "computed_torque")
    header = {"expert_params": spec.to_json(), "actuation": spec.actuation, "control_period": spec.control_period}
    assert expert_spec_from_header(header) == spec
    with pytest.raises(ExpertError, match="actuation"):
        expert_spec_from_header({**header, "actuation": "bias"})
    with pytest.raises(ExpertError, match="'horizont'.*no such setting"):
        expert_spec("nmpc", {"horizont": 6})
    with pytest.raises(ExpertError, match="solver"):
        expert_spec("nmpc", {"solver": "snopt"})
    assert describe(spec)["kind"] == "nmpc" and describe(spec)["fingerprint"] == spec.fingerprint()


def test_linear_flag_options_reach_the_spec_and_its_parts():
    spec = expert_spec("linear", {"horizon": 10, "torque_margin": 0.2, "q_weight": [100, 10], "tol": 1e-5})
    assert (spec.mpc.horizon, spec.torque_margin, spec.mpc.q_weight, spec.ik.tol) == (10, 0.2, (100, 10), 1e-5)
    assert expert_spec("linear", actuation="bias") == ExpertSpec(actuation="bias")


def test_the_nmpc_aims_at_the_cartesian_position(paper_robot, episode):
    spec = NMPCExpertSpec(nmpc=NMPCParams(horizon=4, degree=1))
    expert = spec.make_expert(paper_robot)
    assert isinstance(expert, ExpertProtocol)
    dec = preflight(spec, paper_robot, episode, expert=expert)
    assert dec.solved and np.array_equal(expert.p_des, episode.target.position)


# ---------------------------------------------------------------------- a user's controller
def test_a_users_controller_by_import_path(paper_robot, episode):
    spec = expert_spec(f"{HERE}:make_hold", parse_options('{"gain": 2}', ["gain=9"]))
    assert isinstance(spec, UserExpertSpec) and spec.options == {"gain": 9}
    record = spec.to_dict()
    assert record["kind"] == "user" and len(record["source_sha256"]) == 64
    assert expert_spec_from_dict(json.loads(spec.to_json())) == spec
    assert replace(spec, options={"gain": 8}).fingerprint() != spec.fingerprint()
    expert = spec.make_expert(paper_robot)
    traj = run_expert_episode(expert, spec.make_sim(paper_robot), episode.target.position, episode.q0,
                              steps=100, ik=episode.target.ik)  # fmt: skip
    assert expert.inner.resets == 1 and traj.solved.all() and traj.final_error < 0.01
    assert np.all(traj.solve_time_s > 0)  # a plain array is timed by the protocol
    # the linear MPC's objective unless the controller states its own
    assert spec.closed_loop_cost(paper_robot).name.startswith("linear MPC")
    own = expert_spec(f"{HERE}:make_costed").closed_loop_cost(paper_robot)
    assert own.terminal(None, np.zeros(3), episode.target) == 10.0


def test_a_users_controller_from_a_file(tmp_path, paper_robot, episode):
    file = tmp_path / "mine.py"
    file.write_text("import numpy as np\n\ndef make(robot, k=1.0):\n    return Ctl(robot.n, k)\n\n"
                    "class Ctl:\n    def __init__(self, n, k):\n        self.n, self.k = n, k\n"
                    "    def act(self, sim):\n        return -self.k * sim.state()[self.n:]\n")  # fmt: skip
    spec = expert_spec(f"{file}:make", {"k": 3.0})
    assert spec.path == f"{file.resolve()}:make"
    labels, solved = label_states(spec.make_expert(paper_robot), spec.make_sim(paper_robot),
                                  episode.target, np.array([[0, 0, 0, 1.0, -2.0, 0.5]]))  # fmt: skip
    np.testing.assert_allclose(labels, [[-3.0, 6.0, -1.5]])
    assert solved.all()
    file.write_text(file.read_text() + "# changed\n")
    with pytest.raises(ExpertError, match="source file changed"):
        expert_spec_from_dict(spec.to_dict())


@pytest.mark.parametrize(
    "path,match",
    [
        ("tests.no_such_module:make", r"expert tests\.no_such_module:make: cannot import"),
        (f"{HERE}:make_nothing", "has no attribute 'make_nothing'"),
        (f"{HERE}:HERE", "not a callable factory"),
        ("no/such/file.py:make", "no such file"),
        ("justaword", "not 'linear', 'nmpc' or an import path"),
    ],
)
def test_a_wrong_import_path_is_one_error_naming_it(path, match):
    with pytest.raises(ExpertError, match=match):
        expert_spec(path)


@pytest.mark.parametrize(
    "factory,match",
    [
        ("make_short", r"returned shape \(2,\), expected \(3,\)"),
        ("make_nan", "non-finite action"),
        ("make_broken", "the factory raised RuntimeError: no gains configured"),
        ("make_actless", "without act"),
    ],
)
def test_an_unusable_controller_fails_its_preflight_naming_it(paper_robot, episode, factory, match):
    spec = expert_spec(f"{HERE}:{factory}")
    with pytest.raises(ExpertError, match=rf"expert {HERE}:{factory}: .*{match}"):
        preflight(spec, paper_robot, episode)


def test_bad_options_are_one_error_naming_the_flag():
    with pytest.raises(ExpertError, match="--expert-options"):
        parse_options("[1, 2]")
    with pytest.raises(ExpertError, match="--expert-option 'gain'"):
        parse_options(None, ["gain"])
    assert parse_options(None, ["name=pd", "k=2", "on=true"]) == {"name": "pd", "k": 2, "on": True}


def test_a_joint_goal_and_a_recorded_target(paper_robot, episode):
    q = episode.target.ik.q
    goal = joint_goal(paper_robot, q)
    np.testing.assert_allclose(goal.position, paper_robot.fk(q))
    rec = target_of(episode.target.position, q, converged=True, residual=1e-5)
    assert rec.ik.residual == 1e-5 and np.array_equal(rec.ik.q, q)


def test_the_rollouts_of_a_slow_expert_are_computed_once(paper_robot, tmp_path, monkeypatch):
    """The states the latency and parity checks replay: only the missing episodes are run."""
    from mpc_clone.core.evaluation.config import EvalConfig
    from mpc_clone.core.evaluation.latency import expert_states

    monkeypatch.setenv("MPC_CLONE_CACHE", str(tmp_path))
    cfg = EvalConfig(episodes=1, steps=5, seed=1000, expert=expert_spec(f"{HERE}:make_counted"))
    Counted.acts = 0
    first = expert_states(paper_robot, cfg, 10)
    assert Counted.acts == 10 and len(first) == 2
    more = expert_states(paper_robot, cfg, 15)
    assert Counted.acts == 15 and len(more) == 3  # one more episode run, two read back
    for (a, xa, pa), (b, xb, pb) in zip(first, more, strict=False):
        assert a.index == b.index and np.array_equal(xa, xb) and np.array_equal(pa, pb)
    assert len(list(tmp_path.glob("states-*.npz"))) == 1
    expert_states(paper_robot, replace(cfg, expert=ExpertSpec()), 5)  # the linear expert's: kept too
    assert len(list(tmp_path.glob("states-*.npz"))) == 2
