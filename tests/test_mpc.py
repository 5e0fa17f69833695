import itertools

import numpy as np
import pytest

from mpc_clone.core.mpc import LinearMPC, MPCParams, cost_weights, double_integrator
from mpc_clone.core.mpc_reference import ReferenceMPC


def _random_problem(rng, n, dense):
    x0 = rng.normal(scale=0.5, size=2 * n)
    x_ref = np.concatenate([rng.normal(scale=1.0, size=n), np.zeros(n)])
    lo = -rng.uniform(2.0, 8.0, n)
    hi = rng.uniform(2.0, 8.0, n)
    tmap = None
    if dense:
        a = rng.normal(scale=0.2, size=(n, n))
        tmap = np.eye(n) * 0.6 + a @ a.T
    return x0, x_ref, tmap, lo, hi


@pytest.mark.parametrize("dense", [False, True])
def test_fast_mpc_equals_paper_style_reference(dense):
    rng = np.random.default_rng(0)
    fast, ref = LinearMPC(3), ReferenceMPC(3)
    for _ in range(15):
        prob = _random_problem(rng, 3, dense)
        fast.reset()
        a, b = fast.solve(*prob), ref.solve(*prob)
        assert a.solved and b.solved
        np.testing.assert_allclose(a.u, b.u, atol=1e-4)


@pytest.mark.parametrize("dense", [False, True])
def test_bounds_are_respected(dense):
    rng = np.random.default_rng(1)
    mpc = LinearMPC(3)
    for _ in range(20):
        x0, x_ref, tmap, lo, hi = _random_problem(rng, 3, dense)
        x_ref[:3] *= 5  # far references push the bounds
        sol = mpc.solve(x0, x_ref, tmap, lo, hi)
        assert sol.solved
        tol = 1e-4
        assert np.all(np.abs(sol.plan) <= mpc.params.u_max + tol)
        t = np.eye(3) if tmap is None else tmap
        mapped = sol.plan @ t.T
        assert np.all(mapped >= lo - tol) and np.all(mapped <= hi + tol)


def _explicit_cost(u_plan, x0, x_ref, n, p):
    """Cost by simulating the Euler double integrator: independent of the condensing."""
    a, b = double_integrator(n, p.dt)
    q, r, qn = cost_weights(n, p)
    x, cost = x0.copy(), 0.0
    for k in range(p.horizon):
        uk = u_plan[k * n : (k + 1) * n]
        cost += (x - x_ref) @ q @ (x - x_ref) + uk @ r @ uk
        x = a @ x + b @ uk
    return cost + (x - x_ref) @ qn @ (x - x_ref)


def test_qp_optimum_by_brute_force_active_sets():
    """Enumerate every active set of a small box QP; the best feasible KKT point is the optimum."""
    n, p = 2, MPCParams(horizon=3, u_max=3.0)
    mpc = LinearMPC(n, p)
    rng = np.random.default_rng(2)
    h = mpc._hessian
    for _ in range(5):
        x0 = rng.normal(size=2 * n)
        x_ref = np.concatenate([rng.normal(scale=2.0, size=n), np.zeros(n)])
        g = mpc._grad_map @ np.concatenate([x0, x_ref])
        lo, hi = -rng.uniform(0.5, 2.0, n), rng.uniform(0.5, 2.0, n)
        lb = np.maximum(-p.u_max, np.tile(lo, p.horizon))
        ub = np.minimum(p.u_max, np.tile(hi, p.horizon))
        m = n * p.horizon
        best, best_cost = None, np.inf
        for pattern in itertools.product((0, 1, 2), repeat=m):  # 0 free, 1 at lower, 2 at upper
            u = np.where(np.array(pattern) == 1, lb, ub).astype(float)
            free = np.array(pattern) == 0
            if free.any():
                rhs = -(g[free] + h[np.ix_(free, ~free)] @ u[~free])
                u[free] = np.linalg.solve(h[np.ix_(free, free)], rhs)
            if np.any(u < lb - 1e-9) or np.any(u > ub + 1e-9):
                continue
            c = _explicit_cost(u, x0, x_ref, n, p)
            if c < best_cost:
                best, best_cost = u, c
        sol = mpc.solve(x0, x_ref, None, lo, hi)
        assert sol.solved
        np.testing.assert_allclose(sol.plan.ravel(), best, atol=1e-4)
        assert _explicit_cost(sol.plan.ravel(), x0, x_ref, n, p) == pytest.approx(best_cost, rel=1e-6)


def test_infeasible_bounds_are_reported_not_applied():
    mpc = LinearMPC(2)
    sol = mpc.solve(np.zeros(4), np.array([1.0, 1.0, 0, 0]), np.eye(2), np.array([1.0, 1.0]), np.array([-1.0, -1.0]))
    assert not sol.solved
    assert np.all(np.isnan(sol.u))


def test_warm_start_is_reset_per_episode():
    mpc = LinearMPC(3)
    prob = (np.zeros(6), np.array([0.5, -0.2, 0.1, 0, 0, 0]), None, -np.full(3, 5.0), np.full(3, 5.0))
    first = mpc.solve(*prob)
    mpc.solve(np.ones(6) * 0.1, *prob[1:])
    mpc.reset()
    again = mpc.solve(*prob)
    np.testing.assert_allclose(first.u, again.u, atol=1e-6)
