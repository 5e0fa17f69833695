"""The NMPC's parameters and its optimal control problem transcribed into one CasADi NLP.

See :mod:`mpc_clone.core.nmpc` for the problem; this module writes it down.

Layout: stage ``k`` = ``[x_k, u_k, (x_kr, a_kr) for r = 1..d]`` then ``x_N``; ``x_0`` is pinned
to the parameter by an equality, so every stage has the same shape (what the warm start shifts
and what structure-detecting solvers need). Each collocation point carries its acceleration
``a_kr`` as a variable of its own: the nonlinear residual then depends on ``(q_r, qd_r, a_r,
u_k)`` only, which keeps its derivatives local (measured: the Hessian of the Lagrangian with the
acceleration written as a combination of the point states costs 1.5x more per evaluation).

How MuJoCo integrates is part of the model (one period's prediction then matches
:meth:`ArmSim.step` to 1e-5 on a frictionless arm): its Euler and implicit integrators update the
position with the new velocity (over a period, the exact position plus ``h_sim/2`` times the
velocity change) and take the damping force at the new velocity (in the continuous model, the
damping at ``qd + h_sim/2 qdd``).
"""

from __future__ import annotations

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
        goal_posture_weight: w_goal, stage weight of ``|q - q_goal|^2``, ``q_goal`` the goal's joint
            configuration (the sampler's IK answer, the joint goal every policy is given). It
            chooses the IK branch the arm ends on: both terms are least at ``q_goal``, so it adds
            no offset; without it (0) the local solver ends on whichever branch is nearest the
            start, which for half the paper arm's targets is not the goal's.
        velocity_limit: ``|qd|`` bound in rad/s on every node.
        torque_margin: fraction of each torque interval's half-width left unused.
        solver: ``ipopt`` or ``sqp`` (see :mod:`mpc_clone.core.nmpc` for the measured choice).
        hessian: ``exact`` (the Lagrangian's) or ``cost`` (the objective's alone, without the
            constraints' curvature; the KKT conditions and so the optimum are unchanged, only the
            path to it).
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
    goal_posture_weight: float = 1000.0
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
        if not (np.isfinite(self.goal_posture_weight) and self.goal_posture_weight >= 0):
            raise InputError(f"NMPC goal_posture_weight must be a finite number >= 0, got {self.goal_posture_weight}")
        if not (self.dt > 0 and self.velocity_limit > 0 and 0 <= self.torque_margin < 1):
            raise InputError("NMPC dt and velocity_limit must be > 0 and torque_margin in [0, 1)")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Transcription:
    """The NLP and everything the solve needs to fill in and read out."""

    nlp: dict  # x, p = [x0, p_des, q_goal], f, g
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    torque_rows: np.ndarray  # rows of g holding applied torques (their bounds change per solve)
    torque_reps: int  # how many n-blocks of torque rows
    block: int  # variables per stage
    gblock: int  # constraints per stage (after the 2n rows pinning x_0)
    points: int  # collocation points per period (0: the exact linear map)
    applied_torque: ca.Function  # (x, u) -> the joint torque the plant applies
    stage_cost: ca.Function  # (x, u, p_des, q_goal) -> stage cost
    terminal_cost: ca.Function  # (x, p_des) -> terminal cost


def collocation(degree: int) -> tuple[np.ndarray, np.ndarray]:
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


def model_functions(robot: Robot, dyn: ArmDynamics, p: NMPCParams) -> tuple[ca.Function, ca.Function]:
    """(residual(x, a, u), applied torque(x, u)) of the actuation mode of ``p``."""
    n = robot.n
    x, a, u = ca.SX.sym("x", 2 * n), ca.SX.sym("a", n), ca.SX.sym("u", n)
    q, qd = x[:n], x[n:]
    damping = ca.DM(dyn.damping)
    if p.actuation == "bias":
        # MuJoCo's integrators (but RK4) take the damping force at the substep's new velocity:
        # over a period that is the continuous force at qd + h_sim/2 qdd
        implicit = 0.5 * robot.timestep * damping if _implicit_damping(robot) else ca.DM.zeros(n)
        residual = dyn.mass_times(q, a) + implicit * a - u - dyn.passive(q, qd)
        torque = u + dyn.bias(q, qd)
    else:
        springs = np.any(dyn.stiffness)
        residual = dyn.mass_times(q, a - u) - (dyn.passive(q, qd) + damping * qd) if springs else a - u
        torque = dyn.rnea(q, qd, u) + damping * qd
    return ca.Function("residual", [x, a, u], [residual]), ca.Function("torque", [x, u], [torque])


def transcribe(robot: Robot, dyn: ArmDynamics, p: NMPCParams) -> Transcription:
    """The NLP of the NMPC with parameters ``p`` for ``robot``."""
    n = robot.n
    residual, torque = model_functions(robot, dyn, p)
    exact_linear = is_exact_linear(dyn, p)
    d = 0 if exact_linear else p.degree
    sim_step = float(robot.timestep)
    semi_implicit = int(robot.model.opt.integrator) != int(mujoco.mjtIntegrator.mjINT_RK4)
    c_mat, d_vec = collocation(max(d, 1))
    h = p.dt
    x0 = ca.SX.sym("x0", 2 * n)
    p_des = ca.SX.sym("p_des", 3)
    q_goal = ca.SX.sym("q_goal", n)
    q_home = ca.DM(robot.home)
    x_sym, u_sym = ca.SX.sym("x", 2 * n), ca.SX.sym("u", n)
    err = dyn.fk(x_sym[:n]) - p_des
    stage = (
        p.position_weight * ca.sumsqr(err)
        + p.velocity_weight * ca.sumsqr(x_sym[n:])
        + p.posture_weight * ca.sumsqr(x_sym[:n] - q_home)
    )
    if p.goal_posture_weight:
        stage = stage + p.goal_posture_weight * ca.sumsqr(x_sym[:n] - q_goal)
    terminal = p.terminal_position_weight * ca.sumsqr(err) + p.terminal_velocity_weight * ca.sumsqr(x_sym[n:])
    stage_cost = ca.Function(
        "stage_cost", [x_sym, u_sym, p_des, q_goal], [stage + p.effort_weight * ca.sumsqr(u_sym)]
    )
    terminal_cost = ca.Function("terminal_cost", [x_sym, p_des], [terminal])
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
        if exact_linear:  # constant acceleration over the period
            end = ca.vertcat(xk[:n] + h * xk[n:] + 0.5 * h * h * uk, xk[n:] + h * uk)
        else:
            end = sum(d_vec[j] * pts[j] for j in range(d + 1))
        if semi_implicit:  # MuJoCo's position update uses the new velocity: + h_sim/2 dqd
            end = end + ca.vertcat(0.5 * sim_step * (xn[n:] - xk[n:]), ca.DM.zeros(n))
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
            g.append(slope - h * ca.vertcat(pts[r][n:], ac[r - 1]))
            g.append(residual(pts[r], ac[r - 1], uk))
            lbg += [0.0] * (3 * n)
            ubg += [0.0] * (3 * n)
        cost += stage_cost(xk, uk, p_des, q_goal)
    w.append(xs[-1])
    lbw += list(x_lo)
    ubw += list(x_hi)
    cost += terminal_cost(xs[-1], p_des)
    rows = np.array(torque_rows)
    return Transcription(
        nlp={"x": ca.vertcat(*w), "p": ca.vertcat(x0, p_des, q_goal), "f": cost, "g": ca.vertcat(*g)},
        lbw=np.array(lbw),
        ubw=np.array(ubw),
        lbg=np.array(lbg),
        ubg=np.array(ubg),
        torque_rows=(rows[:, None] + np.arange(n)).ravel(),
        torque_reps=len(rows),
        block=3 * n + d * 3 * n,
        gblock=(len(lbg) - 2 * n) // p.horizon,
        points=d,
        applied_torque=torque,
        stage_cost=stage_cost,
        terminal_cost=terminal_cost,
    )


def is_exact_linear(dyn: ArmDynamics, p: NMPCParams) -> bool:
    """computed_torque without joint springs: qdd = u exactly, the period's map is linear and exact."""
    return p.actuation == "computed_torque" and not np.any(dyn.stiffness)


def _implicit_damping(robot: Robot) -> bool:
    """MuJoCo's integrator takes the damping force at the new velocity (all but RK4, and Euler
    with ``eulerdamp`` disabled)."""
    opt = robot.model.opt
    if int(opt.integrator) == int(mujoco.mjtIntegrator.mjINT_RK4):
        return False
    euler = int(opt.integrator) == int(mujoco.mjtIntegrator.mjINT_EULER)
    return not (euler and opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP))
