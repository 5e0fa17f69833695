"""Actuator laws: an actuator whose force is affine in its control, read from the MjModel.

``force = gain * ctrl + bias`` with ``gain = g0 + g1 l + g2 v`` and ``bias = b0 + b1 l + b2 v``
(MuJoCo's ``motor``, ``position``, ``velocity`` and ``general`` with fixed/affine gain and bias, no
activation dynamics); the simulation inverts each actuator's own law to apply the torque the
expert wants.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

ACTUATOR_KINDS = ("motor", "position", "velocity", "general")


@dataclass(frozen=True)
class AffineActuator:
    """An actuator whose force is affine in its control, on a joint transmission.

    ``force = (g0 + g1 l + g2 v) ctrl + (b0 + b1 l + b2 v)`` with ``l, v`` the actuator length
    and velocity (``gear * q``, ``gear * qd``), clamped to ``force_range``; joint torque
    ``gear * force``.
    """

    actuator_id: int
    name: str
    kind: str  # motor, position, velocity or general
    gear: float  # transmission gear (actuator_gear[0])
    gain: tuple[float, float, float]
    bias: tuple[float, float, float]
    ctrl_range: tuple[float, float]  # (-inf, inf) when not limited
    force_range: tuple[float, float]

    @property
    def plain_motor(self) -> bool:
        """Force = g0 * ctrl exactly (the fast path of the simulation)."""
        return self.gain[1:] == (0.0, 0.0) and self.bias == (0.0, 0.0, 0.0)

    @property
    def servo(self) -> bool:
        """Position feedback in the bias (``position`` and its relatives)."""
        return self.bias[1] != 0.0 and self.gain[1:] == (0.0, 0.0)

    @property
    def law(self) -> tuple[float, ...]:
        """The law's constants as plain floats, the argument of :func:`affine_law`:
        ``(g0, g1, g2, b0, b1, b2, gear, ctrl_lo, ctrl_hi, force_lo, force_hi)``."""
        return (*self.gain, *self.bias, self.gear, *self.ctrl_range, *self.force_range)

    def torque_interval(self, length: float, velocity: float) -> tuple[float, float]:
        """Joint torques this actuator can apply now (within ctrlrange and forcerange)."""
        _, _, t_lo, t_hi = affine_law(self.law, length, velocity)
        return t_lo, t_hi


def affine_law(law: tuple[float, ...], length: float, velocity: float) -> tuple[float, float, float, float]:
    """``(gain, bias, lowest, highest joint torque)`` of an affine actuator at its length and velocity.

    The one statement of the law (the simulation's substep loop calls it for every actuator that is
    not a plain motor): ``force = gain * ctrl + bias``, ctrl within ctrlrange, the force clamped to
    forcerange (as MuJoCo clamps it), joint torque ``gear * force``. The control that gives a joint
    torque ``tau`` inside the interval is ``(tau / gear - bias) / gain``. Plain floats, no NumPy:
    this runs at every physics substep.

    Args:
        law: :attr:`AffineActuator.law`.
        length: the actuator length (``gear * q`` on a joint transmission).
        velocity: the actuator velocity (``gear * qd``).
    """
    g0, g1, g2, b0, b1, b2, gear, c_lo, c_hi, f_lo, f_hi = law
    gain = g0 + g1 * length + g2 * velocity
    bias = b0 + b1 * length + b2 * velocity
    if gain:
        f1, f2 = gain * c_lo + bias, gain * c_hi + bias
        if f1 > f2:
            f1, f2 = f2, f1
    else:
        f1 = f2 = bias
    f1 = min(max(f1, f_lo), f_hi)  # MuJoCo clamps the force itself: the interval clamped, not emptied
    f2 = min(max(f2, f_lo), f_hi)
    if gear > 0:
        return gain, bias, gear * f1, gear * f2
    return gain, bias, gear * f2, gear * f1


def affine_actuator(m: mujoco.MjModel, a: int) -> tuple[AffineActuator | None, str]:
    """The actuator as an :class:`AffineActuator`, or (None, why it cannot be inverted)."""
    name = m.actuator(a).name or f"actuator#{a}"
    if int(m.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
        return None, "its transmission is not a joint"
    if int(m.actuator_dyntype[a]) != int(mujoco.mjtDyn.mjDYN_NONE):
        dyn = mujoco.mjtDyn(int(m.actuator_dyntype[a])).name
        return None, f"it has activation dynamics ({dyn}): its force is not a function of the current control"
    gaintype, biastype = int(m.actuator_gaintype[a]), int(m.actuator_biastype[a])
    if gaintype not in (int(mujoco.mjtGain.mjGAIN_FIXED), int(mujoco.mjtGain.mjGAIN_AFFINE)):
        return None, f"its gain type {mujoco.mjtGain(gaintype).name} is not affine"
    if biastype not in (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE)):
        return None, f"its bias type {mujoco.mjtBias(biastype).name} is not affine"
    if hasattr(m, "actuator_delay") and float(m.actuator_delay[a]) != 0.0:
        return None, "it has a control delay"
    if hasattr(m, "actuator_ctrlnum") and int(m.actuator_ctrlnum[a]) != 1:
        return None, f"it takes {int(m.actuator_ctrlnum[a])} controls"
    g = tuple(float(v) for v in m.actuator_gainprm[a, :3])
    if gaintype == int(mujoco.mjtGain.mjGAIN_FIXED):
        g = (g[0], 0.0, 0.0)
    b = (0.0, 0.0, 0.0)
    if biastype == int(mujoco.mjtBias.mjBIAS_AFFINE):
        b = tuple(float(v) for v in m.actuator_biasprm[a, :3])
    if g[0] == 0.0:
        return None, "its gain is zero at rest (a damper): it cannot apply a torque on demand"
    gear = float(m.actuator_gear[a, 0])
    if gear == 0.0:
        return None, "its gear is zero"
    inf = float("inf")
    c_rng = tuple(float(v) for v in m.actuator_ctrlrange[a]) if m.actuator_ctrllimited[a] else (-inf, inf)
    f_rng = tuple(float(v) for v in m.actuator_forcerange[a]) if m.actuator_forcelimited[a] else (-inf, inf)
    if b == (0.0, 0.0, 0.0) and g[1:] == (0.0, 0.0):
        kind = "motor"
    elif g[1:] == (0.0, 0.0) and b[0] == 0.0 and b[1] == -g[0]:
        kind = "position"
    elif g[1:] == (0.0, 0.0) and b[:2] == (0.0, 0.0) and b[2] == -g[0]:
        kind = "velocity"
    else:
        kind = "general"
    return AffineActuator(a, name, kind, gear, g, b, c_rng, f_rng), ""


@dataclass(frozen=True)
class HeldActuator:
    """An actuator that is not the arm's: how the simulation drives it."""

    actuator: AffineActuator
    joint_id: int
    qpos_adr: int
    dof_adr: int
    # "servo": constant control at its initial length (a servo off the arm's chain, e.g. a finger);
    # "pd": held by a gravity-compensated PD through the actuator's law; "free": zero actuator force
    mode: str
