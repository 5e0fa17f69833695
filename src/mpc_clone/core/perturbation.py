"""Plant perturbations as data: how the simulated plant differs from the expert's model.

A :class:`PerturbationSpec` is a frozen, serialisable description of *ranges*; per episode it is
drawn (:meth:`PerturbationSpec.draw`) into a :class:`PlantDraw` of concrete values, which
:mod:`mpc_clone.core.plant` applies to the simulation only: the expert (and a policy) keep the
nominal model. The axes:

* ``mass_scale`` (lo, hi): each body the arm moves gets its own factor on mass and inertia;
* ``payload_kg`` and ``payload_rel`` (lo, hi): a point mass at the end-effector site, in kg plus a
  fraction of the arm's distal link (the subtree mass of the last arm joint's body);
* ``extra_damping`` (lo, hi): joint damping added per joint, in N*m*s/rad per N*m of that joint's
  torque limit; ``extra_friction`` (lo, hi): Coulomb friction (MuJoCo ``frictionloss``) added per
  joint, as a fraction of the joint's torque limit (the friction feed-forward does not know it);
* ``gain_scale`` (lo, hi): each arm actuator's gain (``gainprm``) scaled;
* ``delay_steps`` (lo, hi): whole control periods between a decision and its execution (a FIFO of
  commands, zeros at the start);
* ``q_noise`` rad and ``qd_noise`` rad/s: standard deviations of Gaussian measurement noise on
  what the controller sees (``sim.state()``), drawn once per control step; the true state integrates;
* ``push_prob`` per control step, ``push_steps`` periods, ``push_force`` (lo, hi) in units of the
  arm's weight (its moving mass times g): random external forces on the end-effector body
  (``xfrc_applied``), a uniformly random direction.

A draw depends only on ``(seed, stream, episode index)``: any worker count, and every controller
evaluated on the same episodes, sees the same plants. The preset ``none`` (the default) draws
nothing and builds the plain simulation, so every number without ``--perturb`` is what it was.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError
from mpc_clone.core.robot import Robot

# the draws' own random stream (core/episodes.py uses 0..3), keyed further by the episode stream
PERTURB_STREAM = 4
GRAVITY = 9.81
RANGE_FIELDS = (
    "mass_scale", "payload_kg", "payload_rel", "extra_damping", "extra_friction", "gain_scale", "delay_steps",
    "push_force",
)  # fmt: skip
SCALAR_FIELDS = ("q_noise", "qd_noise", "push_prob", "push_steps")


def _pair(value: Any, field: str) -> tuple[float, float]:
    """``(lo, hi)`` from a pair, a one-element list or a single number (``lo = hi``)."""
    if isinstance(value, str):
        value = value.split(":")
    items = list(value) if isinstance(value, (list, tuple)) else [value]
    if len(items) == 1:
        items = items * 2
    try:
        lo, hi = (float(v) for v in items)
    except (TypeError, ValueError) as exc:
        raise InputError(f"perturbation field {field}: a number or a range LO:HI is needed, got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise InputError(f"perturbation field {field}: finite numbers are needed, got {value!r}")
    return lo, hi



@dataclass(frozen=True)
class PerturbationSpec:
    """Ranges of the plant's differences from the nominal model (see the module's docstring).

    Args:
        name: the preset's name, or ``custom``.
    """

    name: str = "none"
    mass_scale: tuple[float, float] = (1.0, 1.0)
    payload_kg: tuple[float, float] = (0.0, 0.0)
    payload_rel: tuple[float, float] = (0.0, 0.0)
    extra_damping: tuple[float, float] = (0.0, 0.0)
    extra_friction: tuple[float, float] = (0.0, 0.0)
    gain_scale: tuple[float, float] = (1.0, 1.0)
    delay_steps: tuple[int, int] = (0, 0)
    q_noise: float = 0.0
    qd_noise: float = 0.0
    push_prob: float = 0.0
    push_steps: int = 1
    push_force: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for f in RANGE_FIELDS:
            lo, hi = _pair(getattr(self, f), f)
            if f == "delay_steps":
                if lo != int(lo) or hi != int(hi):
                    raise InputError(f"perturbation field delay_steps: whole control periods, got {(lo, hi)}")
                lo, hi = int(lo), int(hi)
            if not lo <= hi:
                raise InputError(f"perturbation field {f}: lower bound {lo} above upper bound {hi}")
            low_ok = lo > 0 if f in ("mass_scale", "gain_scale") else lo >= 0
            if not low_ok:
                raise InputError(f"perturbation field {f}: must be {'> 0' if 'scale' in f else '>= 0'}, got {lo}")
            object.__setattr__(self, f, (lo, hi))
        for f in SCALAR_FIELDS:
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise InputError(f"perturbation field {f}: a number >= 0 is needed, got {v!r}")
        if self.push_prob > 1:
            raise InputError(f"perturbation field push_prob: a probability per control step, got {self.push_prob}")
        if self.push_steps != int(self.push_steps) or self.push_steps < 1:
            raise InputError(f"perturbation field push_steps: whole control periods >= 1, got {self.push_steps}")
        object.__setattr__(self, "push_steps", int(self.push_steps))
        object.__setattr__(self, "push_prob", float(self.push_prob))

    @property
    def is_none(self) -> bool:
        """True when the plant is the nominal one (nothing drawn, the plain simulation)."""
        return replace(self, name="none") == NONE

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "perturbation") -> PerturbationSpec:
        """A spec from a record (or a file's mapping: ``base`` names a preset the fields change)."""
        if not isinstance(d, dict):
            raise InputError(f"{where}: a mapping of perturbation fields is needed, got {type(d).__name__}")
        d = dict(d)
        base = d.pop("base", None)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"{where}: unknown perturbation field {unknown[0]!r} (known: {', '.join(sorted(known))})")
        start = preset(str(base), where) if base is not None else NONE
        name = d.pop("name", "custom" if d or base is None else start.name)
        values = {k: (_pair(v, k) if k in RANGE_FIELDS else v) for k, v in d.items()}
        try:
            return replace(start, name=str(name), **values)
        except TypeError as exc:
            raise InputError(f"{where}: {exc}") from exc

    def fingerprint(self) -> str:
        """Short hash of every range (part of the expert cache key when the plant is perturbed)."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    def draw(self, robot: Robot, seed: int, index: int, stream: int) -> PlantDraw:
        """Episode ``index``'s plant: a function of ``(seed, stream, index)`` only."""
        key = (PERTURB_STREAM, int(stream), int(index))
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))
        m, n = robot.model, robot.n
        bodies = np.flatnonzero(robot.arm_bodies)
        scale = np.ones(m.nbody)
        scale[bodies] = rng.uniform(*self.mass_scale, len(bodies))
        distal = float(m.body_subtreemass[m.jnt_bodyid[robot.joints[-1].joint_id]])
        payload = float(rng.uniform(*self.payload_kg) + rng.uniform(*self.payload_rel) * distal)
        limit = np.asarray(robot.torque_limit, dtype=float)
        damping = rng.uniform(*self.extra_damping, n) * limit
        friction = rng.uniform(*self.extra_friction, n) * limit
        gain = rng.uniform(*self.gain_scale, n)
        delay = int(rng.integers(self.delay_steps[0], self.delay_steps[1] + 1))
        weight = float(np.sum(m.body_mass[bodies])) * GRAVITY
        pushes = []
        if self.push_prob > 0 and self.push_force[1] > 0:
            starts = np.flatnonzero(rng.random(PUSH_HORIZON) < self.push_prob)
            for t in starts:
                direction = rng.normal(size=3)
                direction /= max(float(np.linalg.norm(direction)), 1e-12)
                force = direction * rng.uniform(*self.push_force) * weight
                pushes.append((int(t), self.push_steps, tuple(float(v) for v in force)))
        noise_seed = int(rng.integers(2**63))
        return PlantDraw(
            body_scale=scale, payload_kg=payload, extra_damping=damping, extra_friction=friction, gain_scale=gain,
            delay_steps=delay, q_noise=float(self.q_noise), qd_noise=float(self.qd_noise), pushes=tuple(pushes),
            noise_seed=noise_seed,
        )  # fmt: skip


