"""The offset-free expert's disturbance observer, and its parameters as policies and runtimes see them.

:class:`DisturbanceObserver` is the one implementation: the offset-free expert
(:class:`~mpc_clone.core.expert.Expert`) runs it before each decision, and the observation mode
``joint_error_observer`` (:mod:`mpc_clone.core.observation`) runs the same code in closed loop, so
a policy sees the numbers the expert computed. :class:`ObserverParams` (gain, delay, control
period) is what checkpoints and export manifests record so that any runner builds the same one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError


@dataclass(frozen=True)
class ObserverParams:
    """The parameters of a :class:`DisturbanceObserver`: everything a runner needs to build it.

    Args:
        gain: correction per control step, in (0, 1].
        delay: assumed actuation delay in control periods (whole, >= 0).
        dt: control period, s.
    """

    gain: float
    delay: int
    dt: float

    def __post_init__(self) -> None:
        if not 0 < float(self.gain) <= 1:
            raise InputError(f"observer gain must be in (0, 1], got {self.gain!r}")
        d = self.delay
        if isinstance(d, bool) or not isinstance(d, (int, float)) or d != int(d) or d < 0:
            raise InputError(f"observer delay must be whole control periods >= 0, got {self.delay!r}")
        if not float(self.dt) > 0:
            raise InputError(f"observer dt must be > 0 s, got {self.dt!r}")
        object.__setattr__(self, "gain", float(self.gain))
        object.__setattr__(self, "delay", int(self.delay))
        object.__setattr__(self, "dt", float(self.dt))

    def to_dict(self) -> dict[str, Any]:
        return {"gain": self.gain, "delay": self.delay, "dt": self.dt}

    @classmethod
    def from_dict(cls, d: Any, where: str = "observer") -> ObserverParams:
        """From a record ``{gain, delay, dt}`` (a checkpoint's hparams, a manifest's ``observer``);
        anything else is one :class:`InputError` naming ``where``."""
        if isinstance(d, ObserverParams):
            return d
        if not isinstance(d, dict) or set(d) - {"gain", "delay", "dt"} or not {"gain", "delay", "dt"} <= set(d):
            raise InputError(f"{where} must be a record {{gain, delay, dt}}, got {d!r}")
        try:
            return cls(gain=d["gain"], delay=d["delay"], dt=d["dt"])
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from exc

    def make(self, n: int) -> DisturbanceObserver:
        return DisturbanceObserver(n, self.dt, self.gain, self.delay)


class DisturbanceObserver:
    """A Luenberger observer of one integrating acceleration disturbance per joint.

    The MPC's model is ``qd+ = qd + dt (u + d)`` with ``d`` constant: at each decision the
    residual of the last period, ``r = (qd_k - qd_{k-1}) / dt - u_{k-1} - d``, corrects the
    estimate ``d += gain * r`` (the observer of the augmented model's velocity channel; with a
    full state measurement its error decays as ``(1 - gain)^k``). ``u_{k-1}`` is the command the
    simulation executed (``sim.last_command``: DART's noise included, so the estimate is not
    corrupted by it); after a reset (no period elapsed, as when :func:`label_states` labels
    states one by one) the estimate is held. With an assumed ``delay`` of D periods, the command
    that acted is the one sent D periods earlier (zeros before the first), and :meth:`predict`
    carries the measured state through the D commands still in flight.

    Args:
        n: joints.
        dt: control period, s.
        gain: correction per step in (0, 1].
        delay: assumed actuation delay in control periods.
    """

    def __init__(self, n: int, dt: float, gain: float, delay: int = 0):
        self.n, self.dt, self.gain, self.delay = n, float(dt), float(gain), int(delay)
        self.reset()

    def reset(self) -> None:
        self.d = np.zeros(self.n)
        self._last: np.ndarray | None = None
        self._sent: list[np.ndarray] = [np.zeros(self.n) for _ in range(self.delay)]

    def update(self, x: np.ndarray, executed: np.ndarray | None) -> np.ndarray:
        """The estimate at the measured state ``x = [q, qd]`` (before this step's decision), after
        the period in which ``executed`` was sent from the last recorded state (None: no period)."""
        if self._last is not None and executed is not None:
            self._sent[-1] = np.asarray(executed, dtype=float)  # what was sent, DART's noise included
            residual = (x[self.n :] - self._last) / self.dt - self._sent[-1 - self.delay] - self.d
            self.d = self.d + self.gain * residual
        return self.d

    def predict(self, x: np.ndarray) -> np.ndarray:
        """``x`` carried through the commands sent but not executed yet (``x`` itself without delay)."""
        if not self.delay:
            return x
        q, qd = np.array(x[: self.n], dtype=float), np.array(x[self.n :], dtype=float)
        for u in self._sent[-self.delay :]:
            q, qd = q + self.dt * qd, qd + self.dt * (u + self.d)
        return np.concatenate([q, qd])

    def record(self, x: np.ndarray, u: np.ndarray) -> None:
        """The decision ``u`` taken at ``x`` (the next residual starts from ``x``)."""
        self._last = np.array(x[self.n :], dtype=float)
        sent = np.array(u, dtype=float)
        self._sent = [*self._sent[-self.delay :], sent] if self.delay else [sent]


class ReplayedObserver:
    """A :class:`DisturbanceObserver`'s place where its estimates are known: the ``t``-th decision
    after a reset uses the stored estimate ``disturbance[t]`` and, with a delay assumed, starts its
    MPC from the stored start state ``predicted[t]`` moved by the state's offset from ``states[t]``
    carried through the delay (``predict`` is linear in the state: ``q + D dt qd``, ``qd``).

    What relabelling an offset-free expert's demonstration needs: a perturbed copy of state ``t``
    is labelled with the estimate the expert had there, not one a lone state cannot give.

    Args:
        like: the observer it replaces (its joints, control period and assumed delay).
        disturbance: ``(T, n)`` the estimate of each decision (the data's ``disturbance``).
        states: ``(T, 2n)`` the states the estimates were made at.
        predicted: ``(T, 2n)`` the MPC's start states there (the data's ``predicted``; needed with a delay).
    """

    def __init__(self, like: DisturbanceObserver, disturbance: np.ndarray, states: np.ndarray,
                 predicted: np.ndarray | None = None):  # fmt: skip
        self.n, self.dt, self.gain, self.delay = like.n, like.dt, like.gain, like.delay
        if self.delay and predicted is None:
            raise ValueError("replaying an observer that assumes a delay needs the stored start states (predicted)")
        self._d, self._x = np.asarray(disturbance, dtype=float), np.asarray(states, dtype=float)
        self._p = None if predicted is None else np.asarray(predicted, dtype=float)
        self.reset()

    def reset(self) -> None:
        self._t = 0
        self.d = np.zeros(self.n)

    def update(self, x: np.ndarray, executed: np.ndarray | None) -> np.ndarray:
        self.d = self._d[self._t].copy()
        return self.d

    def predict(self, x: np.ndarray) -> np.ndarray:
        return self.start_state(self._t, x)

    def start_state(self, t: int, x: np.ndarray) -> np.ndarray:
        """The MPC's start at state ``x`` standing for stored state ``t`` (``x`` itself without a delay)."""
        if not self.delay:
            return np.asarray(x, dtype=float)
        dx = np.asarray(x, dtype=float) - self._x[t]
        return self._p[t] + np.concatenate([dx[: self.n] + self.delay * self.dt * dx[self.n :], dx[self.n :]])

    def record(self, x: np.ndarray, u: np.ndarray) -> None:
        self._t += 1
