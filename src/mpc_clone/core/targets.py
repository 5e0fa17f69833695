"""Target samplers: a target is kept only when the IK reaches it within joint limits.

* :class:`CylindricalSampler` - the paper's region (r, theta, z), fits only the paper's arm.
* :class:`JointSpaceSampler` - FK of random in-limit joint angles; the default for other arms.

Both are deterministic functions of the ``numpy.random.Generator`` they are given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_clone.core.errors import MpcCloneError
from mpc_clone.core.ik import IKResult, IKSolver
from mpc_clone.core.robot import paper_arm_path

# far below every success tolerance (1 cm): the IK answer must put the end effector within this
REACH_TOL = 1e-4


class UnreachableTargetError(MpcCloneError, RuntimeError):
    """No reachable target was found (or a given target cannot be reached)."""


@dataclass(frozen=True)
class Target:
    position: np.ndarray  # (3,) m
    ik: IKResult  # joint target from the canonical IK start


def _accept(ik: IKSolver, p: np.ndarray) -> Target | None:
    res = ik.solve(p, q0=None)
    if res.converged and res.residual < REACH_TOL and ik.robot.within_limits(res.q):
        return Target(position=p, ik=res)
    return None


class CylindricalSampler:
    """Paper region: r in [0.25, 0.45] m, theta in [0, 2 pi), z in [0.20, 0.50] m.

    Args:
        ik: IK solver of the arm.
        r_range: radius range in m.
        z_range: height range in m.
        max_tries: give up (UnreachableTargetError) after this many rejected draws.
    """

    name = "cylindrical"

    def __init__(
        self,
        ik: IKSolver,
        r_range: tuple[float, float] = (0.25, 0.45),
        z_range: tuple[float, float] = (0.20, 0.50),
        max_tries: int = 200,
    ):
        self.ik = ik
        self.r_range, self.z_range, self.max_tries = r_range, z_range, max_tries

    def sample(self, rng: np.random.Generator) -> Target:
        for _ in range(self.max_tries):
            r = rng.uniform(*self.r_range)
            theta = rng.uniform(0.0, 2.0 * np.pi)
            z = rng.uniform(*self.z_range)
            t = _accept(self.ik, np.array([r * np.cos(theta), r * np.sin(theta), z]))
            if t is not None:
                return t
        raise UnreachableTargetError(
            f"no reachable target in r={self.r_range}, z={self.z_range} after {self.max_tries} draws "
            f"on {self.ik.robot.source}: this region fits the paper's arm; use the joint-space sampler"
        )


class JointSpaceSampler:
    """FK of uniform joint angles inside ``margin`` of each limit (fraction of the range).

    Args:
        ik: IK solver of the arm.
        margin: fraction of each joint range kept free at both ends.
        max_tries: give up after this many rejected draws.
    """

    name = "joint"

    def __init__(self, ik: IKSolver, margin: float = 0.1, max_tries: int = 200):
        self.ik, self.margin, self.max_tries = ik, margin, max_tries

    def sample(self, rng: np.random.Generator) -> Target:
        robot = self.ik.robot
        span = robot.upper - robot.lower
        lo, hi = robot.lower + self.margin * span, robot.upper - self.margin * span
        for _ in range(self.max_tries):
            t = _accept(self.ik, robot.fk(rng.uniform(lo, hi)))
            if t is not None:
                return t
        raise UnreachableTargetError(f"IK reached none of {self.max_tries} joint-space targets on {robot.source}")


def make_sampler(kind: str, ik: IKSolver) -> CylindricalSampler | JointSpaceSampler:
    """``"cylindrical"``, ``"joint"`` or ``"auto"`` (cylindrical on the paper's arm, joint elsewhere)."""
    if kind == "auto":
        kind = "cylindrical" if ik.robot.xml == paper_arm_path().read_text() else "joint"
    if kind == "cylindrical":
        return CylindricalSampler(ik)
    if kind == "joint":
        return JointSpaceSampler(ik)
    raise ValueError(f"target sampler must be 'cylindrical', 'joint' or 'auto', got {kind!r}")