# control steps over which push starts are drawn (longer than any protocol's episodes)
PUSH_HORIZON = 1000


@dataclass(frozen=True)
class PlantDraw:
    """One episode's plant: the concrete values :mod:`mpc_clone.core.plant` applies.

    ``body_scale`` (nbody,) multiplies each body's mass and inertia; ``payload_kg`` is a point mass
    at the end-effector site; ``extra_damping`` and ``extra_friction`` (n,) are added to the arm
    joints' ``damping`` (N*m*s/rad) and ``frictionloss`` (N*m); ``gain_scale`` (n,) multiplies the arm
    actuators' gains; ``pushes`` are ``(start step, steps, force (3,) N)`` on the end-effector body;
    ``noise_seed`` seeds the measurement noise (restarted at every reset)."""

    body_scale: np.ndarray
    payload_kg: float
    extra_damping: np.ndarray
    extra_friction: np.ndarray
    gain_scale: np.ndarray
    delay_steps: int
    q_noise: float
    qd_noise: float
    pushes: tuple[tuple[int, int, tuple[float, float, float]], ...]
    noise_seed: int

    def summary(self) -> dict[str, Any]:
        """The draw in a few numbers (for per-episode records)."""
        return {
            "payload_kg": self.payload_kg,
            "mass_scale": [float(v) for v in self.body_scale],
            "extra_damping": self.extra_damping.tolist(),
            "extra_friction": self.extra_friction.tolist(),
            "gain_scale": self.gain_scale.tolist(),
            "delay_steps": self.delay_steps,
            "pushes": len(self.pushes),
        }


