"""Target samplers: a target is kept only when the arm can be there, free of contacts.

A drawn point is kept when (1) the IK reaches it within the joint limits, (2) the arm at the IK
configuration touches nothing (no contact closer than ``clearance`` between a body the arm moves
and anything else, itself included), and (3) the straight joint-space path from the home pose
to that configuration (what the expert's decoupled MPC follows from rest) is contact-free at
``path_points`` intermediate configurations. Checks (2) and (3) cost nothing on an arm whose
geoms cannot collide (the paper's). Contacts that belong to the model (geoms touching at home or
at every sampled configuration) and allowed pairs (``--allow-contact``) are not contacts here
(core/robot/contacts.py). Every sampler counts its draws, why it rejected them and, for contact
and path rejections, the ``body/body`` pair of the closest contact; a sampler that finds nothing
names the pairs and the ``--allow-contact`` that would let them touch.

* :class:`CylindricalSampler` - ``r, theta, z`` around a vertical axis; the paper's region
  (``r`` in [0.25, 0.45] m, ``z`` in [0.20, 0.50] m) fits only the paper's arm.
* :class:`BoxSampler` - uniform in an axis-aligned box.
* :class:`JointSpaceSampler` - FK of random in-limit joint angles (the reachable workspace); the
  default for other arms.

Region strings (``--region``, :func:`make_sampler`): ``auto``, ``cylindrical`` (the paper's),
``joint``, ``cylinder:R0,R1,Z0,Z1[,CX,CY]``, ``box:X0,X1,Y0,Y1,Z0,Z1`` (metres, world frame).
All are deterministic functions of the ``numpy.random.Generator`` they are given.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError, MpcCloneError
from mpc_clone.core.ik import IKResult, IKSolver
from mpc_clone.core.robot import paper_arm_path

# far below every success tolerance (1 cm): the IK answer must put the end effector within this
REACH_TOL = 1e-4
# a kept target's IK configuration keeps the arm this far (m) from everything it could touch
DEFAULT_CLEARANCE = 0.005
# contact-free intermediate configurations checked on the joint-space path from home
DEFAULT_PATH_POINTS = 8
REJECT_REASONS = ("ik", "contact", "path")
# contact pairs named per reason in a rejection summary (the most frequent first)
TOP_PAIRS = 3


class UnreachableTargetError(MpcCloneError, RuntimeError):
    """No reachable target was found (or a given target cannot be reached)."""


@dataclass(frozen=True)
class Target:
    position: np.ndarray  # (3,) m
    ik: IKResult  # joint target from the canonical IK start
    draws: int = 1  # points drawn to find this one (kept one included)
    rejected: dict[str, int] = field(default_factory=dict)  # reason (ik, contact, path) -> draws rejected
    # reason (contact, path) -> {"body/body" of the closest contact: draws rejected}
    rejected_pairs: dict[str, dict[str, int]] = field(default_factory=dict)
    # a moving task's whole reference (core/task.py: Reference) and the control step this target
    # stands for; None for the reach task, whose target is the position
    reference: Any = None
    step: int = 0


@dataclass(frozen=True)
class TargetCheck:
    """When a drawn point is kept (see the module docstring).

    Args:
        clearance: minimum distance (m) between the arm at the IK configuration and anything else.
        path_points: intermediate configurations checked on the joint-space path from home (0: none).
        path_clearance: clearance (m) required along that path.
    """

    clearance: float = DEFAULT_CLEARANCE
    path_points: int = DEFAULT_PATH_POINTS
    path_clearance: float = 0.0


def check_target(ik: IKSolver, p: np.ndarray, check: TargetCheck) -> tuple[IKResult, str | None]:
    """IK for ``p`` and why it is rejected (``None``: kept)."""
    res, why, _ = check_target_pair(ik, p, check)
    return res, why


def check_target_pair(ik: IKSolver, p: np.ndarray, check: TargetCheck) -> tuple[IKResult, str | None, str | None]:
    """:func:`check_target` and the ``body/body`` of the closest contact that rejected ``p`` (or None).
    The model's own contacts and allowed pairs are not contacts here (core/robot/contacts.py)."""
    robot = ik.robot
    res = ik.solve(p, q0=None)
    if not (res.converged and res.residual < REACH_TOL and robot.within_limits(res.q)):
        return res, "ik", None
    if robot.can_collide:
        hits = robot.contacts_at(res.q, check.clearance)
        if hits:
            return res, "contact", robot.body_pair(hits[0][0], hits[0][1])
        for s in np.linspace(0.0, 1.0, check.path_points + 2)[1:-1]:
            hits = robot.contacts_at(robot.home + s * (res.q - robot.home), check.path_clearance)
            if hits:
                return res, "path", robot.body_pair(hits[0][0], hits[0][1])
    return res, None, None


