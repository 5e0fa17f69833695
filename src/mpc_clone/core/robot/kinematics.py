"""Kinematics of the arm: end-effector position and Jacobian at joint angles, joint limits.

Everything that is not the arm stays at home (the ``home`` keyframe, else ``qpos0``).
"""

from __future__ import annotations

import mujoco
import numpy as np


class ArmKinematics:
    """Forward kinematics on a scratch ``MjData`` (a mix-in of :class:`~mpc_clone.core.robot.Robot`)."""

    model: mujoco.MjModel
    site_id: int
    qpos_home: np.ndarray
    qpos_idx: np.ndarray
    dof_idx: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    _scratch: mujoco.MjData

    def _set_scratch(self, q: np.ndarray) -> mujoco.MjData:
        d = self._scratch
        d.qpos[:] = self.qpos_home
        d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, d)
        return d

    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-effector position (3,) for joint angles ``q`` (n,); other joints at home."""
        return self._set_scratch(q).site_xpos[self.site_id].copy()

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), positional Jacobian (3, n)) of the end-effector at ``q``."""
        d = self._set_scratch(q)
        mujoco.mj_comPos(self.model, d)
        jacp = np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, d, jacp, None, self.site_id)
        return d.site_xpos[self.site_id].copy(), jacp[:, self.dof_idx]

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def clip_to_limits(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)
