"""Tasks as data: what the end effector should follow in an episode, drawn per episode.

A :class:`TaskSpec` is a frozen, serialisable description of a *kind* of reference and its
parameters; per episode it is drawn (:meth:`TaskSpec.reference`) into a :class:`Reference`: the
Cartesian reference point at every control step, the joint reference from IK along it (one damped
least-squares descent from the previous point's answer, so the path stays on one branch) and its joint velocity. Kinds:

* ``reach`` (the default, the paper's task): one fixed target from the target sampler; no
  :class:`Reference` is built at all, so every number of the reach task is what it was;
* ``jump``: a target, then at ``jump_at`` (fraction of the episode) a second one;
* ``waypoints``: ``waypoints`` targets, each held for an equal share of the episode;
* ``circle``: radius ``radius``, ``frequency`` Hz, in ``plane`` (``random``: a random orientation,
  or ``xy``/``xz``/``yz``) around a sampled centre;
* ``figure8``: Gerono's lemniscate of half-width ``radius`` traced at ``frequency`` Hz;
* ``spline``: a clamped cubic spline (C², zero velocity at its ends) through ``waypoints``
  sampled targets, timed so its speed stays within ``speed`` m/s and its acceleration within
  ``accel`` m/s².

The moving kinds hold their start point for ``lead_in`` s (the arm gets there from rest) and then
move; the phase speed of the closed curves ramps up over ``ramp`` s so the reference's velocity is
continuous. Tracking metrics (core/evaluation) are taken after the lead-in.

Every point of a reference is checked: IK converged inside the joint limits, no contact beyond the
model's own, no IK branch switch between consecutive points (a joint jump above ``max_joint_step``
rad), a joint acceleration within ``accel_limit`` rad/s^2, and the torque the reference itself needs
(MuJoCo's inverse dynamics along it) within ``torque_fraction`` of each joint's limit, so the expert
keeps headroom for feedback. A draw that fails is redrawn, at most ``max_draws`` times; then the episode is
refused with the reasons counted (:class:`~mpc_clone.core.targets.UnreachableTargetError`).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError
from mpc_clone.core.ik import IKResult
from mpc_clone.core.targets import REACH_TOL, Sampler, Target, UnreachableTargetError

TASK_KINDS = ("reach", "jump", "waypoints", "circle", "figure8", "spline")
PLANES = ("random", "xy", "xz", "yz")
ARRAY_FIELDS = ("positions", "joints", "velocities", "accelerations")


@dataclass(frozen=True)
class Reference:
    """One episode's reference, at control steps ``0 .. len - 1`` (beyond: the last point held).

    Attributes:
        positions: ``(L, 3)`` Cartesian reference points, m.
        joints: ``(L, n)`` joint reference (IK along the path).
        velocities: ``(L, n)`` joint velocity reference, rad/s (zero on held segments).
        accelerations: ``(L, n)`` joint acceleration reference, rad/s^2 (the MPC's feed-forward).
        segments: control steps at which a new held target starts (``jump``/``waypoints``: the
            first is 0); empty for the moving kinds.
        lead_in: control steps before a moving reference starts (0 for held kinds); tracking
            metrics start there.
        preview: whether a controller may see ahead (the held kinds, ``jump`` and ``waypoints``:
            no, each target is to be reached and held until the next one appears; a window then
            repeats the current point; with a preview the MPC leaves each waypoint 15-20 steps early).
    """

    positions: np.ndarray
    joints: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    segments: tuple[int, ...] = ()
    lead_in: int = 0
    preview: bool = True

    def __len__(self) -> int:
        return len(self.positions)

    def index(self, t: int | np.ndarray) -> int | np.ndarray:
        return np.clip(t, 0, len(self.positions) - 1)

    def window(self, t: int, k: int) -> np.ndarray:
        """Indices of steps ``t .. t + k - 1`` as far as a controller may see (held at the end)."""
        return self.index(np.arange(t, t + k) if self.preview else np.full(k, t))

    def joint_window(self, t: int, k: int) -> np.ndarray:
        """``(k, 2n)`` rows ``[q_ref, qd_ref]`` at steps ``t .. t + k - 1`` (the expert's horizon)."""
        i = self.window(t, k)
        return np.concatenate([self.joints[i], self.velocities[i]], axis=1)

    def accel_window(self, t: int, k: int) -> np.ndarray:
        """``(k, n)`` reference accelerations at steps ``t .. t + k - 1`` (the MPC's feed-forward)."""
        return self.accelerations[self.window(t, k)]

    def target_at(self, t: int) -> Target:
        """The reference at step ``t`` as a :class:`Target` (what cost models and monitors read)."""
        i = int(self.index(t))
        ik = IKResult(q=self.joints[i], converged=True, residual=0.0, iterations=0)
        return Target(position=self.positions[i], ik=ik, reference=self, step=i)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    def attrs(self) -> dict[str, Any]:
        return {"segments": list(self.segments), "lead_in": self.lead_in, "preview": self.preview}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> Reference:
        """Inverse of :meth:`to_arrays` and :meth:`attrs` (a dataset episode's copy)."""
        return cls(
            **{name: np.asarray(arrays[name], dtype=float) for name in ARRAY_FIELDS},
            segments=tuple(int(s) for s in attrs.get("segments", ())),
            lead_in=int(attrs.get("lead_in", 0)),
            preview=bool(attrs.get("preview", True)),
        )


@dataclass(frozen=True)
class TaskSpec:
    """A kind of reference and its parameters (see the module's docstring). Frozen."""

    kind: str = "reach"
    radius: float = 0.10
    frequency: float = 0.5
    plane: str = "random"
    lead_in: float = 2.5
    ramp: float = 0.5
    waypoints: int = 3
    jump_at: float = 0.5
    speed: float = 0.5
    accel: float = 1.0
    accel_limit: float = 25.0
    torque_fraction: float = 0.85
    max_joint_step: float = 0.3
    max_draws: int = 1000

    def __post_init__(self) -> None:
        if self.kind not in TASK_KINDS:
            raise InputError(f"--task: kind must be one of {TASK_KINDS}, got {self.kind!r}")
        if self.plane not in PLANES:
            raise InputError(f"--task: plane must be one of {PLANES}, got {self.plane!r}")
        positive = ("radius", "frequency", "speed", "accel", "accel_limit", "max_joint_step", "ramp", "torque_fraction")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"--task: {name} must be a positive number, got {v!r}")
        if not (isinstance(self.lead_in, (int, float)) and self.lead_in >= 0):
            raise InputError(f"--task: lead_in must be >= 0 s, got {self.lead_in!r}")
        if not 0 < self.jump_at < 1:
            raise InputError(f"--task: jump_at is a fraction of the episode in (0, 1), got {self.jump_at!r}")
        for name, low in (("waypoints", 2), ("max_draws", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < low:
                raise InputError(f"--task: {name} must be a whole number >= {low}, got {v!r}")
            object.__setattr__(self, name, int(v))

    @property
    def is_reach(self) -> bool:
        return self.kind == "reach"

    def to_dict(self) -> dict[str, Any]:
        """The kind and every parameter (``reach``: the kind alone, its parameters mean nothing)."""
        return {"kind": "reach"} if self.is_reach else asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def fingerprint(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    @property
    def label(self) -> str:
        if self.is_reach:
            return "reach"
        default = TaskSpec(kind=self.kind)
        changed = [f"{f.name}={getattr(self, f.name)}" for f in fields(self) if f.name != "kind"
                   and getattr(self, f.name) != getattr(default, f.name)]  # fmt: skip
        return self.kind + (f" ({', '.join(changed)})" if changed else "")

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> TaskSpec:
        d = dict(d or {})
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise InputError(f"--task: unknown parameter(s) {unknown}; known: {[f.name for f in fields(cls)]}")
        return cls(**d)

    @classmethod
    def parse(cls, text: str | None) -> TaskSpec:
        """``KIND`` or ``KIND:key=value,key=value`` (e.g. ``circle:radius=0.08,frequency=0.25``)."""
        if text is None or str(text).strip() == "":
            return REACH
        kind, _, rest = str(text).strip().partition(":")
        kw: dict[str, Any] = {"kind": kind.strip()}
        kinds = {f.name: f.type for f in fields(cls)}
        for item in filter(None, (s.strip() for s in rest.split(","))):
            key, eq, value = item.partition("=")
            key = key.strip()
            if not eq or key not in kinds or key == "kind":
                known = sorted(set(kinds) - {"kind"})
                raise InputError(f"--task: {item!r} is not key=value with a known key ({known})")
            if key == "plane":
                kw[key] = value.strip()
                continue
            try:
                kw[key] = float(value)
            except ValueError as exc:
                raise InputError(f"--task: {key} must be a number, got {value!r}") from exc
        return cls(**kw)

    def with_(self, **changes: Any) -> TaskSpec:
        return replace(self, **changes)

    # ------------------------------------------------------------------ drawing a reference

    def reference(self, sampler: Sampler, rng: np.random.Generator, steps: int, dt: float) -> tuple[Target, Reference]:
        """Draw this task's reference for an episode of ``steps`` control steps of ``dt`` s.

        Returns the episode's :class:`Target` (its position and IK answer: the reference's first
        point; ``target.reference`` holds the whole reference) and the reference. Raises
        :class:`UnreachableTargetError` with the refusal reasons after ``max_draws`` draws."""
        if self.is_reach:
            raise ValueError("the reach task has no reference: sample a target instead")
        length = steps + PREVIEW_PAD
        refused: dict[str, int] = {}
        draws = 0
        for _ in range(self.max_draws):
            draws += 1
            anchors = [sampler.sample(rng) for _ in range(self._anchor_count())]
            frame = self._frame(rng)
            positions, segments, lead = self._positions(anchors, frame, length, dt)
            ref, why = _joint_reference(sampler, positions, anchors, segments, lead, dt, self)
            if ref is not None:
                # the first point is the first anchor (every kind starts there): its IK answer is the sampler's
                target = Target(position=ref.positions[0], ik=anchors[0].ik, draws=draws, rejected=dict(refused),
                                reference=ref, step=0)  # fmt: skip
                return target, ref
            refused[why] = refused.get(why, 0) + 1
        text = ", ".join(f"{k}: {v}" for k, v in sorted(refused.items(), key=lambda kv: -kv[1]))
        raise UnreachableTargetError(
            f"task {self.label}: no feasible reference after {self.max_draws} draws (refused by {text}); "
            "make the path smaller or slower (e.g. --task circle:radius=0.05 or frequency=0.25), "
            "or the sampler's region smaller"
        )

    def _anchor_count(self) -> int:
        if self.kind == "jump":
            return 2
        if self.kind in ("waypoints", "spline"):
            return self.waypoints
        return 1

    def _frame(self, rng: np.random.Generator) -> np.ndarray:
        """``(2, 3)`` orthonormal in-plane axes of a closed curve, and its start phase folded in."""
        if self.kind not in ("circle", "figure8"):
            return np.zeros((2, 3))
        if self.plane == "random":
            normal = rng.normal(size=3)
            normal /= np.linalg.norm(normal)
        else:
            normal = {"xy": np.array([0.0, 0, 1]), "xz": np.array([0.0, 1, 0]), "yz": np.array([1.0, 0, 0])}[self.plane]
        helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1, 0])
        e1 = np.cross(normal, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        phase = rng.uniform(0, 2 * np.pi)
        return np.stack([math.cos(phase) * e1 + math.sin(phase) * e2, -math.sin(phase) * e1 + math.cos(phase) * e2])

    def _positions(self, anchors: list[Target], frame: np.ndarray, length: int, dt: float):
        """``(positions (L, 3), segment starts, lead-in steps)`` of one draw."""
        pts = np.array([a.position for a in anchors])
        t = np.arange(length) * dt
        if self.kind == "jump":
            jump = max(1, round(self.jump_at * (length - PREVIEW_PAD)))
            return np.where((np.arange(length) < jump)[:, None], pts[0], pts[1]), (0, jump), 0
        if self.kind == "waypoints":
            share = max(1, (length - PREVIEW_PAD) // self.waypoints)
            which = np.minimum(np.arange(length) // share, self.waypoints - 1)
            return pts[which], tuple(range(0, share * self.waypoints, share)), 0
        lead = int(round(self.lead_in / dt))
        tau = np.maximum(0.0, t - lead * dt)
        if self.kind == "spline":
            return _spline(pts, tau, self.speed, self.accel), (), lead
        # closed curves: phase theta(tau), its speed ramped linearly over `ramp` s
        w, r = 2 * np.pi * self.frequency, self.ramp
        theta = np.where(tau < r, w * tau**2 / (2 * r), w * (tau - r / 2))
        e1, e2 = frame
        if self.kind == "circle":  # starts at the centre + radius * e1
            offs = self.radius * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)
            centre = pts[0] - self.radius * e1
        else:  # figure-8 through the sampled point, lobes along e1
            offs = self.radius * (np.sin(theta)[:, None] * e1 + (np.sin(theta) * np.cos(theta))[:, None] * e2)
            centre = pts[0]
        return centre + offs, (), lead


# a reference is drawn this many steps beyond the episode (the expert's horizon and a policy's
# preview read ahead; beyond this the last point is held)
PREVIEW_PAD = 32
COARSE = 5  # every this-many points of a moving reference are solved first (cheap refusals)
REACH = TaskSpec()


def _spline(points: np.ndarray, tau: np.ndarray, speed: float, accel: float) -> np.ndarray:
    """A clamped cubic spline through ``points`` timed within ``speed`` and ``accel``, at times ``tau``."""
    from scipy.interpolate import CubicSpline

    chords = np.maximum(np.linalg.norm(np.diff(points, axis=0), axis=1), 1e-3)
    knots = np.concatenate([[0.0], np.cumsum(chords / speed)])
    spline = CubicSpline(knots, points, bc_type="clamped")
    fine = np.linspace(0.0, knots[-1], 400)
    v = np.linalg.norm(spline(fine, 1), axis=1).max()
    a = np.linalg.norm(spline(fine, 2), axis=1).max()
    scale = max(1.0, v / speed, math.sqrt(a / accel))  # time scaled by s: speed / s, accel / s^2
    spline = CubicSpline(knots * scale, points, bc_type="clamped")
    return spline(np.minimum(tau, knots[-1] * scale))


def _joint_reference(sampler: Sampler, positions, anchors, segments, lead, dt, task: TaskSpec):
    """IK along ``positions`` (each point from the last one), checked; ``(Reference, None)`` or ``(None, reason)``."""
    ik, robot = sampler.ik, sampler.ik.robot
    clearance = sampler.check.clearance
    n, length = robot.n, len(positions)
    joints = np.zeros((length, n))
    if segments:  # held targets: the sampler's answers (already checked) per segment
        bounds = [*segments, length]
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
            joints[a:b] = anchors[k].ik.q
        zero = np.zeros((length, n))
        # a held target is held: no controller sees the next one coming (it would leave early)
        return Reference(positions, joints, zero, zero, tuple(segments), 0, preview=False), None
    q = anchors[0].ik.q
    for p in positions[lead::COARSE]:  # a coarse pass first: most draws leave the reachable set early
        res = ik.follow(p, q)
        if not (res.converged and res.residual < REACH_TOL and robot.within_limits(res.q)):
            return None, "ik"
        q = res.q
    q = anchors[0].ik.q
    cache: dict[bytes, np.ndarray] = {}
    for t in range(length):
        key = positions[t].tobytes()
        if key in cache:  # the held lead-in
            joints[t] = cache[key]
            continue
        res = ik.follow(positions[t], q)
        if not (res.converged and res.residual < REACH_TOL and robot.within_limits(res.q)):
            return None, "ik"
        if np.max(np.abs(res.q - q)) > task.max_joint_step and t > 0:
            return None, "branch"
        if robot.can_collide and robot.contacts_at(res.q, clearance):
            return None, "contact"
        joints[t] = q = res.q
        cache[key] = res.q
    velocities = np.gradient(joints, dt, axis=0)
    velocities[:lead] = 0.0
    accel = np.gradient(velocities, dt, axis=0)
    if np.max(np.abs(accel)) > task.accel_limit or _over_torque(robot, joints, velocities, accel, task.torque_fraction):
        return None, "too_fast"
    return Reference(positions, joints, velocities, accel, (), lead), None


def _over_torque(robot, joints, velocities, accel, fraction: float) -> bool:
    """Whether the torque the reference needs (``mj_inverse`` along it) passes ``fraction`` of a limit."""
    import mujoco

    limit = fraction * robot.torque_limit
    if not np.any(np.isfinite(limit)):
        return False
    m = robot.model
    d = mujoco.MjData(m)
    for q, qd, qdd in zip(joints, velocities, accel, strict=True):
        d.qpos[:] = robot.qpos_home
        d.qpos[robot.qpos_idx] = q
        d.qvel[:] = 0.0
        d.qvel[robot.dof_idx] = qd
        d.qacc[:] = 0.0
        d.qacc[robot.dof_idx] = qdd
        mujoco.mj_inverse(m, d)
        if np.any(np.abs(d.qfrc_inverse[robot.dof_idx]) > limit):
            return True
    return False
