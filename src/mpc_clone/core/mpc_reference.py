"""The paper's own MPC formulation, kept as a reference: CasADi ``Opti("conic")`` + OSQP.

States and controls are both decision variables with the dynamics as equality constraints, and
every call sets the parameter values and calls ``Opti.solve`` (which rebuilds the QP matrices
inside CasADi each time). Used by the tests (same first control as :class:`LinearMPC`) and by the
benchmarks as the baseline; not used on any hot path.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from mpc_clone.core.interrupts import deferred, solver_interrupted
from mpc_clone.core.mpc import MPCParams, MPCSolution, cost_weights, double_integrator

# OSQP settings of the two variants. "paper": what the original code ran (CasADi's OSQP plugin
# with OSQP's own defaults: eps_abs = eps_rel = 1e-3, no polishing, at most 4000 iterations) on
# box bounds only. "strict": tight tolerances and polishing, for checking the fast MPC's optimum.
SETTINGS = {
    "paper": {"verbose": False},
    "strict": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000, "polishing": True},
}


class ReferenceMPC:
    """Paper-style Opti MPC.

    Args:
        n: number of joints.
        params: shared with the fast MPC.
        settings: ``strict`` (default: the same constraints as :class:`LinearMPC`, torque rows
            included, OSQP to 1e-9 with polishing) or ``paper`` (the original formulation and
            settings: ``|u| <= u_max`` only, OSQP defaults; torque arguments are ignored).
    """

    def __init__(self, n: int, params: MPCParams | None = None, settings: str = "strict"):
        if settings not in SETTINGS:
            raise ValueError(f"settings must be one of {tuple(SETTINGS)}, got {settings!r}")
        self.settings = settings
        self.torque_rows = settings == "strict"
        self.n = n
        self.params = p = params or MPCParams()
        a, b = double_integrator(n, p.dt, p.discretization)
        qm, rm, qn = cost_weights(n, p)
        opti = ca.Opti("conic")
        x = opti.variable(2 * n, p.horizon + 1)
        u = opti.variable(n, p.horizon)
        self._x0 = opti.parameter(2 * n)
        self._xref = opti.parameter(2 * n)
        self._tmap = opti.parameter(n, n)
        self._lo = opti.parameter(n)
        self._hi = opti.parameter(n)
        cost = 0
        for k in range(p.horizon):
            dx = x[:, k] - self._xref
            cost += ca.mtimes([dx.T, qm, dx]) + ca.mtimes([u[:, k].T, rm, u[:, k]])
            opti.subject_to(x[:, k + 1] == ca.mtimes(a, x[:, k]) + ca.mtimes(b, u[:, k]))
            opti.subject_to(opti.bounded(-p.u_max, u[:, k], p.u_max))
            if self.torque_rows:
                opti.subject_to(opti.bounded(self._lo, ca.mtimes(self._tmap, u[:, k]), self._hi))
        dx = x[:, p.horizon] - self._xref
        cost += ca.mtimes([dx.T, qn, dx])
        opti.subject_to(x[:, 0] == self._x0)
        opti.minimize(cost)
        opti.solver("osqp", {"error_on_fail": False, "print_time": False}, dict(SETTINGS[settings]))
        self._opti = opti
        self._u = u

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        torque_map: np.ndarray | None = None,
        tau_lo: np.ndarray | None = None,
        tau_hi: np.ndarray | None = None,
    ) -> MPCSolution:
        n, big = self.n, 1e9
        opti = self._opti
        t0 = time.perf_counter()
        opti.set_value(self._x0, x0)
        opti.set_value(self._xref, x_ref)
        opti.set_value(self._tmap, np.eye(n) if torque_map is None else torque_map)
        opti.set_value(self._lo, np.full(n, -big) if tau_lo is None else tau_lo)
        opti.set_value(self._hi, np.full(n, big) if tau_hi is None else tau_hi)
        with deferred():  # OSQP's own SIGINT handler never takes a Ctrl-C: it arrives after the solve
            sol = opti.solve()
        stats = sol.stats()
        if "interrupt" in str(stats.get("return_status", "")).lower():  # OSQP caught Ctrl-C (CasADi's plugin)
            solver_interrupted("a paper-style MPC solve was interrupted (Ctrl-C)")
        plan = np.asarray(sol.value(self._u), dtype=float).reshape(n, -1).T
        elapsed = time.perf_counter() - t0
        solved = bool(stats.get("success", False))
        return MPCSolution(
            u=plan[0].copy(),
            solved=solved,
            status=str(stats.get("return_status", "unknown")),
            solve_time_s=elapsed,
            iterations=int(stats.get("iter_count", -1) or -1),
            plan=plan,
        )
