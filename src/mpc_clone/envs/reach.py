"""``mpc_clone/Reach-v0``: the evaluator's reaching task as a Gymnasium environment.

One episode is one evaluation episode of :func:`mpc_clone.core.evaluation.evaluate`: the same
target, start and simulation for the same seed, so a policy run here and in ``mpc-clone evaluate``
gives the same per-episode final errors.

Episodes. ``reset(seed=s)`` starts episode 0 of seed ``s`` (its spec from
:func:`mpc_clone.core.evaluation.specs_for`, the evaluation stream of :mod:`mpc_clone.core.episodes`);
each later ``reset()`` without a seed starts the next episode of that seed (1, 2, ...), and
``reset(options={"episode": i})`` starts episode ``i``. The first ``reset()`` without any seed
draws one from the environment's own generator. ``protocol`` is the evaluator's: ``paper``
(start at the robot's home pose at rest) or ``random-start``.

Observation: float64 ``[q (n), qd (n), p_des (3), p_ee (3), q_des (n)]``, 3n + 6 values in SI
units (rad, rad/s, m): the raw arm state, the Cartesian target, the end-effector position and the
episode's IK joint target (IK once per target, as the expert and the joint-goal policies use it).
Every observation mode of the project is a function of it (``cartesian`` = ``[q, qd, p_des]``,
``cartesian_error`` adds ``p_des - p_ee``, ``joint_target`` = ``[q, qd, q_des]``, ``joint_error``
= ``[q, qd, q_des - q]``); :func:`split_observation` names the parts and :class:`PolicyRunner`
builds a project policy's input with the code the evaluator uses. Bounds are infinite (soft joint
limits can be passed, velocities are unbounded), as in Gymnasium's own MuJoCo environments.

Action: float64 ``(n,)`` in the units of a dataset's ``actions`` (what the expert's MPC outputs):
a joint acceleration in rad/s^2 under ``computed_torque`` actuation, a torque beyond gravity and
Coriolis in N*m under ``bias``. The space is the MPC's box ``|u| <= u_max`` (50 by default);
actions are applied as given, exactly as the evaluator applies a controller's output, and the
simulation clamps the resulting joint torque to the actuator limits. One ``step`` holds the action
for one control period (``ExpertSpec.make_sim``: 50 physics substeps of 1 ms on the paper's arm).
:meth:`ReachEnv.expert_action` is the expert's (IK + MPC) action at the current state.

Reward: minus the end-effector error ``|p_des - p_ee|`` in m after the step. The episode is
truncated after ``steps`` steps; it terminates early only when it fails (a non-finite action or an
unstable simulation: the evaluator's failures; the observation and reward are then those before
the failed step and the final error is infinite). ``info`` always has ``episode``, ``seed``,
``step`` and ``error_m``; at the end also ``final_error_m``, ``success`` and ``first_passage``
(tolerance in m as a string -> bool: error after the last step below it, ever below it),
``steps_to_first_entry``, ``failed`` and ``is_success`` (final error below ``success_tolerance``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation.config import TOLERANCES, EvalConfig
from mpc_clone.core.evaluation.rollout import specs_for
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertProtocol, ExpertSpecProtocol
from mpc_clone.core.experts.registry import expert_spec_from_dict
from mpc_clone.core.observation import ObservationBuilder, obs_dim
from mpc_clone.core.robot import DEFAULT_SITE, Robot
from mpc_clone.core.sim import ArmSim

SEED_BOUND = 2**31 - 1  # seeds drawn by an unseeded first reset lie in [0, SEED_BOUND)


def _as_robot(robot: Robot | str | Path | None, site: str) -> Robot:
    if robot is None:
        return Robot(site=site)
    if isinstance(robot, Robot):
        return robot
    if isinstance(robot, (str, Path)):
        return Robot(robot, site=site)
    raise InputError(f"robot must be None (the paper's arm), an MJCF path or a Robot, got {type(robot).__name__}")


def _as_expert(expert: ExpertSpecProtocol | dict | None) -> ExpertSpecProtocol:
    if expert is None:
        return ExpertSpec()
    if isinstance(expert, dict):
        return expert_spec_from_dict(expert)
    if isinstance(expert, ExpertSpecProtocol):
        return expert
    raise InputError(f"expert must be None, an expert spec or its dict, got {type(expert).__name__}")


def observation_names(robot: Robot) -> list[str]:
    """Names of the observation's columns, in order."""
    joints = [j.name for j in robot.joints]
    return (
        [f"q[{j}]" for j in joints]
        + [f"qd[{j}]" for j in joints]
        + ["p_des.x", "p_des.y", "p_des.z", "p_ee.x", "p_ee.y", "p_ee.z"]
        + [f"q_des[{j}]" for j in joints]
    )


