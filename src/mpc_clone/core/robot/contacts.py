"""Contacts of the arm: whether it can touch anything, which geoms touch at a configuration, and
which contacts belong to the model.

* **Model contacts** are geom pairs (one of them moved by the arm) closer than
  :data:`MODEL_CONTACT_DISTANCE` at the home configuration, or at every one of
  :data:`MODEL_CONTACT_SAMPLES` seeded in-limit configurations (a turret sitting on its base, a
  cable guide that always touches its link). They are found once (lazily, 17 collision passes)
  and left out of every contact check (targets, paths, random starts, the stall diagnosis).
* **Allowed body pairs** (``allow_contact``, the CLI's ``--allow-contact BODY_A:BODY_B``) are left
  out as well; they are part of the robot's record (its hash and header) when there are any.
* MJCF ``<contact><exclude>`` and the parent/child filter are MuJoCo's own: the checks read
  MuJoCo's contact list (``mj_collision``), so pairs it drops are never seen.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

# pairs closer than this (m) count as touching when the model's own contacts are looked for
MODEL_CONTACT_DISTANCE = 1e-3
# seeded in-limit configurations a pair must touch at (all of them) to belong to the model
MODEL_CONTACT_SAMPLES = 16
MODEL_CONTACT_SEED = 0


class ArmContacts:
    """Collision queries on the arm's bodies (a mix-in of :class:`~mpc_clone.core.robot.Robot`)."""

    model: mujoco.MjModel
    qpos_home: np.ndarray
    qpos_idx: np.ndarray
    home: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    arm_bodies: np.ndarray  # (nbody,) bool: bodies the arm's joints move
    allowed_bodies: tuple[tuple[int, int], ...]  # sorted body id pairs whose contacts are ignored
    allow_contact: tuple[tuple[str, str], ...]  # the same pairs by name (each pair and the list sorted)
    _collide: dict[float, tuple[mujoco.MjModel, mujoco.MjData]]
    _can_collide: bool | None
    _model_contacts: tuple[tuple[int, int], ...] | None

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

    @property
    def model_contacts(self) -> tuple[tuple[int, int], ...]:
        """Geom pairs ``(g1, g2)`` (``g1 < g2``) that belong to the model (see the module docstring)."""
        if self._model_contacts is None:
            self._model_contacts = self._find_model_contacts()
        return self._model_contacts

    def _pairs_at(self, q: np.ndarray) -> set[tuple[int, int]]:
        hits = self.contacts_at(q, MODEL_CONTACT_DISTANCE, ignore=False)
        return {(min(g1, g2), max(g1, g2)) for g1, g2, _ in hits}

    def _find_model_contacts(self) -> tuple[tuple[int, int], ...]:
        if not self.can_collide:
            return ()
        at_home = self._pairs_at(self.home)
        rng = np.random.default_rng(MODEL_CONTACT_SEED)
        everywhere: set[tuple[int, int]] | None = None
        for _ in range(MODEL_CONTACT_SAMPLES):
            pairs = self._pairs_at(rng.uniform(self.lower, self.upper))
            everywhere = pairs if everywhere is None else everywhere & pairs
            if not everywhere:
                break
        return tuple(sorted(at_home | (everywhere or set())))

    def ignored(self, g1: int, g2: int) -> bool:
        """The contact of geoms ``g1`` and ``g2`` is left out of the checks (model contact or allowed)."""
        if (min(g1, g2), max(g1, g2)) in self.model_contacts:
            return True
        if self.allowed_bodies:
            b1, b2 = int(self.model.geom_bodyid[g1]), int(self.model.geom_bodyid[g2])
            return (min(b1, b2), max(b1, b2)) in self.allowed_bodies
        return False

    def contacts_at(
        self, q: np.ndarray, clearance: float = 0.0, ignore: bool = True
    ) -> list[tuple[int, int, float]]:
        """Contacts ``(geom1, geom2, distance)`` involving an arm body at configuration ``q`` (the rest
        at home), every pair closer than ``clearance`` m included; self-contacts too. Sorted by
        distance; the model's own contacts and allowed pairs left out unless ``ignore`` is False."""
        if not self.can_collide:
            return []
        if clearance not in self._collide:
            m = copy.copy(self.model)
            if clearance > 0:
                m.geom_margin[:] = m.geom_margin + clearance
            self._collide[clearance] = (m, mujoco.MjData(m))
        m, d = self._collide[clearance]
        d.qpos[:] = self.qpos_home
        d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        return self.arm_contacts(d, limit=clearance, ignore=ignore)

    def arm_contacts(self, d: mujoco.MjData, limit: float = 0.0, ignore: bool = True) -> list[tuple[int, int, float]]:
        """Contacts of ``d`` (after collision detection) with an arm body and distance below ``limit``
        (the model's own contacts and allowed pairs left out unless ``ignore`` is False)."""
        m, arm = self.model, self.arm_bodies
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if g1 < 0 or g2 < 0:
                continue  # flex contacts
            if (arm[m.geom_bodyid[g1]] or arm[m.geom_bodyid[g2]]) and float(c.dist) < limit:
                if ignore and self.ignored(g1, g2):
                    continue
                out.append((g1, g2, float(c.dist)))
        out.sort(key=lambda t: t[2])
        return out

    def body_name(self, b: int) -> str:
        return self.model.body(b).name or f"body#{b}"

    def contact_name(self, g1: int, g2: int) -> str:
        """``geom (body) / geom (body)`` of a contact pair."""
        m = self.model

        def one(g: int) -> str:
            gname = m.geom(g).name or f"geom#{g}"
            return f"{gname} ({self.body_name(int(m.geom_bodyid[g]))})"

        return f"{one(g1)} / {one(g2)}"

    def body_pair(self, g1: int, g2: int) -> str:
        """``body/body`` of a contact pair (what a rejection count is keyed by)."""
        m = self.model
        return f"{self.body_name(int(m.geom_bodyid[g1]))}/{self.body_name(int(m.geom_bodyid[g2]))}"

    def model_contact_note(self) -> str | None:
        """One line naming the model's own contacts and the allowed pairs (None when there are neither)."""
        parts = []
        if self.model_contacts:
            names = "; ".join(self.contact_name(g1, g2) for g1, g2 in self.model_contacts)
            parts.append(f"geoms touching at home or at every sampled configuration (the model's own): {names}")
        if self.allowed_bodies:
            names = ", ".join(f"{a}:{b}" for a, b in self.allow_contact)
            parts.append(f"allowed (--allow-contact): {names}")
        if not parts:
            return None
        return "contacts left out of the target, path and stall checks: " + "; ".join(parts)


def resolve_body_pairs(m: mujoco.MjModel, pairs, source: str) -> tuple[tuple[int, int], ...]:
    """Sorted body id pairs of ``[(body_a, body_b), ...]`` names; ValueError naming an unknown body."""
    out = set()
    for a, b in pairs:
        ids = []
        for name in (a, b):
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            if i < 0:
                names = [m.body(k).name for k in range(m.nbody) if m.body(k).name]
                raise ValueError(f"{source} has no body named {name!r} (bodies: {', '.join(names) or 'none'})")
            ids.append(i)
        out.add((min(ids), max(ids)))
    return tuple(sorted(out))
