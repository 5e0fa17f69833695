"""Contacts of the arm: whether it can touch anything, and which geoms touch at a configuration."""

from __future__ import annotations

import copy

import mujoco
import numpy as np


class ArmContacts:
    """Collision queries on the arm's bodies (a mix-in of :class:`~mpc_clone.core.robot.Robot`)."""

    model: mujoco.MjModel
    qpos_home: np.ndarray
    qpos_idx: np.ndarray
    arm_bodies: np.ndarray  # (nbody,) bool: bodies the arm's joints move
    _collide: tuple[mujoco.MjModel, mujoco.MjData, float] | None
    _can_collide: bool | None

    @property
    def can_collide(self) -> bool:
        """Some geom moved by the arm can touch something (contype/conaffinity or explicit pairs)."""
        if self._can_collide is None:
            self._can_collide = self._any_arm_collision()
        return self._can_collide

    def _any_arm_collision(self) -> bool:
        m = self.model
        arm_geoms = self.arm_bodies[m.geom_bodyid]
        if m.npair:
            return True
        if not arm_geoms.any():
            return False
        types, affin = m.geom_contype, m.geom_conaffinity
        for g in np.nonzero(arm_geoms)[0]:
            if np.any((types[g] & affin) != 0) or np.any((affin[g] & types) != 0):
                return True
        return False

    def contacts_at(self, q: np.ndarray, clearance: float = 0.0) -> list[tuple[int, int, float]]:
        """Contacts ``(geom1, geom2, distance)`` involving an arm body at configuration ``q`` (the rest
        at home), every pair closer than ``clearance`` m included; self-contacts too. Sorted by distance."""
        if not self.can_collide:
            return []
        if self._collide is None or self._collide[2] != clearance:
            m = copy.copy(self.model)
            if clearance > 0:
                m.geom_margin[:] = m.geom_margin + clearance
            self._collide = (m, mujoco.MjData(m), clearance)
        m, d, _ = self._collide
        d.qpos[:] = self.qpos_home
        d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        return self.arm_contacts(d, limit=clearance)

    def arm_contacts(self, d: mujoco.MjData, limit: float = 0.0) -> list[tuple[int, int, float]]:
        """Contacts of ``d`` (after collision detection) with an arm body and distance below ``limit``."""
        m, arm = self.model, self.arm_bodies
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if g1 < 0 or g2 < 0:
                continue  # flex contacts
            if (arm[m.geom_bodyid[g1]] or arm[m.geom_bodyid[g2]]) and float(c.dist) < limit:
                out.append((g1, g2, float(c.dist)))
        out.sort(key=lambda t: t[2])
        return out

    def contact_name(self, g1: int, g2: int) -> str:
        """``geom (body) / geom (body)`` of a contact pair."""
        m = self.model

        def one(g: int) -> str:
            gname = m.geom(g).name or f"geom#{g}"
            bname = m.body(int(m.geom_bodyid[g])).name or f"body#{int(m.geom_bodyid[g])}"
            return f"{gname} ({bname})"

        return f"{one(g1)} / {one(g2)}"