NONE = PerturbationSpec()
PRESETS: dict[str, PerturbationSpec] = {
    "none": NONE,
    "mild": PerturbationSpec(
        name="mild", mass_scale=(0.9, 1.1), payload_rel=(0.0, 0.1), extra_damping=(0.0, 0.01),
        extra_friction=(0.0, 0.005), q_noise=2e-4, qd_noise=2e-3,
    ),
    # the floor and nothing else: mass and inertia +-30 %, 20 % of the distal link as
    # payload, friction the feed-forward does not know (+50 to +100 % of the paper arm's), one
    # control period of delay, 1 mrad encoder noise (and 0.01 rad/s on the velocity)
    "realistic": PerturbationSpec(
        name="realistic", mass_scale=(0.7, 1.3), payload_rel=(0.2, 0.2), extra_damping=(0.0, 0.02),
        extra_friction=(0.01, 0.02), delay_steps=(1, 1), q_noise=1e-3, qd_noise=1e-2,
    ),
    # beyond: actuator gains +-20 %, up to two periods of delay, 3 mrad noise, random pushes
    "harsh": PerturbationSpec(
        name="harsh", mass_scale=(0.5, 1.5), payload_rel=(0.3, 0.5), extra_damping=(0.0, 0.05),
        extra_friction=(0.02, 0.04), gain_scale=(0.8, 1.2), delay_steps=(1, 2), q_noise=3e-3, qd_noise=3e-2,
        push_prob=0.02, push_steps=2, push_force=(0.02, 0.1),
    ),
}  # fmt: skip
PERTURB_HELP = (
    f"plant perturbation drawn per episode (the expert keeps its nominal model): a preset ({', '.join(PRESETS)};"
    " default none), a JSON/YAML file of fields (with an optional 'base' preset), or inline"
    " '[PRESET,]FIELD=V[:HI],...' e.g. 'realistic,delay_steps=2' or 'payload_kg=0.2,q_noise=0.001'"
)


def preset(name: str, where: str = "--perturb") -> PerturbationSpec:
    if name not in PRESETS:
        raise InputError(f"{where}: unknown perturbation preset {name!r} (presets: {', '.join(PRESETS)})")
    return PRESETS[name]


def parse_perturbation(text: str | None, flag: str = "--perturb") -> PerturbationSpec:
    """``--perturb``: a preset name, a ``.json``/``.yaml``/``.yml`` file, or the inline form."""
    if text is None or not str(text).strip():
        return NONE
    text = str(text).strip()
    if text in PRESETS:
        return PRESETS[text]
    if text.endswith((".json", ".yaml", ".yml")) or Path(text).is_file():
        return _from_file(Path(text), flag)
    items = [s.strip() for s in text.split(",") if s.strip()]
    base = None
    if items and "=" not in items[0]:
        base = items.pop(0)
        preset(base, flag)
    values: dict[str, Any] = {"base": base} if base else {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"{flag} {text!r}: {item!r} is not FIELD=VALUE (or a preset: {', '.join(PRESETS)})")
        values[key.strip()] = value.strip()
    for k in SCALAR_FIELDS:
        if k in values:
            values[k] = _number(values[k], k, flag)
    try:
        return PerturbationSpec.from_dict(values, f"{flag} {text!r}")
    except InputError as exc:
        msg = str(exc)
        raise InputError(msg if msg.startswith(flag) else f"{flag} {text!r}: {msg}") from exc


def _number(value: str, field: str, flag: str) -> float:
    try:
        return float(value)
    except ValueError as exc:
        raise InputError(f"{flag}: perturbation field {field}: a number is needed, got {value!r}") from exc


def _from_file(path: Path, flag: str) -> PerturbationSpec:
    if not path.is_file():
        raise InputError(f"{flag} {path}: not found (nor a preset: {', '.join(PRESETS)})")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{flag} {path}: cannot be read ({exc})") from exc
    import yaml

    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as exc:
        what = "JSON" if path.suffix == ".json" else "YAML"
        raise InputError(f"{flag} {path}: not valid {what} ({str(exc).splitlines()[0]})") from exc
    return PerturbationSpec.from_dict(data, f"{flag} {path}")


def perturbation_from_record(record: Any) -> PerturbationSpec:
    """The spec a header's ``perturbation`` attribute (JSON; empty: none) or a JSON's record names."""
    if record is None or record == "":
        return NONE
    data = json.loads(record) if isinstance(record, str) else record
    return PerturbationSpec.from_dict(data, "a perturbation record")
