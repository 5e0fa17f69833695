"""Policy observations built from the raw robot state, shared by the training views and every runner.

Modes (SPEC section 6), for an arm of n joints:

* ``cartesian``       ``[q, qd, p_des]``                      (2n + 3, the paper)
* ``cartesian_error`` ``[q, qd, p_des, p_des - p_ee(q)]``     (2n + 6)
* ``joint_target``    ``[q, qd, q_des]``, q_des from IK once per target (3n)

The window form stacks the last ``W`` states oldest first and appends the goal part once:
``[s_{t-W+1}, ..., s_t, goal_t]``; at an episode start the first state is repeated.
"""

from __future__ import annotations

import numpy as np

OBS_MODES = ("cartesian", "cartesian_error", "joint_target")


def _check(mode: str) -> None:
    if mode not in OBS_MODES:
        raise ValueError(f"observation must be one of {OBS_MODES}, got {mode!r}")


def goal_dim(mode: str, n: int) -> int:
    _check(mode)
    return {"cartesian": 3, "cartesian_error": 6, "joint_target": n}[mode]


def obs_dim(mode: str, n: int, window: int = 1) -> int:
    """Observation size for ``n`` joints; ``window`` > 1 for the stacked-state form."""
    return window * 2 * n + goal_dim(mode, n)


def goal_features(mode: str, targets: np.ndarray, ee_pos: np.ndarray, q_target: np.ndarray) -> np.ndarray:
    """Goal part ``(T, g)`` from targets ``(T, 3)``, end-effector positions ``(T, 3)`` and ``q_target``
    (``(n,)`` per episode or ``(T, n)``)."""
    _check(mode)
    if mode == "cartesian":
        return targets
    if mode == "cartesian_error":
        return np.concatenate([targets, targets - ee_pos], axis=-1)
    q_target = np.asarray(q_target)
    if q_target.ndim == 1:
        q_target = np.broadcast_to(q_target, (len(targets), q_target.shape[0]))
    return q_target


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
    goal = goal_features(mode, targets, ee_pos, q_target)
    s = stack_window(states, window) if window > 1 else states
    return np.concatenate([s, goal], axis=-1)
