"""The controller protocol of the evaluator, and the controllers the core provides.

Everything the evaluator runs is a :class:`Controller`: ``reset(episodes)`` at the start of a
batch of episodes, then ``act(step) -> actions (B, n)`` once per control step, in the units of
the dataset's ``actions`` (what the expert's MPC outputs). The expert, a checkpoint, an exported
file, a scikit-learn model and DAgger's beta-mixture all go through it.

A *policy* needs less: ``observation`` (mode), ``window``, ``__call__(obs (B, d)) -> (B, n)`` and
optionally ``reset(batch_size)`` and ``input_dim``. :func:`as_controller` wraps one in a
:class:`PolicyController`, which builds its observation with :mod:`mpc_clone.core.observation`,
the code the training views use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mpc_clone.core.episodes import MIXTURE_STREAM, EpisodeSpec, episode_rng
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertProtocol, ExpertSpecProtocol
from mpc_clone.core.observation import ObservationBuilder, obs_dim
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ArmSim


@dataclass
class StepBatch:
    """What a controller sees at one control step of a batch of ``B`` episodes."""

    states: np.ndarray  # (B, 2n) [q, qd] of the arm joints
    ee_pos: np.ndarray  # (B, 3) end-effector positions
    sims: Sequence[ArmSim]  # the simulations (the expert reads M(q) and the bias torque there)
    active: np.ndarray  # (B,) bool: False once an episode has failed


@runtime_checkable
class Controller(Protocol):
    name: str
    observation: str | None  # the policy's observation mode; None for the expert

    def reset(self, episodes: Sequence[EpisodeSpec]) -> None: ...

    def act(self, step: StepBatch) -> np.ndarray: ...


class ExpertController:
    """Any expert (its spec's kind: linear, NMPC, a user's): one expert, with whatever it keeps
    between decisions (an MPC's warm start), per episode of a batch, reset with the episode's target.

    Args:
        robot: the arm.
        spec: the expert; it must describe the plant the evaluation runs (``cfg.expert``):
            use :func:`expert_factory`.
    """

    observation = None

    def __init__(self, robot: Robot, spec: ExpertSpecProtocol | None = None):
        self.robot = robot
        self.spec = spec or ExpertSpec()
        self.name = "expert"
        self._experts: list[ExpertProtocol] = []
        # an expert with an observer must decide at every step for its estimate to follow the loop
        observer = getattr(self.spec, "observer_params", None)
        self.follows_loop = callable(observer) and observer() is not None

    def reset(self, episodes: Sequence[EpisodeSpec]) -> None:
        while len(self._experts) < len(episodes):
            self._experts.append(self.spec.make_expert(self.robot))
        for expert, spec in zip(self._experts, episodes, strict=False):
            expert.reset(spec.target)

    def act(self, step: StepBatch) -> np.ndarray:
        out = np.zeros((len(step.sims), self.robot.n))
        for b, sim in enumerate(step.sims):
            if step.active[b]:
                out[b] = self._experts[b].act(sim).u
        return out


def expert_factory(spec: ExpertSpecProtocol):
    """Picklable factory ``robot -> ExpertController`` for ``spec``."""
    from functools import partial

    return partial(ExpertController, spec=spec)


class PolicyController:
    """A policy function as a controller: observations built from the raw state by the core.

    Args:
        policy: ``observation``, ``window``, ``__call__(obs) -> actions``, optional
            ``reset(batch_size)``, ``input_dim``, ``name`` and ``observer`` (the observer mode's
            ``{gain, delay, dt}``, which its checkpoint or manifest records).
        robot: the arm (its joint count must fit the policy's input size).
    """

    def __init__(self, policy: Any, robot: Robot):
        self.policy = policy
        self.observation = str(policy.observation)
        self.window = int(getattr(policy, "window", 1) or 1)
        self.name = str(getattr(policy, "name", type(policy).__name__))
        self.n = robot.n
        self._builder = ObservationBuilder(self.observation, self.window, getattr(policy, "observer", None))
        expected = getattr(policy, "input_dim", None)
        d = obs_dim(self.observation, robot.n, self.window)
        if expected is not None and int(expected) != d:
            raise ValueError(
                f"the policy takes {expected} inputs but a {robot.n}-joint arm in {self.observation!r} mode gives"
                f" {d}: is --robot the arm the policy was trained on?"
            )
        self._reset = getattr(policy, "reset", None)
        self.action_bounds = getattr(policy, "action_bounds", None)  # (low, high) of its output clamp

    def reset(self, episodes: Sequence[EpisodeSpec]) -> None:
        self._builder.reset(
            np.array([s.target.position for s in episodes]),
            np.array([s.target.ik.q for s in episodes]),
            [s.target.reference for s in episodes],  # a moving task's (the track modes read it)
        )
        if callable(self._reset):
            self._reset(len(episodes))

    def observe(self, step: StepBatch) -> np.ndarray:
        """The observation batch ``(B, d)`` the policy gets at this step (the track modes read each
        episode's reference at its simulation's control step, the observer mode's observers the
        command each simulation executed last, as the expert does)."""
        steps = np.array([getattr(sim, "step_index", 0) for sim in step.sims], dtype=np.int64)
        whole = len(steps) == len(step.states)
        executed = [getattr(sim, "last_command", None) for sim in step.sims] if whole else None
        return self._builder(step.states, step.ee_pos, steps if whole else None, executed)

    def act(self, step: StepBatch) -> np.ndarray:
        obs = self.observe(step)
        with np.errstate(all="ignore"):  # a failed episode's NaN state must not warn or stop the batch
            return np.asarray(self.policy(obs), dtype=float).reshape(len(obs), self.n)


def as_controller(obj: Any, robot: Robot) -> Controller:
    """``obj`` itself when it speaks the controller protocol, else a :class:`PolicyController`."""
    return obj if callable(getattr(obj, "act", None)) else PolicyController(obj, robot)


class MixtureController:
    """DAgger's beta-mixture: at every step each episode executes the expert's action with
    probability ``beta``, else the policy's. The draws depend on (seed, episode index) only.

    Args:
        expert: the expert controller (its spec is the plant's).
        policy: the learner.
        beta: probability of executing the expert's action.
        seed: seed of the draws.
    """

    def __init__(self, expert: Controller, policy: Controller, beta: float, seed: int = 0):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {beta}")
        self.expert, self.policy, self.beta, self.seed = expert, policy, float(beta), int(seed)
        self.observation = policy.observation
        # an expert with an observer decides at every step, so its estimate follows the loop (the
        # steps the policy executes included); any other is asked only where its action is executed
        self._every_step = bool(getattr(expert, "follows_loop", False))
        self.name = f"mixture(beta={beta:g}, {policy.name})"
        self._rngs: list[np.random.Generator] = []

    def reset(self, episodes: Sequence[EpisodeSpec]) -> None:
        self.expert.reset(episodes)
        self.policy.reset(episodes)
        self._rngs = [episode_rng(self.seed, s.index, MIXTURE_STREAM) for s in episodes]

    def act(self, step: StepBatch) -> np.ndarray:
        use_expert = np.array([rng.random() < self.beta for rng in self._rngs])
        actions = self.policy.act(step) if self.beta < 1.0 else np.zeros((len(step.sims), step.states.shape[1] // 2))
        if self._every_step or use_expert.any():
            ask = step.active if self._every_step else step.active & use_expert
            sub = StepBatch(step.states, step.ee_pos, step.sims, ask)
            expert_actions = self.expert.act(sub)
            actions = np.where(use_expert[:, None], expert_actions, actions)
        return actions