def split_observation(obs: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """The parts of an observation ``(3n + 6,)`` (or a batch ``(B, 3n + 6)``) of an ``n``-joint arm:
    ``q``, ``qd``, ``target`` (p_des), ``ee_pos`` (p_ee) and ``q_target`` (q_des), as copies."""
    obs = np.asarray(obs)
    if obs.shape[-1] != 3 * n + 6:
        raise InputError(f"an observation of a {n}-joint arm has {3 * n + 6} values, got shape {obs.shape}")
    cut = np.cumsum([0, n, n, 3, 3, n])
    parts = [obs[..., a:b].copy() for a, b in zip(cut[:-1], cut[1:], strict=True)]
    return dict(zip(("q", "qd", "target", "ee_pos", "q_target"), parts, strict=True))


class ReachEnv(gym.Env):
    """Reach a Cartesian target with a MuJoCo arm (see the module docstring for the spaces).

    Args:
        robot: the arm: ``None`` (the paper's), an MJCF path, or a :class:`~mpc_clone.core.robot.Robot`.
        protocol: ``paper`` (start at home, at rest) or ``random-start``, as ``mpc-clone evaluate``.
        steps: control steps per episode (truncation).
        expert: the plant and expert (a spec of any kind, :mod:`mpc_clone.core.experts`, or its dict; an
            exported policy's is ``core.exported.manifest_expert(manifest)``); the default expert
            when ``None``.
        sampler: target region (``auto``: the paper's cylinder on the paper's arm, joint-space
            sampling elsewhere), as the evaluator's ``EvalConfig.sampler``.
        tolerances: success tolerances in m reported in ``info`` at the end of an episode.
        success_tolerance: the tolerance of ``info["is_success"]`` (the paper's 2 cm by default).
        site: end-effector site when ``robot`` is a path.
        render_mode: only ``None`` (no rendering).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        robot: Robot | str | Path | None = None,
        protocol: str = "paper",
        steps: int = 150,
        expert: ExpertSpecProtocol | dict | None = None,
        sampler: str = "auto",
        tolerances: tuple[float, ...] = TOLERANCES,
        success_tolerance: float = 0.02,
        site: str = DEFAULT_SITE,
        render_mode: str | None = None,
    ):
        if render_mode is not None:
            raise InputError(f"mpc_clone/Reach-v0 renders nothing: render_mode must be None, got {render_mode!r}")
        if not success_tolerance > 0:
            raise InputError(f"success_tolerance must be > 0 m, got {success_tolerance}")
        self.robot = _as_robot(robot, site)
        self.config = EvalConfig(
            episodes=1, steps=int(steps), protocol=protocol, expert=_as_expert(expert), tolerances=tolerances,
            sampler=sampler,
        )  # fmt: skip
        self.success_tolerance = float(success_tolerance)
        self.render_mode = None
        n = self.robot.n
        self.observation_names = observation_names(self.robot)
        self.observation_space = spaces.Box(-np.inf, np.inf, (3 * n + 6,), np.float64)
        u_max = float(self.config.expert.mpc.u_max)
        self.action_space = spaces.Box(-u_max, u_max, (n,), np.float64)
        self.sim: ArmSim | None = None
        self.episode = None  # the EpisodeSpec being run
        self._eval_seed: int | None = None
        self._next = 0
        self._expert: ExpertProtocol | None = None
        self._t = 0
        self._done = True
        self._errors: list[float] = []
        self._obs = np.zeros(3 * n + 6)

    # ------------------------------------------------------------------ helpers
    def _observe(self) -> tuple[np.ndarray, float]:
        sim, spec = self.sim, self.episode
        state, ee = sim.state(), sim.ee_pos()
        # the evaluator's error: the row norm of a (B, 3) batch (bit-identical to its numbers)
        error = float(np.linalg.norm((spec.target.position - ee)[None], axis=1)[0])
        obs = np.concatenate([state, spec.target.position, ee, spec.target.ik.q]).astype(np.float64)
        return obs, error

    def _info(self, error: float) -> dict[str, Any]:
        return {"episode": int(self.episode.index), "seed": int(self._eval_seed), "step": self._t, "error_m": error}

    def _final(self, info: dict[str, Any], failed: str | None) -> None:
        errors = np.array(self._errors)
        final = float(errors[-1]) if failed is None else float("inf")
        first = {}
        for tol in self.config.tolerances:
            inside = np.nonzero(errors < tol)[0]
            first[str(tol)] = int(inside[0]) if len(inside) else None
        info.update(
            final_error_m=final,
            success={str(tol): bool(final < tol) for tol in self.config.tolerances},
            first_passage={k: v is not None for k, v in first.items()},
            steps_to_first_entry=first,
            failed=failed,
            is_success=bool(final < self.success_tolerance),
        )

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"episode"})
        if unknown:
            raise InputError(f"unknown reset options {unknown} (known: 'episode')")
        if seed is not None:
            self._eval_seed, self._next = int(seed), 0
        elif self._eval_seed is None:
            self._eval_seed, self._next = int(self.np_random.integers(0, SEED_BOUND)), 0
        index = int(options.get("episode", self._next))
        if index < 0:
            raise InputError(f"episode must be >= 0, got {index}")
        self._next = index + 1
        cfg = self.config
        specs, _ = specs_for(self.robot, replace(cfg, seed=self._eval_seed), [index])
        self.episode = spec = specs[0]
        self.sim = cfg.expert.make_sim(self.robot)  # a fresh simulation per episode, as the evaluator's
        self.sim.reset(spec.q0, spec.qd0)
        if self._expert is not None:
            self._expert.reset(spec.target)
        self._t, self._done = 0, False
        self._obs, error = self._observe()
        self._errors = [error]
        info = self._info(error)
        info.update(target=spec.target.position.copy(), q_target=spec.target.ik.q.copy(), q0=spec.q0.copy())
        return self._obs.copy(), info

    def step(self, action):
        if self._done:
            raise RuntimeError("the episode is over (truncated or failed): call reset() first")
        u = np.asarray(action, dtype=float)
        if u.shape != (self.robot.n,):
            raise InputError(f"an action of this {self.robot.n}-joint arm has shape ({self.robot.n},), got {u.shape}")
        failed, saturated = None, 0
        if not np.all(np.isfinite(u)):
            failed = f"non-finite action at step {self._t}"
        else:
            result = self.sim.step(u)
            saturated = int(result.saturated)
            if result.unstable:
                failed = f"unstable simulation at step {self._t}"
        self._t += 1
        if failed is None:
            self._obs, error = self._observe()
            self._errors.append(error)
        else:
            error = self._errors[-1]  # the last finite state: observation and reward before the failure
        terminated = failed is not None
        truncated = not terminated and self._t >= self.config.steps
        info = self._info(error)
        info["saturated"] = saturated
        if terminated or truncated:
            self._done = True
            self._final(info, failed)
        return self._obs.copy(), -error, terminated, truncated, info

    # ------------------------------------------------------------------ the expert
    def expert_action(self) -> np.ndarray:
        """The expert's action (any kind; the linear one: IK once per target, MPC now) at the current
        state, in action units; the same decision :class:`~mpc_clone.core.evaluation.ExpertController`
        takes in ``evaluate``."""
        if self.sim is None or self._done:
            raise RuntimeError("no episode is running: call reset() first")
        if self._expert is None:
            self._expert = self.config.expert.make_expert(self.robot)
            self._expert.reset(self.episode.target)
        return self._expert.act(self.sim).u.copy()


class PolicyRunner:
    """A project policy on this environment's observations, its input built by the evaluator's code.

    Args:
        policy: anything the evaluator runs as a policy: ``observation`` (mode), ``window``,
            ``__call__(obs (B, d)) -> (B, n)``, optional ``reset(batch_size)`` and ``input_dim``
            (an exported policy from ``core.exported.load_exported``, a checkpoint's policy).
        n: the arm's joint count.

    Call :meth:`reset` with the observation ``env.reset()`` returns, then the runner with each
    observation; it returns the action ``(n,)``.
    """

    def __init__(self, policy: Any, n: int):
        self.policy, self.n = policy, int(n)
        window = int(getattr(policy, "window", 1) or 1)
        # the observer mode: the policy's observer, fed with the action this runner returned last
        # (what the environment executes), as the expert's is with the simulation's last command
        self._builder = ObservationBuilder(str(policy.observation), window, getattr(policy, "observer", None))
        self._last: np.ndarray | None = None
        expected = getattr(policy, "input_dim", None)
        d = obs_dim(str(policy.observation), self.n, window)
        if expected is not None and int(expected) != d:
            raise InputError(
                f"the policy takes {expected} inputs but a {self.n}-joint arm in {policy.observation!r} mode gives {d}:"
                " is the environment's robot the arm the policy was trained on?"
            )

    def reset(self, obs: np.ndarray) -> None:
        parts = split_observation(obs, self.n)
        self._builder.reset(parts["target"][None], parts["q_target"][None])
        self._last = None
        if callable(getattr(self.policy, "reset", None)):
            self.policy.reset(1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        parts = split_observation(obs, self.n)
        x = self._builder(np.concatenate([parts["q"], parts["qd"]])[None], parts["ee_pos"][None], None, [self._last])
        with np.errstate(all="ignore"):
            self._last = np.asarray(self.policy(x), dtype=float).reshape(self.n)
        return self._last.copy()