class _Sampler:
    name = "sampler"

    def __init__(self, ik: IKSolver, max_tries: int, check: TargetCheck | None):
        self.ik, self.max_tries = ik, max_tries
        self.check = check or TargetCheck()

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def _describe(self) -> str:
        return self.name

    def sample(self, rng: np.random.Generator) -> Target:
        rejected: dict[str, int] = {}
        pairs: dict[str, dict[str, int]] = {}
        for draws in range(1, self.max_tries + 1):
            p = self._draw(rng)
            res, why, pair = check_target_pair(self.ik, p, self.check)
            if why is None:
                return Target(position=p, ik=res, draws=draws, rejected=rejected, rejected_pairs=pairs)
            rejected[why] = rejected.get(why, 0) + 1
            if pair is not None:
                pairs.setdefault(why, {})[pair] = pairs.get(why, {}).get(pair, 0) + 1
        raise UnreachableTargetError(self._failure(rejected, pairs))

    def _failure(self, rejected: dict[str, int], pairs: dict[str, dict[str, int]] | None = None) -> str:
        why = reason_text(rejected, pairs or {}, sep=": ")
        text = (
            f"no reachable, contact-free target in {self._describe()} after {self.max_tries} draws on"
            f" {self.ik.robot.source} (rejected by {why})"
        )
        merged: dict[str, int] = {}
        for by in (pairs or {}).values():
            for k, v in by.items():
                merged[k] = merged.get(k, 0) + v
        if merged:
            top = max(merged, key=lambda k: merged[k])
            text += (
                f": if the contact of {top} belongs to the model (they touch by design), pass"
                f" --allow-contact {top.replace('/', ':')}"
            )
        return text


class CylindricalSampler(_Sampler):
    """``r`` in ``r_range``, ``theta`` in [0, 2 pi), ``z`` in ``z_range`` around ``center`` (x, y).

    Args:
        ik: IK solver of the arm.
        r_range: radius range in m.
        z_range: height range in m.
        max_tries: give up (UnreachableTargetError) after this many rejected draws.
        center: (x, y) of the cylinder's axis, m.
        check: when a drawn point is kept.
    """

    name = "cylindrical"

    def __init__(
        self,
        ik: IKSolver,
        r_range: tuple[float, float] = (0.25, 0.45),
        z_range: tuple[float, float] = (0.20, 0.50),
        max_tries: int = 200,
        center: tuple[float, float] = (0.0, 0.0),
        check: TargetCheck | None = None,
    ):
        super().__init__(ik, max_tries, check)
        self.r_range, self.z_range, self.center = r_range, z_range, center

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        r = rng.uniform(*self.r_range)
        theta = rng.uniform(0.0, 2.0 * np.pi)
        z = rng.uniform(*self.z_range)
        return np.array([self.center[0] + r * np.cos(theta), self.center[1] + r * np.sin(theta), z])

    def _describe(self) -> str:
        return f"r={self.r_range}, z={self.z_range}"

    def _failure(self, rejected: dict[str, int], pairs: dict[str, dict[str, int]] | None = None) -> str:
        hint = ""
        if self.r_range == (0.25, 0.45) and self.z_range == (0.20, 0.50):
            hint = ": this region fits the paper's arm; use the joint-space sampler or --region"
        return super()._failure(rejected, pairs) + hint


class BoxSampler(_Sampler):
    """Uniform in the box ``lower <= p <= upper`` (m, world frame).

    Args:
        ik: IK solver of the arm.
        lower: (x, y, z) lower corner.
        upper: (x, y, z) upper corner.
        max_tries: give up after this many rejected draws.
        check: when a drawn point is kept.
    """

    name = "box"

    def __init__(
        self,
        ik: IKSolver,
        lower: tuple[float, float, float],
        upper: tuple[float, float, float],
        max_tries: int = 200,
        check: TargetCheck | None = None,
    ):
        super().__init__(ik, max_tries, check)
        self.lower, self.upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.lower, self.upper)

    def _describe(self) -> str:
        return f"box {self.lower.tolist()}..{self.upper.tolist()}"


class JointSpaceSampler(_Sampler):
    """FK of uniform joint angles inside ``margin`` of each limit (fraction of the range).

    Args:
        ik: IK solver of the arm.
        margin: fraction of each joint range kept free at both ends.
        max_tries: give up after this many rejected draws.
        check: when a drawn point is kept.
    """

    name = "joint"

    def __init__(self, ik: IKSolver, margin: float = 0.1, max_tries: int = 200, check: TargetCheck | None = None):
        super().__init__(ik, max_tries, check)
        self.margin = margin

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        robot = self.ik.robot
        span = robot.upper - robot.lower
        return robot.fk(rng.uniform(robot.lower + self.margin * span, robot.upper - self.margin * span))

    def _describe(self) -> str:
        return "the joint space"


Sampler = CylindricalSampler | BoxSampler | JointSpaceSampler


