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

    def chain(self) -> dict:
        """The kinematic chain from the world to the end-effector site as plain arrays, for a
        forward kinematics written elsewhere (a differentiable one trains the learned IK): per
        body on the path, its offset ``pos`` and orientation ``quat`` (w, x, y, z) in its parent's
        frame and its joints (``hinge`` or slide, ``axis`` and ``anchor`` in the body's frame,
        ``arm``: the joint's index in ``q``, -1 for a joint held at ``value``; ``qpos0``: MuJoCo's
        reference angle); then the site's ``site_pos`` in the last body's frame."""
        m = self.model
        path, b = [], int(m.site_bodyid[self.site_id])
        while b > 0:
            path.append(b)
            b = int(m.body_parentid[b])
        arm = {int(adr): i for i, adr in enumerate(self.qpos_idx)}
        bodies = []
        for b in reversed(path):
            joints = []
            for j in range(int(m.body_jntadr[b]), int(m.body_jntadr[b] + m.body_jntnum[b])):
                kind = int(m.jnt_type[j])
                if kind not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                    raise ValueError(f"joint {j} on the chain to the site is neither a hinge nor a slide")
                adr = int(m.jnt_qposadr[j])
                joints.append({
                    "hinge": kind == mujoco.mjtJoint.mjJNT_HINGE, "axis": m.jnt_axis[j].copy(),
                    "anchor": m.jnt_pos[j].copy(), "arm": arm.get(adr, -1), "value": float(self.qpos_home[adr]),
                    "qpos0": float(m.qpos0[adr]),
                })  # fmt: skip
            bodies.append({"pos": m.body_pos[b].copy(), "quat": m.body_quat[b].copy(), "joints": joints})
        return {"bodies": bodies, "site_pos": m.site_pos[self.site_id].copy()}
