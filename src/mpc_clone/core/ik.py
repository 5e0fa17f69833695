"""Damped-least-squares inverse kinematics (paper Eq. 3-5), joint limits respected.

``dq = J^T (J J^T + lambda^2 I)^-1 e``, step norm clamped to ``alpha``, angles wrapped with atan2
and then projected into the joint limits. When a start does not converge (a singular pose such as
the paper's q = 0, or a local minimum against a limit) the solver restarts from a few seeds.
Callers must act on ``IKResult.converged``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from mpc_clone.core.robot import Robot


@dataclass(frozen=True)
class IKParams:
    """Paper values by default (SPEC section 2)."""

    damping_sq: float = 0.01  # lambda^2
    max_step: float = 0.5  # alpha, rad
    max_iters: int = 100
    tol: float = 1e-4  # m
    restarts: int = 8  # extra seeds tried when the first start fails
    # a descent whose error fell by less than stall_ratio over stall_window iterations has
    # stalled (not in the paper: it makes unreachable targets cheap to reject)
    stall_window: int = 10
    stall_ratio: float = 0.01

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    converged: bool
    residual: float  # |p_des - fk(q)| in m
    iterations: int  # over all starts


class IKSolver:
    """DLS IK on a :class:`Robot`.

    Args:
        robot: the arm.
        params: solver parameters.
    """

    def __init__(self, robot: Robot, params: IKParams | None = None):
        self.robot = robot
        self.params = params or IKParams()
        # deterministic restart seeds: a quasi-random spread inside the joint limits
        rng = np.random.default_rng(12345)
        span = robot.upper - robot.lower
        self._seeds = robot.lower + span * (0.15 + 0.7 * rng.random((self.params.restarts, robot.n)))

    def _descend(self, p_des: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float, int]:
        p = self.params
        robot = self.robot
        eye = np.eye(3)
        err = np.inf
        history: list[float] = []
        for it in range(1, p.max_iters + 1):
            pos, jac = robot.jacobian(q)
            e = p_des - pos
            err = float(np.linalg.norm(e))
            if err < p.tol:
                return q, err, it - 1
            history.append(err)
            if len(history) > p.stall_window and err > (1.0 - p.stall_ratio) * history[-1 - p.stall_window]:
                return q, err, it  # stalled (unreachable, or stuck at a limit): restart elsewhere
            dq = jac.T @ np.linalg.solve(jac @ jac.T + p.damping_sq * eye, e)
            norm = float(np.linalg.norm(dq))
            if norm > p.max_step:
                dq *= p.max_step / norm
            q = q + dq
            q = np.arctan2(np.sin(q), np.cos(q))
            q = robot.clip_to_limits(q)
        err = float(np.linalg.norm(p_des - robot.fk(q)))
        return q, err, p.max_iters

    def follow(self, p_des: np.ndarray, q_prev: np.ndarray) -> IKResult:
        """One descent from ``q_prev`` (no restarts): the next point of a path, on the branch of the
        previous one; a failure means the path leaves the reachable set there (or would switch branch)."""
        start = self.robot.clip_to_limits(np.asarray(q_prev, dtype=float))
        q, err, its = self._descend(np.asarray(p_des, dtype=float), start)
        return IKResult(q=q, converged=err < self.params.tol, residual=err, iterations=its)

    def solve(self, p_des: np.ndarray, q0: np.ndarray | None = None) -> IKResult:
        """Solve for ``p_des`` (3,) starting at ``q0`` (the robot's home pose when ``None``: q = 0
        unless the model has a ``home`` keyframe)."""
        p_des = np.asarray(p_des, dtype=float)
        if p_des.shape != (3,) or not np.all(np.isfinite(p_des)):
            raise ValueError(f"IK target must be 3 finite numbers, got {p_des!r}")
        start = self.robot.home.copy() if q0 is None else self.robot.clip_to_limits(np.asarray(q0, dtype=float))
        # q0 singular (e.g. straight up): nudge off the singularity before the first descent
        starts = [start + 1e-3] + list(self._seeds)
        best_q, best_err, total = start, np.inf, 0
        for s in starts:
            q, err, its = self._descend(p_des, self.robot.clip_to_limits(s))
            total += its
            if err < best_err:
                best_q, best_err = q, err
            if err < self.params.tol:
                break
        return IKResult(q=best_q, converged=best_err < self.params.tol, residual=best_err, iterations=total)