def rejection_summary(targets: Iterable[tuple]) -> dict:
    """Draws, kept targets and the rejection rate (by reason) of ``(draws, rejected)`` or
    ``(draws, rejected, rejected_pairs)`` per target; ``by_pair`` (reason -> {pair: draws}, the
    most frequent first) only when some contact pair was counted."""
    draws = kept = 0
    by: dict[str, int] = {}
    pairs: dict[str, dict[str, int]] = {}
    for item in targets:
        d, rejected = item[0], item[1]
        draws, kept = draws + int(d), kept + 1
        for k, v in rejected.items():
            if v:
                by[k] = by.get(k, 0) + int(v)
        for reason, counts in (item[2] if len(item) > 2 else {}).items():
            into = pairs.setdefault(reason, {})
            for pair, v in counts.items():
                into[pair] = into.get(pair, 0) + int(v)
    out = {
        "draws": draws,
        "kept": kept,
        "rejected": draws - kept,
        "rejection_rate": (draws - kept) / draws if draws else 0.0,
        "by_reason": dict(sorted(by.items())),
    }
    if pairs:
        out["by_pair"] = {r: dict(sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))) for r, c in sorted(pairs.items())}
    return out


PAIRS_ATTR = "target_rejected_pairs"  # an episode's attribute (JSON), only when a contact pair rejected a draw


def pairs_attr(pairs: dict[str, dict[str, int]]) -> dict[str, str]:
    """``{PAIRS_ATTR: JSON}`` of a target's rejected pairs, or nothing (episodes without stay unchanged)."""
    return {PAIRS_ATTR: json.dumps(pairs, sort_keys=True)} if pairs else {}


def read_pairs_attr(attrs) -> dict[str, dict[str, int]]:
    """Inverse of :func:`pairs_attr` on an episode's attributes ({} when absent)."""
    text = attrs.get(PAIRS_ATTR, "")
    text = text.decode() if isinstance(text, bytes) else str(text)
    return json.loads(text) if text.strip() else {}


def reason_text(by_reason: dict[str, int], by_pair: dict[str, dict[str, int]] | None = None, sep: str = " ") -> str:
    """``contact 42 (turret/base 40, ...), ik 7``: counts by reason, each with its most frequent
    contact pairs (``sep`` between a name and its count)."""
    parts = []
    for k, v in sorted(by_reason.items()):
        counts = sorted(((by_pair or {}).get(k) or {}).items(), key=lambda kv: (-kv[1], kv[0]))
        names = ", ".join(f"{p}{sep}{n}" for p, n in counts[:TOP_PAIRS])
        more = ", ..." if len(counts) > TOP_PAIRS else ""
        parts.append(f"{k}{sep}{v}" + (f" ({names}{more})" if names else ""))
    return ", ".join(parts)


def parse_region(text: str) -> tuple[str, tuple[float, ...]]:
    """``(kind, numbers)`` of a region string; InputError naming the problem."""
    text = str(text).strip()
    if text in ("auto", "cylindrical", "joint"):
        return text, ()
    kind, _, rest = text.partition(":")
    try:
        nums = tuple(float(v) for v in rest.split(",")) if rest else ()
    except ValueError as exc:
        raise InputError(f"region {text!r}: the numbers after {kind}: must be comma-separated metres") from exc
    if kind == "cylinder":
        if len(nums) not in (4, 6):
            raise InputError(f"region {text!r}: cylinder takes R0,R1,Z0,Z1[,CX,CY] (m)")
        if not (0 <= nums[0] < nums[1] and nums[2] < nums[3]):
            raise InputError(f"region {text!r}: needs 0 <= R0 < R1 and Z0 < Z1")
        return kind, nums
    if kind == "box":
        if len(nums) != 6:
            raise InputError(f"region {text!r}: box takes X0,X1,Y0,Y1,Z0,Z1 (m)")
        if not (nums[0] <= nums[1] and nums[2] <= nums[3] and nums[4] <= nums[5]):
            raise InputError(f"region {text!r}: needs X0 <= X1, Y0 <= Y1 and Z0 <= Z1 (a flat box suits a planar arm)")
        return kind, nums
    raise InputError(
        f"unknown target region {text!r}: use auto, cylindrical (the paper's), joint,"
        " cylinder:R0,R1,Z0,Z1[,CX,CY] or box:X0,X1,Y0,Y1,Z0,Z1"
    )


def make_sampler(kind: str, ik: IKSolver, check: TargetCheck | None = None) -> Sampler:
    """The sampler of a region string (see the module docstring).

    ``auto`` is the paper's cylinder on the paper's arm and the joint-space sampler elsewhere.
    """
    name, nums = parse_region(kind)  # InputError (a ValueError) on a malformed string
    if name == "auto":
        name = "cylindrical" if ik.robot.xml == paper_arm_path().read_text() else "joint"
    if name == "cylindrical":
        return CylindricalSampler(ik, check=check)
    if name == "joint":
        return JointSpaceSampler(ik, check=check)
    if name == "cylinder":
        center = (nums[4], nums[5]) if len(nums) == 6 else (0.0, 0.0)
        return CylindricalSampler(ik, (nums[0], nums[1]), (nums[2], nums[3]), center=center, check=check)
    return BoxSampler(ik, nums[0::2], nums[1::2], check=check)
