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
* **Cost** ``sum_k w_p |p(q_k) - p_des|^2 + w_v |qd_k|^2 + w_u |u_k|^2 + w_post |q_k - q_home|^2
  + w_goal |q_k - q_goal|^2`` for ``k = 1..N-1`` plus ``w_pN |p(q_N) - p_des|^2 + w_vN |qd_N|^2``,
  ``p`` the forward kinematics in CasADi: the target is a Cartesian point, no IK runs. ``q_goal``
  (the goal's joint configuration, which the target sampler's IK found once per target) only
  picks the branch: ``fk(q_goal) = p_des``, so both terms are least at the same posture.
* **Constraints** joint position limits (the model's ranges) and ``|qd| <= velocity_limit`` on
  every node ``1..N``; the applied joint torque at every node ``0..N-1`` (``u + bias(x)`` or
  ``M(q) u + bias + D qd``, the dynamics in CasADi) inside the actuator interval at the current
  state less ``torque_margin`` of its half-width and the joint's frictionloss (the same rule as
  :meth:`ArmSim.torque_bounds`, which the linear expert uses).
* **Warm start** every solve after the first of an episode from the previous solution shifted
  by one period (primal and duals, the last block repeated); :meth:`NMPC.reset` starts cold.

Solvers (``solver`` x ``hessian``): ``ipopt`` (interior point, MUMPS) or ``sqp`` (CasADi's
``sqpmethod`` on its active-set QP solver ``qrqp``), each with the ``exact`` Hessian of the
Lagrangian (``sqp`` convexifies it by eigenvalue reflection) or the ``cost`` Hessian alone (a
Gauss-Newton-like positive semidefinite matrix: convex QPs, cheaper evaluations). Measured on 20
paper-protocol episodes of the paper arm before the goal-posture term existed (``python -m
mpc_clone.core.nmpc_benchmark --episodes 20 --no-linear --solver S --set hessian=H --set
goal_posture_weight=0``, CPU time per decision at p50, one process):

=================  =========  ==========  =========  ======
solver / Hessian   < 0.5 cm   mean error  CPU p50    iters
=================  =========  ==========  =========  ======
ipopt / exact      100 %      0.146 cm    22.4 ms    3.2
ipopt / cost       100 %      0.146 cm    10.4 ms    3.5
sqp / exact        15 %       54.8 cm     51.3 ms    (2555 failed solves of 3000)
sqp / cost         100 %      0.146 cm    7.9 ms     2.4
=================  =========  ==========  =========  ======

On 100 episodes ``ipopt / exact`` reached 100 % at 0.5 cm with no failed solve, ``sqp / cost``
98 %: in two episodes every solve failed (the first, from the cold start, with
``Search_Direction_Becomes_Too_Small``). On the 7-DOF arm the cost-only Hessian, which leaves the
constraints' curvature out, does not work: IPOPT ran into its iteration limit at every step and
``sqp / cost`` took more than ten times as long as ``ipopt / exact``. So ``ipopt / exact`` is the
default, dependable on both arms; ``sqp / cost`` is 2.8x cheaper where it converges.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from mpc_clone.core.dynamics import ArmDynamics
from mpc_clone.core.interrupts import deferred
from mpc_clone.core.nmpc_ocp import NMPC_ACTUATIONS, NMPC_HESSIANS, NMPC_SOLVERS, NMPCParams, transcribe
from mpc_clone.core.robot import Robot

__all__ = ["NMPC", "NMPC_ACTUATIONS", "NMPC_HESSIANS", "NMPC_SOLVERS", "NMPCParams", "NMPCSolution"]

# what IPOPT returns when an exception (CasADi's Ctrl-C check among them) ended its solve
INTERRUPTED = "NonIpopt_Exception_Thrown"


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


