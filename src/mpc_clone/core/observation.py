"""Policy observations built from the raw robot state, shared by the training views and every runner.

Modes (SPEC section 6), for an arm of n joints:

* ``cartesian``       ``[q, qd, p_des]``                      (2n + 3, the paper)
* ``cartesian_error`` ``[q, qd, p_des, p_des - p_ee(q)]``     (2n + 6)
* ``joint_target``    ``[q, qd, q_des]``, q_des from IK once per target (3n)
* ``joint_error``     ``[q, qd, q_des - q]``, the joint-space error form of ``joint_target`` (3n)

The window form stacks the last ``W`` states oldest first and appends the goal part once:
``[s_{t-W+1}, ..., s_t, goal_t]``; at an episode start the first state is repeated.

Training (:func:`build_observations`, one whole episode) and closed loop
(:class:`ObservationBuilder`, one step of a batch of episodes) build the same numbers from the
same functions; a test holds the two side by side.
"""

from __future__ import annotations

import numpy as np

OBS_MODES = ("cartesian", "cartesian_error", "joint_target", "joint_error")
# modes whose goal part needs the IK joint target of the episode (IK once per target at run time)
JOINT_GOAL_MODES = ("joint_target", "joint_error")


def check_mode(mode: str) -> None:
    if mode not in OBS_MODES:
        raise ValueError(f"observation must be one of {OBS_MODES}, got {mode!r}")


def goal_dim(mode: str, n: int) -> int:
    check_mode(mode)
    return {"cartesian": 3, "cartesian_error": 6, "joint_target": n, "joint_error": n}[mode]


def obs_dim(mode: str, n: int, window: int = 1) -> int:
    """Observation size for ``n`` joints; ``window`` > 1 for the stacked-state form."""
    return window * 2 * n + goal_dim(mode, n)


def goal_features(
    mode: str, states: np.ndarray, targets: np.ndarray, ee_pos: np.ndarray, q_target: np.ndarray
) -> np.ndarray:
    """Goal part ``(T, g)`` of the current states ``(T, 2n)``, targets ``(T, 3)``, end-effector
    positions ``(T, 3)`` and joint targets ``q_target`` (``(n,)`` per episode or ``(T, n)``)."""
    check_mode(mode)
    if mode == "cartesian":
        return targets
    if mode == "cartesian_error":
        return np.concatenate([targets, targets - ee_pos], axis=-1)
    q_target = np.asarray(q_target)
    n = q_target.shape[-1]
    if q_target.ndim == 1:
        q_target = np.broadcast_to(q_target, (len(targets), n))
    if mode == "joint_target":
        return q_target
    return q_target - states[..., :n]


def stack_window(states: np.ndarray, window: int) -> np.ndarray:
    """``(T, s)`` states to ``(T, window * s)``, oldest first, the first state repeated at the start."""
    t = len(states)
    idx = np.arange(t)[:, None] + np.arange(-window + 1, 1)[None, :]
    return states[np.clip(idx, 0, None)].reshape(t, -1)


def build_observations(
    mode: str,
    states: np.ndarray,
    targets: np.ndarray,
    ee_pos: np.ndarray,
    q_target: np.ndarray,
    window: int = 1,
) -> np.ndarray:
    """Observations ``(T, d)`` of one episode (or of a batch of single steps with ``window=1``)."""
    goal = goal_features(mode, states, targets, ee_pos, q_target)
    s = stack_window(states, window) if window > 1 else states
    return np.concatenate([s, goal], axis=-1)


class ObservationBuilder:
    """Closed-loop observations of a batch of episodes, one control step at a time.

    Holds the state history of the window form: call :meth:`reset` at the start of a batch of
    episodes, then :meth:`__call__` once per control step with the current states. Step ``t`` of
    an episode gives exactly row ``t`` of :func:`build_observations` on that episode.

    Args:
        mode: observation mode.
        window: stacked states (1: none).
    """

    def __init__(self, mode: str, window: int = 1):
        check_mode(mode)
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.mode, self.window = mode, int(window)
        self._history: np.ndarray | None = None
        self._targets = self._q_targets = np.zeros((0, 3))

    def reset(self, targets: np.ndarray, q_targets: np.ndarray) -> None:
        """New batch of episodes with Cartesian ``targets (B, 3)`` and IK joint targets ``(B, n)``."""
        self._targets = np.asarray(targets, dtype=float)
        self._q_targets = np.asarray(q_targets, dtype=float)
        self._history = None

    def __call__(self, states: np.ndarray, ee_pos: np.ndarray) -> np.ndarray:
        """Observations ``(B, d)`` for the current ``states (B, 2n)`` and ``ee_pos (B, 3)``."""
        if self.window > 1:
            if self._history is None:
                self._history = np.repeat(states[:, None], self.window, axis=1)
            else:
                self._history = np.concatenate([self._history[:, 1:], states[:, None]], axis=1)
            state_part = self._history.reshape(len(states), -1)
        else:
            state_part = states
        goal = goal_features(self.mode, states, self._targets, ee_pos, self._q_targets)
        return np.concatenate([state_part, goal], axis=1)
