"""Nonlinear MPC on the arm's full rigid-body dynamics, with a Cartesian end-effector cost.

The optimal control problem, built once per arm in CasADi and solved every control step:

* **State** ``x = [q, qd]`` of the arm joints; **decision** ``u_k`` held over each control period
  (zero-order hold, ``dt`` = the simulation's control period), ``k = 0..N-1``; horizon ``N dt``
  (20 x 0.05 s = 1 s by default).
* **Model** = what :meth:`ArmSim.step` really does in the chosen actuation mode (so the only
  model errors are MuJoCo's frictionloss, contacts and its 1 ms semi-implicit integrator):

  - ``bias``: the plant applies ``tau = u + qfrc_bias(q, qd)`` at every physics substep, so
    ``M(q) qdd = u + passive(q, qd)``: ``u`` is the torque beyond gravity and Coriolis, and the
    model needs the full mass matrix and the damping (the paper's plant, on which the paper's
    unit-inertia MPC left steady-state offsets);
  - ``computed_torque``: the plant applies ``M(q) u + qfrc_bias + D qd``, so ``qdd = u`` (up to
    joint springs, kept in the model when the arm has them); the full dynamics enter through
    the torque limits.

  The continuous dynamics are integrated over each period by Gauss-Legendre collocation
  (degree 2 by default, order 4) in **implicit** form: the residual ``M(q_c) a_c - u_k -
  passive(q_c, qd_c)`` at each collocation point needs the mass matrix but never its inverse, so
  every constraint is a small function of a few variables and its derivatives stay cheap. (An
  explicit RK4 over the forward dynamics was measured first: its exact Hessian through four
  nested ``M^-1`` evaluations per interval cost 50 ms per IPOPT iteration on the 3-DOF arm.)
* **Cost** ``sum_k w_p |p(q_k) - p_des|^2 + w_v |qd_k|^2 + w_u |u_k|^2 + w_post |q_k - q_home|^2``
  for ``k = 1..N-1`` plus ``w_pN |p(q_N) - p_des|^2 + w_vN |qd_N|^2``, ``p`` the forward
  kinematics in CasADi: the target is a Cartesian point, no IK runs.
* **Constraints** joint position limits (the model's ranges) and ``|qd| <= velocity_limit`` on
  every node ``1..N``; the applied joint torque at every node ``0..N-1`` (``u + bias(x)`` or
  ``M(q) u + bias + D qd``, the dynamics in CasADi) inside the actuator interval at the current
  state less ``torque_margin`` of its half-width and the joint's frictionloss (the same rule as
  :meth:`ArmSim.torque_bounds`, which the linear expert uses).
* **Warm start** every solve after the first of an episode from the previous solution shifted
  by one period (primal and duals, the last block repeated); :meth:`NMPC.reset` starts cold.

Solvers (``solver``): ``ipopt`` (interior point, MUMPS) or ``sqp`` (CasADi's ``sqpmethod`` with
its active-set QP solver ``qrqp`` and an exact, convexified Hessian). See ``NMPCParams.solver``
for the measured choice.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import casadi as ca
import mujoco
import numpy as np

from mpc_clone.core.dynamics import ArmDynamics
from mpc_clone.core.errors import InputError
from mpc_clone.core.robot import Robot

NMPC_ACTUATIONS = ("bias", "computed_torque")
NMPC_SOLVERS = ("ipopt", "sqp")
NMPC_HESSIANS = ("exact", "cost")
# what IPOPT returns when an exception (CasADi's Ctrl-C check among them) ended its solve
INTERRUPTED = "NonIpopt_Exception_Thrown"


@dataclass(frozen=True)
class NMPCParams:
    """Everything an NMPC decision depends on besides the robot (see the module docstring).

    Args:
        actuation: the plant mode the model matches (``bias`` or ``computed_torque``).
        dt: control period in s (the simulation's; the expert spec sets it).
        horizon: N control periods.
        degree: Gauss-Legendre collocation points per period.
        position_weight: w_p, stage weight of the squared Cartesian error (1/m^2).
        velocity_weight: w_v, stage weight of the squared joint velocity.
        effort_weight: w_u, stage weight of the squared decision ``u`` (a torque in ``bias``
            mode, an acceleration in ``computed_torque`` mode).
        terminal_position_weight: w_pN.
        terminal_velocity_weight: w_vN.
        posture_weight: w_post, pull towards the home pose (resolves redundancy; 0: off).
        velocity_limit: ``|qd|`` bound in rad/s on every node.
        torque_margin: fraction of each torque interval's half-width left unused.
        solver: ``ipopt`` or ``sqp``.
        hessian: ``exact`` (the Lagrangian's) or ``cost`` (the objective's alone, without the
            constraints' curvature: the same optimum, measured 1.6x cheaper per step on the paper
            arm at the same iteration count, but it stalls on the redundant 7-DOF arm).
        tol: solver tolerance (IPOPT ``tol``; SQP primal and dual tolerances).
        max_iter: iterations per solve.
    """

    actuation: str = "bias"
    dt: float = 0.05
    horizon: int = 20
    degree: int = 2
    position_weight: float = 1000.0
    velocity_weight: float = 1.0
    effort_weight: float = 0.1
    terminal_position_weight: float = 10000.0
    terminal_velocity_weight: float = 10.0
    posture_weight: float = 0.0
    velocity_limit: float = 3.0
    torque_margin: float = 0.1
    solver: str = "ipopt"
    hessian: str = "exact"
    tol: float = 1e-8
    max_iter: int = 200

    def __post_init__(self) -> None:
        if self.actuation not in NMPC_ACTUATIONS:
            raise InputError(f"NMPC actuation must be one of {NMPC_ACTUATIONS}, got {self.actuation!r}")
        if self.solver not in NMPC_SOLVERS:
            raise InputError(f"NMPC solver must be one of {NMPC_SOLVERS}, got {self.solver!r}")
        if self.hessian not in NMPC_HESSIANS:
            raise InputError(f"NMPC hessian must be one of {NMPC_HESSIANS}, got {self.hessian!r}")
        if self.horizon < 1 or self.degree < 1 or self.max_iter < 1:
            raise InputError("NMPC horizon, degree and max_iter must be >= 1")
        if not (self.dt > 0 and self.velocity_limit > 0 and 0 <= self.torque_margin < 1):
            raise InputError("NMPC dt and velocity_limit must be > 0 and torque_margin in [0, 1)")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class NMPCSolution:
    u: np.ndarray  # first decision (n,)
    solved: bool
    status: str
    solve_time_s: float
    iterations: int
    plan: np.ndarray  # (N, n) decisions
    states: np.ndarray  # (N + 1, 2n) predicted nodes
    cost: float


def _collocation(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """(C, D) of Gauss-Legendre collocation: ``C[j, r]`` the derivative of Lagrange basis ``j`` at
    point ``r`` (points 0 = interval start, 1..d), ``D[j]`` basis ``j`` at the interval end."""
    tau = np.append(0.0, ca.collocation_points(degree, "legendre"))
    c = np.zeros((degree + 1, degree + 1))
    d = np.zeros(degree + 1)
    for j in range(degree + 1):
        basis = np.poly1d([1.0])
        for r in range(degree + 1):
            if r != j:
                basis *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
        d[j] = basis(1.0)
        deriv = np.polyder(basis)
        for r in range(degree + 1):
            c[j, r] = deriv(tau[r])
    return c, d


class NMPC:
    """The NMPC of one arm; build once (a second or so), then :meth:`solve` every control step.

    Args:
        robot: the arm.
        params: model, weights, limits and solver.
    """

    def __init__(self, robot: Robot, params: NMPCParams | None = None):
        self.robot = robot
        self.params = p = params or NMPCParams()
        self.n = n = robot.n
        self.dyn = dyn = ArmDynamics(robot)
        # computed_torque without joint springs: qdd = u exactly, the period's map is linear and exact
        self.exact_linear = p.actuation == "computed_torque" and not np.any(dyn.stiffness)
        self._points = 0 if self.exact_linear else p.degree  # collocation points per period
        self._block = 3 * n + self._points * 3 * n  # variables (and constraints) per stage
        # MuJoCo's Euler and implicit integrators update the position with the new velocity: over
        # a period its position is the exact one plus h_sim/2 times the velocity change
        self._sim_step = float(robot.timestep)
        opt = robot.model.opt
        self._semi_implicit = int(opt.integrator) != int(mujoco.mjtIntegrator.mjINT_RK4)
        euler = int(opt.integrator) == int(mujoco.mjtIntegrator.mjINT_EULER)
        eulerdamp_off = bool(opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP))
        self._implicit_damping = self._semi_implicit and not (euler and eulerdamp_off)
        self._build(dyn)
        self._warm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ problem
    def _model_functions(self, dyn: ArmDynamics) -> tuple[ca.Function, ca.Function]:
        """(residual(x, a, u), applied torque(x, u)) of the chosen actuation mode."""
        n, p = self.n, self.params
        x, a, u = ca.SX.sym("x", 2 * n), ca.SX.sym("a", n), ca.SX.sym("u", n)
        q, qd = x[:n], x[n:]
        damping = ca.DM(dyn.damping)
        if p.actuation == "bias":
            # MuJoCo's integrators (but RK4) take the damping force at the substep's new velocity:
            # over a period that is the continuous force at qd + h_sim/2 qdd
            implicit = 0.5 * self._sim_step * damping if self._implicit_damping else ca.DM.zeros(n)
            residual = dyn.mass_times(q, a) + implicit * a - u - dyn.passive(q, qd)
            torque = u + dyn.bias(q, qd)
        else:
            springs = np.any(dyn.stiffness)
            residual = dyn.mass_times(q, a - u) - (dyn.passive(q, qd) + damping * qd) if springs else a - u
            torque = dyn.rnea(q, qd, u) + damping * qd
        return ca.Function("residual", [x, a, u], [residual]), ca.Function("torque", [x, u], [torque])

    def _build(self, dyn: ArmDynamics) -> None:
        n, p, robot = self.n, self.params, self.robot
        residual, torque = self._model_functions(dyn)
        self.applied_torque = torque
        d = self._points
        c_mat, d_vec = _collocation(max(d, 1))
        h = p.dt
        x0 = ca.SX.sym("x0", 2 * n)
        p_des = ca.SX.sym("p_des", 3)
        q_home = ca.DM(robot.home)
        x_sym, a_sym, u_sym = ca.SX.sym("x", 2 * n), ca.SX.sym("a", n), ca.SX.sym("u", n)
        err = dyn.fk(x_sym[:n]) - p_des
        stage = (
            p.position_weight * ca.sumsqr(err)
            + p.velocity_weight * ca.sumsqr(x_sym[n:])
            + p.posture_weight * ca.sumsqr(x_sym[:n] - q_home)
        )
        terminal = p.terminal_position_weight * ca.sumsqr(err) + p.terminal_velocity_weight * ca.sumsqr(x_sym[n:])
        self.stage_cost = ca.Function("stage_cost", [x_sym, u_sym, p_des], [stage + p.effort_weight * ca.sumsqr(u_sym)])
        self.terminal_cost = ca.Function("terminal_cost", [x_sym, p_des], [terminal])
        del a_sym
        # layout: stage k = [x_k, u_k, (x_kr, a_kr) for r = 1..d], then x_N; x_0 is pinned to the
        # parameter by an equality, so every stage has the same shape (what structure-exploiting
        # solvers detect, and what the warm start shifts)
        w, lbw, ubw, g, lbg, ubg = [], [], [], [], [], []
        torque_rows: list[int] = []
        inf = np.inf
        x_lo = np.concatenate([robot.lower, np.full(n, -p.velocity_limit)])
        x_hi = np.concatenate([robot.upper, np.full(n, p.velocity_limit)])
        xs = [ca.SX.sym(f"x_{k}", 2 * n) for k in range(p.horizon + 1)]
        g.append(xs[0] - x0)
        lbg += [0.0] * (2 * n)
        ubg += [0.0] * (2 * n)
        cost = 0
        for k in range(p.horizon):
            xk, xn = xs[k], xs[k + 1]
            uk = ca.SX.sym(f"u_{k}", n)
            xc = [ca.SX.sym(f"xc_{k}_{r}", 2 * n) for r in range(1, d + 1)]
            ac = [ca.SX.sym(f"ac_{k}_{r}", n) for r in range(1, d + 1)]
            w += [xk, uk, *[v for pair in zip(xc, ac, strict=True) for v in pair]]
            lbw += ([-inf] * (2 * n) if k == 0 else list(x_lo)) + [-inf] * (n + 3 * n * d)
            ubw += ([inf] * (2 * n) if k == 0 else list(x_hi)) + [inf] * (n + 3 * n * d)
            pts = [xk, *xc]
            if self.exact_linear:  # constant acceleration over the period
                end = ca.vertcat(xk[:n] + h * xk[n:] + 0.5 * h * h * uk, xk[n:] + h * uk)
            else:
                end = sum(d_vec[j] * pts[j] for j in range(d + 1))
            if self._semi_implicit:  # MuJoCo's position update uses the new velocity: + h_sim/2 dqd
                end = end + ca.vertcat(0.5 * self._sim_step * (xn[n:] - xk[n:]), ca.DM.zeros(n))
            g.append(xn - end)  # the state at the period's end
            lbg += [0.0] * (2 * n)
            ubg += [0.0] * (2 * n)
            # the applied torque at the period's start (its bounds are set every solve); in
            # computed_torque mode also at its end, since the plant's M(q) u + bias + D qd moves
            # with qd within the period (the bias plant's u + bias(q, qd) hardly does)
            for x_at in (xk, xn) if p.actuation == "computed_torque" else (xk,):
                torque_rows.append(len(lbg))
                g.append(torque(x_at, uk))
                lbg += [-inf] * n
                ubg += [inf] * n
            for r in range(1, d + 1):
                slope = sum(c_mat[j, r] * pts[j] for j in range(d + 1))  # h * dx/dt at point r
                # the acceleration at each point is a variable of its own: the nonlinear residual
                # then depends on (q_r, qd_r, a_r, u_k) only, which keeps its derivatives local
                g.append(slope - h * ca.vertcat(pts[r][n:], ac[r - 1]))
                g.append(residual(pts[r], ac[r - 1], uk))
                lbg += [0.0] * (3 * n)
                ubg += [0.0] * (3 * n)
            cost += self.stage_cost(xk, uk, p_des)
        w.append(xs[-1])
        lbw += list(x_lo)
        ubw += list(x_hi)
        cost += self.terminal_cost(xs[-1], p_des)
        self._nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(x0, p_des), "f": cost, "g": ca.vertcat(*g)}
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._gblock = (len(lbg) - 2 * n) // p.horizon
        self._torque_rows = (np.array(torque_rows)[:, None] + np.arange(n)).ravel()
        self._torque_reps = len(torque_rows)
        cold = self._solver(None)
        # sqpmethod takes a warm start through its inputs alone; IPOPT needs its warm-start options,
        # so a second instance that reuses the first one's derivatives (built once: most of the
        # construction time)
        self._solvers = {"cold": cold, "warm": cold if p.solver == "sqp" else self._solver(cold)}

    def _cost_hessian(self, upper: bool) -> ca.Function:
        """The objective's Hessian alone, in the signature nlpsol expects of ``hess_lag`` (IPOPT
        takes the upper triangle, sqpmethod the symmetric matrix)."""
        x, par, g = self._nlp["x"], self._nlp["p"], self._nlp["g"]
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
        hess = lam_f * ca.hessian(self._nlp["f"], x)[0]
        hess = ca.triu(hess) if upper else hess
        return ca.Function("nlp_hess_l", [x, par, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"], ["hess"])

    def _solver(self, cold: ca.Function | None) -> ca.Function:
        """The cold solver (``cold=None``), or IPOPT's warm-start twin of ``cold``."""
        p = self.params
        warm = cold is not None
        extra = {"hess_lag": self._cost_hessian(p.solver == "ipopt")} if p.hessian == "cost" else {}
        if warm:
            extra = {k: cold.get_function(f) for k, f in
                     (("hess_lag", "nlp_hess_l"), ("jac_g", "nlp_jac_g"), ("grad_f", "nlp_grad_f"))}  # fmt: skip
        if p.solver == "ipopt":
            opts = {
                "print_time": False,
                "error_on_fail": False,
                "ipopt": {"print_level": 0, "sb": "yes", "tol": p.tol, "max_iter": p.max_iter},
            }
            if warm:
                opts["ipopt"].update(
                    warm_start_init_point="yes",
                    warm_start_bound_push=1e-9,
                    warm_start_slack_bound_push=1e-9,
                    warm_start_mult_bound_push=1e-9,
                    mu_init=1e-6,
                )
            return ca.nlpsol("nmpc", "ipopt", self._nlp, {**opts, **extra})
        opts = {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
            "convexify_strategy": "eigen-reflect",
            "max_iter": p.max_iter,
            "tol_pr": p.tol,
            "tol_du": p.tol,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }
        return ca.nlpsol("nmpc", "sqpmethod", self._nlp, {**opts, **extra})

    # ------------------------------------------------------------------ solving
    def reset(self) -> None:
        """Start a new episode: the next solve starts cold (its result depends on the episode alone)."""
        self._warm = None

    def torque_interval(self, lo: np.ndarray, hi: np.ndarray, friction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The joint torques the MPC may use from an actuator interval ``(lo, hi)``: the half-width
        less ``torque_margin`` of it and the frictionloss, around the middle (one-sided intervals:
        the finite side less the frictionloss)."""
        m = self.params.torque_margin
        both = np.isfinite(lo) & np.isfinite(hi)
        mid = np.where(both, 0.5 * (lo + hi), 0.0)
        room = np.where(both, 0.5 * (hi - lo), 0.0) * (1.0 - m) - friction
        return np.where(both, mid - room, lo + friction), np.where(both, mid + room, hi - friction)

    def solve(
        self,
        x0: np.ndarray,
        p_des: np.ndarray,
        tau_lo: np.ndarray | None = None,
        tau_hi: np.ndarray | None = None,
        warm: bool = True,
    ) -> NMPCSolution:
        """Solve from ``x0 = [q, qd]`` towards the Cartesian point ``p_des``.

        Args:
            x0: current state (2n,).
            p_des: end-effector target (3,).
            tau_lo: lowest applied joint torque allowed (n,), margins included (see
                :meth:`torque_interval`); the robot's static limits when ``None``.
            tau_hi: highest.
            warm: start from the previous solution shifted (when there is one).
        """
        n, p = self.n, self.params
        t0 = time.perf_counter()
        x0 = np.asarray(x0, dtype=float)
        if tau_lo is None or tau_hi is None:
            lim = self.robot.torque_limit
            tau_lo, tau_hi = self.torque_interval(-lim, lim, self.robot.frictionloss)
        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        lbg[self._torque_rows] = np.tile(tau_lo, self._torque_reps)
        ubg[self._torque_rows] = np.tile(tau_hi, self._torque_reps)
        args = {
            "p": np.concatenate([x0, np.asarray(p_des, dtype=float)]),
            "lbx": self._lbw,
            "ubx": self._ubw,
            "lbg": lbg,
            "ubg": ubg,
        }
        if not np.all(np.isfinite(args["p"])) or np.any(tau_lo > tau_hi):
            self._warm = None
            return self._failed("non-finite state" if not np.all(np.isfinite(x0)) else "infeasible bounds", t0)
        kind = "warm" if warm and self._warm is not None else "cold"
        b, gb, nx = self._block, self._gblock, 2 * n
        if kind == "warm":
            xs, lg, lx = self._warm
            args["x0"] = self._shift(xs, b, nx)
            args["lam_x0"] = self._shift(lx, b, nx)
            args["lam_g0"] = np.concatenate([lg[:nx], self._shift(lg[nx:], gb, 0)])
        else:
            rest = np.concatenate([x0, np.zeros(n)])  # at x0, no acceleration
            stage = np.concatenate([x0, np.zeros(n), np.tile(rest, self._points)])
            args["x0"] = np.concatenate([np.tile(stage, p.horizon), x0])
        solver = self._solvers[kind]
        try:
            sol = solver(**args)
        except RuntimeError as exc:  # sqpmethod passes Ctrl-C on as a RuntimeError
            if "KeyboardInterrupt" in str(exc):
                raise KeyboardInterrupt from exc
            raise
        stats = solver.stats()
        status = str(stats.get("return_status", ""))
        if status == INTERRUPTED:
            # IPOPT catches CasADi's KeyboardInterruptException and returns this status; an
            # interrupted solve must end the command, never become a label
            raise KeyboardInterrupt(f"NMPC solve interrupted ({status})")
        solved = bool(stats.get("success", False))
        xs = np.array(sol["x"]).ravel()
        elapsed = time.perf_counter() - t0
        if not solved or not np.all(np.isfinite(xs)):
            self._warm = None
            return self._failed(status, t0, int(stats.get("iter_count", 0)))
        self._warm = (xs, np.array(sol["lam_g"]).ravel(), np.array(sol["lam_x"]).ravel())
        blocks = xs[: p.horizon * b].reshape(p.horizon, b)
        states = np.vstack([blocks[:, :nx], xs[-nx:]])
        return NMPCSolution(
            u=blocks[0, nx : nx + n].copy(),
            solved=True,
            status=status,
            solve_time_s=elapsed,
            iterations=int(stats.get("iter_count", 0)),
            plan=blocks[:, nx : nx + n].copy(),
            states=states,
            cost=float(sol["f"]),
        )

    @staticmethod
    def _shift(v: np.ndarray, block: int, tail: int) -> np.ndarray:
        """``v`` = N stages of ``block`` values then ``tail`` values, moved one stage earlier; the
        last stage repeated (its state part from the old tail when there is one)."""
        stages = v[: len(v) - tail] if tail else v
        last = stages[-block:].copy()
        if tail:
            last[:tail] = v[-tail:]
        out = np.concatenate([stages[block:], last])
        return np.concatenate([out, v[-tail:]]) if tail else out

    def _failed(self, status: str, t0: float, iterations: int = 0) -> NMPCSolution:
        n, p = self.n, self.params
        return NMPCSolution(
            u=np.full(n, np.nan),
            solved=False,
            status=status,
            solve_time_s=time.perf_counter() - t0,
            iterations=iterations,
            plan=np.full((p.horizon, n), np.nan),
            states=np.full((p.horizon + 1, 2 * n), np.nan),
            cost=float("nan"),
        )