class NMPC:
    """The NMPC of one arm; build once (a second or so), then :meth:`solve` every control step.

    Args:
        robot: the arm.
        params: model, weights, limits and solver.
    """

    def __init__(self, robot: Robot, params: NMPCParams | None = None):
        self.robot = robot
        self.params = p = params or NMPCParams()
        self.n = robot.n
        self.dyn = dyn = ArmDynamics(robot)
        self.ocp = ocp = transcribe(robot, dyn, p)
        self.exact_linear = ocp.points == 0
        self.applied_torque, self.stage_cost, self.terminal_cost = ocp.applied_torque, ocp.stage_cost, ocp.terminal_cost
        self._nlp = ocp.nlp
        cold = self._solver(None)
        # sqpmethod takes a warm start through its inputs alone; IPOPT needs its warm-start options,
        # so a second instance that reuses the first one's derivatives (built once: most of the
        # construction time)
        self._solvers = {"cold": cold, "warm": cold if p.solver == "sqp" else self._solver(cold)}
        self._warm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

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
        q_goal: np.ndarray | None = None,
    ) -> NMPCSolution:
        """Solve from ``x0 = [q, qd]`` towards the Cartesian point ``p_des``.

        Args:
            x0: current state (2n,).
            p_des: end-effector target (3,).
            tau_lo: lowest applied joint torque allowed (n,), margins included (see
                :meth:`torque_interval`); the robot's static limits when ``None``.
            tau_hi: highest.
            warm: start from the previous solution shifted (when there is one).
            q_goal: the goal's joint configuration (n,) the ``goal_posture_weight`` term pulls
                towards; needed when that weight is not 0.
        """
        n, p = self.n, self.params
        t0 = time.perf_counter()
        x0 = np.asarray(x0, dtype=float)
        if tau_lo is None or tau_hi is None:
            lim = self.robot.torque_limit
            tau_lo, tau_hi = self.torque_interval(-lim, lim, self.robot.frictionloss)
        if q_goal is None:
            if p.goal_posture_weight:
                raise ValueError("this NMPC pulls towards the goal's joint configuration: pass q_goal")
            q_goal = np.zeros(n)
        ocp = self.ocp
        lbg, ubg = ocp.lbg.copy(), ocp.ubg.copy()
        lbg[ocp.torque_rows] = np.tile(tau_lo, ocp.torque_reps)
        ubg[ocp.torque_rows] = np.tile(tau_hi, ocp.torque_reps)
        args = {
            "p": np.concatenate([x0, np.asarray(p_des, dtype=float), np.asarray(q_goal, dtype=float)]),
            "lbx": ocp.lbw,
            "ubx": ocp.ubw,
            "lbg": lbg,
            "ubg": ubg,
        }
        if not np.all(np.isfinite(args["p"])) or np.any(tau_lo > tau_hi):
            self._warm = None
            return self._failed("non-finite state" if not np.all(np.isfinite(x0)) else "infeasible bounds", t0)
        kind = "warm" if warm and self._warm is not None else "cold"
        b, gb, nx = ocp.block, ocp.gblock, 2 * n
        if kind == "warm":
            xs, lg, lx = self._warm
            args["x0"] = self._shift(xs, b, nx)
            args["lam_x0"] = self._shift(lx, b, nx)
            args["lam_g0"] = np.concatenate([lg[:nx], self._shift(lg[nx:], gb, 0)])
        else:
            rest = np.concatenate([x0, np.zeros(n)])  # at x0, no acceleration
            stage = np.concatenate([x0, np.zeros(n), np.tile(rest, ocp.points)])
            args["x0"] = np.concatenate([np.tile(stage, p.horizon), x0])
        solver = self._solvers[kind]
        try:
            sol = solver(**args)
        except RuntimeError as exc:  # sqpmethod passes Ctrl-C on as a RuntimeError
            if "KeyboardInterrupt" in str(exc):
                raise KeyboardInterrupt from exc
            raise
        except SystemError as exc:  # a Ctrl-C raised inside CasADi's own Python code (its DM conversions)
            if isinstance(exc.__cause__ or exc.__context__, KeyboardInterrupt):
                raise KeyboardInterrupt from exc
            raise
        with deferred():  # reading the answer out of CasADi: a Ctrl-C meanwhile arrives after it, as itself
            stats = solver.stats()
            status = str(stats.get("return_status", ""))
            if status == INTERRUPTED:
                # IPOPT catches CasADi's KeyboardInterruptException and returns this status; an
                # interrupted solve must end the command, never become a label
                raise KeyboardInterrupt(f"NMPC solve interrupted ({status})")
            solved = bool(stats.get("success", False))
            xs = np.array(sol["x"]).ravel()
            lam_g, lam_x = np.array(sol["lam_g"]).ravel(), np.array(sol["lam_x"]).ravel()
            cost = float(sol["f"])
        elapsed = time.perf_counter() - t0
        if not solved or not np.all(np.isfinite(xs)):
            self._warm = None
            return self._failed(status, t0, int(stats.get("iter_count", 0)))
        self._warm = (xs, lam_g, lam_x)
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
            cost=cost,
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
