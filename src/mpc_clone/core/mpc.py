"""Linear MPC on the double integrator (paper Eq. 6-9): CasADi builds one QP once, OSQP solves it.

Model: ``q_dd = u`` per joint, forward Euler with period ``dt`` (the paper's)::

    q_{k+1}  = q_k  + dt * qd_k
    qd_{k+1} = qd_k + dt * u_k

or, with ``discretization="zoh"``, the exact zero-order hold of the double integrator
(``q_{k+1} = q_k + dt qd_k + dt^2/2 u_k``): what the simulation does with a held ``u``; it halves
the error of tracking a moving reference (Euler lags by the missing ``dt^2/2 u`` every step).

Cost: ``sum_{k=0}^{N-1} |x_k - x_ref|_Q^2 + |u_k|_R^2 + |x_N - x_ref|_QN^2``; a tracking task
gives one reference per step instead, ``x_ref_0 .. x_ref_N`` (the reference over the horizon, its
preview), and the same Hessian with a second gradient map; its feed-forward ``u_ref_k`` (the
reference's acceleration) turns the control cost into ``|u_k - u_ref_k|_R^2``, so following a
moving reference costs nothing (without it the control penalty makes the MPC lag).

The states are eliminated (condensed QP in the N*n controls). CasADi writes the cost
symbolically; its Hessian (constant) and its gradient at U = 0 (linear in ``[x0, x_ref]``) are
extracted once, so each control step is one matrix-vector product plus an OSQP solve with only
``q``, the bounds and (optionally) the torque map updated, warm-started from the shifted plan.

Constraints per step k, both of them boxes that the caller may move every solve:

* ``u_min <= u_k <= u_max`` (the paper's |u| <= 50);
* ``tau_lo <= T u_k <= tau_hi`` where ``T`` is an n x n *torque map*: how the applied joint torque
  depends on u beyond a known offset. With ``T = I`` and ``tau = tau_limit - bias`` this keeps
  ``u + qfrc_bias`` inside the actuator limits (``bias`` actuation); with ``T = M(q)`` it keeps
  ``M u + bias`` inside them (``computed_torque`` actuation). Labels are then feasible by design.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from mpc_clone.core.errors import InputError
from mpc_clone.core.interrupts import deferred, solver_interrupted

DISCRETIZATIONS = ("euler", "zoh")


@dataclass(frozen=True)
class MPCParams:
    """Paper values by default (SPEC section 2)."""

    dt: float = 0.05
    horizon: int = 20
    q_weight: tuple[float, float] = (200.0, 20.0)  # (position, velocity) diagonal of Q
    r_weight: float = 1.0
    qn_weight: tuple[float, float] = (1000.0, 100.0)  # terminal
    u_max: float = 50.0
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    max_iter: int = 4000
    discretization: str = "euler"  # or "zoh" (see the module docstring)

    def __post_init__(self) -> None:
        if self.discretization not in DISCRETIZATIONS:
            raise InputError(f"MPC discretization must be one of {DISCRETIZATIONS}, got {self.discretization!r}")

    def to_dict(self) -> dict:
        """Every field; the default Euler model is left out (records from before the option)."""
        d = asdict(self)
        if d["discretization"] == "euler":
            d.pop("discretization")
        return d


@dataclass
class MPCSolution:
    u: np.ndarray  # first control (n,)
    solved: bool
    status: str
    solve_time_s: float
    iterations: int
    plan: np.ndarray = field(repr=False)  # (N, n) full control sequence


def double_integrator(n: int, dt: float, discretization: str = "euler") -> tuple[np.ndarray, np.ndarray]:
    """Discrete (A, B) of the double integrator for n joints: forward Euler, or the exact ZOH."""
    eye = np.eye(n)
    a = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
    top = 0.5 * dt * dt * eye if discretization == "zoh" else np.zeros((n, n))
    b = np.vstack([top, dt * eye])
    return a, b


def cost_weights(n: int, params: MPCParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = np.diag([params.q_weight[0]] * n + [params.q_weight[1]] * n)
    qn = np.diag([params.qn_weight[0]] * n + [params.qn_weight[1]] * n)
    r = params.r_weight * np.eye(n)
    return q, r, qn


# (n, repr(params), per_step) -> the condensed cost's (hessian, gradient map): LinearMPC._condense
_CONDENSED: dict[tuple[int, str, bool], tuple[np.ndarray, np.ndarray]] = {}


class LinearMPC:
    """Fast condensed MPC; build once per arm.

    Two OSQP problems share the condensed cost and are set up on first use: one for an identity
    torque map (a single box per control, the u_max box and the torque box intersected) and one
    for a dense map (box rows plus the n x n map blocks, whose values are updated when the map
    changes).

    Args:
        n: number of joints.
        params: horizon, weights, bounds and solver tolerances.
    """

    def __init__(self, n: int, params: MPCParams | None = None):
        self.n = n
        self.params = p = params or MPCParams()
        self._nu = n * p.horizon
        self._hessian, self._grad_map = self._condense(n, p)
        self._p_upper = sp.triu(sp.csc_matrix(self._hessian), format="csc")
        self._solvers: dict[str, osqp.OSQP] = {}
        self._u_box = np.full(self._nu, p.u_max)
        self._prev: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # kind -> (x, y) for warm starts
        self._last_map: np.ndarray | None = None
        self._ax_template: np.ndarray | None = None
        self._ax_index: np.ndarray | None = None
        self._box: tuple[np.ndarray, np.ndarray] | None = None  # (lower, upper) of u in a shifted solve
        self._seq_map: np.ndarray | None = None  # gradient map of a per-step reference, built on first use
        self._u_ref: np.ndarray | None = None  # this solve's feed-forward (N * n,), or None

    @staticmethod
    def _condense(n: int, p: MPCParams, per_step: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Hessian and gradient map of the condensed cost (read-only arrays), written in CasADi;
        ``per_step``: the gradient map of ``[x0, x_ref_0, ..., x_ref_N]`` (a reference per step)
        instead. A function of ``(n, p, per_step)`` alone, so built once per process: an expert is
        made per episode, and building them was 10 ms of every episode's 0.1 s."""
        key = (n, repr(p), per_step)
        if key not in _CONDENSED:
            h, g = LinearMPC._build_condensed(n, p, per_step)
            h.flags.writeable = g.flags.writeable = False
            _CONDENSED[key] = (h, g)
        return _CONDENSED[key]

    @staticmethod
    def _build_condensed(n: int, p: MPCParams, per_step: bool) -> tuple[np.ndarray, np.ndarray]:
        a_np, b_np = double_integrator(n, p.dt, p.discretization)
        q_np, r_np, qn_np = cost_weights(n, p)
        u = ca.SX.sym("U", n * p.horizon)
        x0 = ca.SX.sym("x0", 2 * n)
        refs = [ca.SX.sym(f"xref{k}", 2 * n) for k in range(p.horizon + 1)] if per_step else [ca.SX.sym("xref", 2 * n)]
        a, b, qm, rm, qn = (ca.DM(m) for m in (a_np, b_np, q_np, r_np, qn_np))
        x = x0
        cost = 0
        for k in range(p.horizon):
            uk = u[k * n : (k + 1) * n]
            dx = x - refs[k if per_step else 0]
            cost += ca.dot(dx, ca.mtimes(qm, dx)) + ca.dot(uk, ca.mtimes(rm, uk))
            x = ca.mtimes(a, x) + ca.mtimes(b, uk)
        dx = x - refs[-1]
        cost += ca.dot(dx, ca.mtimes(qn, dx))
        hess, grad = ca.hessian(cost, u)
        params = ca.vertcat(x0, *refs)
        grad_at_zero = ca.substitute(grad, u, ca.DM.zeros(u.shape))
        grad_map = ca.jacobian(grad_at_zero, params)
        f = ca.Function("condense", [params], [hess, grad_map])
        h_dm, g_dm = f(ca.DM.zeros(params.shape))
        return np.array(h_dm), np.array(g_dm)

    def _solver(self, kind: str) -> osqp.OSQP:
        if kind in self._solvers:
            return self._solvers[kind]
        n, nu, p = self.n, self._nu, self.params
        if kind == "identity":
            a = sp.identity(nu, format="csc")
        else:
            a_map = sp.block_diag([sp.csc_matrix(np.ones((n, n)))] * p.horizon, format="csc")
            a = sp.vstack([sp.identity(nu, format="csc"), a_map], format="csc")
            self._ax_template = a.data.copy()
            self._ax_index = self._map_positions(a)
        solver = osqp.OSQP()
        solver.setup(
            P=self._p_upper,
            q=np.zeros(nu),
            A=a,
            l=np.full(a.shape[0], -1e20),
            u=np.full(a.shape[0], 1e20),
            eps_abs=p.eps_abs,
            eps_rel=p.eps_rel,
            max_iter=p.max_iter,
            polishing=False,
            check_termination=5,
            warm_starting=True,
            verbose=False,
        )
        self._solvers[kind] = solver
        return solver

    def _map_positions(self, a: sp.csc_matrix) -> np.ndarray:
        """Index into A.data of every (k, row, col) entry of the torque-map blocks."""
        n, nu = self.n, self._nu
        index = np.empty((self.params.horizon, n, n), dtype=np.int64)
        for col in range(nu):
            for pos in range(a.indptr[col], a.indptr[col + 1]):
                row = a.indices[pos]
                if row >= nu:
                    k, r_in = divmod(row - nu, n)
                    index[k, r_in, col - k * n] = pos
        return index

    def reset(self) -> None:
        """Start a new episode: forget warm starts and OSQP's adapted rho.

        The solvers are set up again (well under a millisecond), so an episode's controls depend on
        that episode alone, never on what this object solved before: data made by any number of
        workers is identical.
        """
        self._prev.clear()
        self._solvers.clear()
        self._last_map = None

    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        torque_map: np.ndarray | None = None,
        tau_lo: np.ndarray | None = None,
        tau_hi: np.ndarray | None = None,
        u_shift: np.ndarray | None = None,
        u_ref: np.ndarray | None = None,
    ) -> MPCSolution:
        """Solve from state ``x0`` (2n,) towards ``x_ref`` (2n,). A Ctrl-C during the solve is
        raised when it ends (:func:`~mpc_clone.core.interrupts.deferred`), never an unsolved step.

        Args:
            x0: current ``[q, qd]``.
            x_ref: reference ``[q_des, 0]`` (2n,), or one per step of the horizon ``(N + 1, 2n)``
                (a tracking task's preview: ``[q_ref(t + k), qd_ref(t + k)]``).
            torque_map: n x n matrix T of the constraint ``tau_lo <= T u_k <= tau_hi``; the
                identity when ``None``.
            tau_lo: lower bound (n,); unbounded when ``None``.
            tau_hi: upper bound (n,); unbounded when ``None``.
            u_shift: the steady-state control ``u_s`` (n,) of offset-free MPC: the QP is solved in
                ``du = u - u_s`` (cost ``|du|_R^2``, every bound on ``u`` moved by ``u_s``) and
                ``u = du + u_s`` returned; with the disturbance estimate ``d`` of the model
                ``qdd = u + d``, ``u_s = -d`` holds ``x_ref`` exactly (Pannocchia & Rawlings 2003).
            u_ref: a tracking reference's feed-forward ``(N, n)``: the cost penalises
                ``|u_k - u_ref_k|_R^2`` instead of ``|u_k|_R^2``.
        """
        self._u_ref = None if u_ref is None else np.asarray(u_ref, dtype=float).ravel()
        with deferred():
            if u_shift is None:
                return self._solve(x0, x_ref, torque_map, tau_lo, tau_hi)
            return self._solve_shifted(x0, x_ref, torque_map, tau_lo, tau_hi, np.asarray(u_shift, dtype=float))

    def _solve_shifted(self, x0, x_ref, torque_map, tau_lo, tau_hi, shift: np.ndarray) -> MPCSolution:
        """:meth:`_solve` in ``du = u - shift``: the u box and the torque bounds move by ``shift``."""
        n = self.n
        tmap = np.eye(n) if torque_map is None else np.asarray(torque_map, dtype=float)
        offset = tmap @ shift
        lo = None if tau_lo is None else np.asarray(tau_lo, dtype=float) - offset
        hi = None if tau_hi is None else np.asarray(tau_hi, dtype=float) - offset
        box = self._u_box
        self._box = (-box - np.resize(shift, self._nu), box - np.resize(shift, self._nu))
        if self._u_ref is not None:  # the feed-forward in du as well: |du - (u_ref - shift)|_R^2
            self._u_ref = self._u_ref - np.resize(shift, self._nu)
        try:
            sol = self._solve(x0, x_ref, torque_map, lo, hi)
        finally:
            self._box = None
        sol.u = sol.u + shift
        sol.plan = sol.plan + shift
        return sol

    def _solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        torque_map: np.ndarray | None,
        tau_lo: np.ndarray | None,
        tau_hi: np.ndarray | None,
    ) -> MPCSolution:
        n, p = self.n, self.params
        t0 = time.perf_counter()
        x_ref = np.asarray(x_ref, dtype=float)
        if x_ref.ndim == 1:
            q_vec = self._grad_map @ np.concatenate([x0, x_ref])
        else:  # one reference per step of the horizon, (N + 1, 2n)
            if x_ref.shape != (p.horizon + 1, 2 * n):
                raise ValueError(f"a per-step reference must be ({p.horizon + 1}, {2 * n}), got {x_ref.shape}")
            if self._seq_map is None:
                self._seq_map = self._condense(n, p, per_step=True)[1]
            q_vec = self._seq_map @ np.concatenate([x0, x_ref.ravel()])
        if self._u_ref is not None:  # |u - u_ref|_R^2 = |u|_R^2 - 2 R u_ref . u + const
            q_vec = q_vec - 2.0 * p.r_weight * self._u_ref
        lo = np.full(n, -1e20) if tau_lo is None else np.asarray(tau_lo, dtype=float)
        hi = np.full(n, 1e20) if tau_hi is None else np.asarray(tau_hi, dtype=float)
        box_lo, box_hi = self._box if self._box is not None else (-self._u_box, self._u_box)
        if torque_map is None:
            lower = np.maximum(box_lo, np.resize(lo, self._nu))
            upper = np.minimum(box_hi, np.resize(hi, self._nu))
            return self._finish(self._run("identity", q_vec, lower, upper), t0)
        tmap = np.asarray(torque_map, dtype=float)
        if np.any(lo > hi):
            return self._finish(self._infeasible("infeasible bounds"), t0)
        # Fast path, exact: solve with the u_max box only; when that plan already satisfies
        # lo <= T u_k <= hi at every step it is the optimum of the full problem too (optimal for a
        # relaxation and feasible). Otherwise solve the full problem with the map rows.
        relaxed = self._run("identity", q_vec, box_lo, box_hi)
        if relaxed[0] is not None:
            mapped = relaxed[0].reshape(p.horizon, n) @ tmap.T
            slack = 1e-6 * (1.0 + np.abs(hi - lo))
            if np.all(mapped >= lo - slack) and np.all(mapped <= hi + slack):
                return self._finish(relaxed, t0)
        lower = np.concatenate([box_lo, np.resize(lo, self._nu)])
        upper = np.concatenate([box_hi, np.resize(hi, self._nu)])
        return self._finish(self._run("dense", q_vec, lower, upper, tmap), t0)

    def _infeasible(self, status: str) -> tuple[None, str, int]:
        self._prev.clear()
        return None, status, 0

    def _run(
        self,
        kind: str,
        q_vec: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        tmap: np.ndarray | None = None,
    ) -> tuple[np.ndarray | None, str, int]:
        """One OSQP solve; returns (plan or None, status, iterations)."""
        n, p = self.n, self.params
        if not (np.all(lower <= upper) and np.all(np.isfinite(q_vec))):
            # OSQP would reject the update and silently re-solve the previous problem
            return self._infeasible("infeasible bounds" if np.all(np.isfinite(q_vec)) else "non-finite state")
        solver = self._solver(kind)
        if kind == "dense" and (self._last_map is None or not np.array_equal(tmap, self._last_map)):
            ax = self._ax_template.copy()
            ax[self._ax_index] = np.broadcast_to(tmap, (p.horizon, n, n))
            solver.update(q=q_vec, l=lower, u=upper, Ax=ax)
            self._last_map = tmap.copy()
        else:
            solver.update(q=q_vec, l=lower, u=upper)
        prev = self._prev.get(kind)
        if prev is not None:
            x_prev, y_prev = prev
            m = len(y_prev) // p.horizon
            solver.warm_start(
                x=np.concatenate([x_prev[n:], x_prev[-n:]]),
                y=np.concatenate([y_prev[m:], y_prev[-m:]]) if kind == "identity" else None,
            )
        res = solver.solve(raise_error=False)
        if int(res.info.status_val) == int(osqp.SolverStatus.OSQP_SIGINT):
            # OSQP's own SIGINT handler caught a Ctrl-C (one sent to another thread of this process
            # while SIGINT is deferred here): it ends the command, never an unsolved step or a label
            solver_interrupted("an MPC solve was interrupted (Ctrl-C)")
        if int(res.info.status_val) != int(osqp.SolverStatus.OSQP_SOLVED):
            self._prev.pop(kind, None)
            return None, str(res.info.status), int(res.info.iter)
        plan = np.asarray(res.x, dtype=float)
        self._prev[kind] = (plan, np.asarray(res.y, dtype=float))
        return plan, str(res.info.status), int(res.info.iter)

    def _finish(self, run: tuple[np.ndarray | None, str, int], t0: float) -> MPCSolution:
        plan, status, iters = run
        n, p = self.n, self.params
        solved = plan is not None
        if not solved:
            plan = np.full(self._nu, np.nan)
        return MPCSolution(
            u=plan[:n].copy(),
            solved=solved,
            status=status,
            solve_time_s=time.perf_counter() - t0,
            iterations=iters,
            plan=plan.reshape(p.horizon, n),
        )
