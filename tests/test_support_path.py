"""Tests of the path solver of the support ball (kdrc.solvers.support_path).

Independent answers: cvxpy + Clarabel on each query (a general conic solver),
and the per-query column generation of :class:`SupportProblem` at a tight
tolerance.  The path solver certifies every query from anchors; its bounds must
bracket the optimum and its gap must meet the tolerance it was given.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from kdrc.core.errors import InputError, ShapeError
from kdrc.kernels.base import Gaussian
from kdrc.solvers.mmd_support import SupportProblem, pivoted_cholesky
from kdrc.solvers.support_path import SupportPath


def _path_instance(seed: int = 0, m: int = 120, q: int = 90, gamma: float = 40.0):
    """A TCL-like family: 1-D support, CME weights of a smooth shifted bump per query."""
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(0.0, 1.0, m))
    z = 0.9 * x + 0.05 + rng.uniform(-0.05, 0.05, m)  # next states
    xq = np.sort(rng.uniform(0.1, 0.9, q))
    Kx = Gaussian(gamma).matrix(x[:, None], x[:, None])
    kq = Gaussian(gamma).matrix(x[:, None], xq[:, None])
    beta = np.linalg.solve(Kx + 0.05 * np.eye(m), kq).T  # signed, sums near 1
    beta = beta / beta.sum(axis=1, keepdims=True)
    F, _ = pivoted_cholesky(Gaussian(gamma), z[:, None], tol=1e-12)
    v = ((z > 0.3) & (z < 0.8)).astype(float) * (0.6 + 0.4 * np.sin(5 * z))
    return z, xq, beta, F, v


def _cvxpy_value(F, b, v, rho, sense):
    import cvxpy as cp

    w = cp.Variable(F.shape[0])
    obj = cp.Minimize(v @ w) if sense == "inf" else cp.Maximize(v @ w)
    prob = cp.Problem(obj, [w >= 0, cp.sum(w) == 1, cp.norm(F.T @ w - b) <= rho])
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == "optimal"
    return float(prob.value)


@pytest.mark.cvxpy
@pytest.mark.parametrize("sense", ["inf", "sup"])
def test_path_bounds_bracket_cvxpy(sense):
    # asked for 1e-7 (the anchors' column generation may stop a little short of it):
    # the bounds must bracket Clarabel's optimum to 1e-6
    _z, xq, beta, F, v = _path_instance(seed=1)
    path = SupportPath(beta, factor=F, states=xq, n_init=8)
    sol = path.solve(v, 0.08, sense=sense, tol=1e-7)
    assert np.all(sol.gap <= 1e-6)
    rows = np.linspace(0, len(xq) - 1, 12).round().astype(int)
    for i in rows:
        ref = _cvxpy_value(F, path.problem.b[i], v, sol.eps_used[i], sense)
        lo, hi = sorted((sol.dual[i], sol.primal[i]))
        assert lo - 1e-6 <= ref <= hi + 1e-6, (i, lo, ref, hi)
        assert abs(sol.values[i] - ref) <= 1e-6


@pytest.mark.parametrize("sense", ["inf", "sup"])
def test_path_matches_per_query_solver_with_fewer_exact_solves(sense):
    _z, xq, beta, F, v = _path_instance(seed=2, m=150, q=160)
    path = SupportPath(beta, factor=F, states=xq, n_init=6)
    sol = path.solve(v, 0.06, sense=sense, tol=1e-4)
    ref = SupportProblem(beta, factor=F).solve(v, 0.06, sense=sense, tol=1e-8)
    unrestored = ~sol.restored & ~ref.restored
    assert unrestored.sum() > 100
    scale = float(np.ptp(v))
    # both are certified: path's conservative value is within its gap of the optimum
    if sense == "inf":
        assert np.all(sol.dual[unrestored] <= ref.primal[unrestored] + 1e-9)
        assert np.all(sol.primal[unrestored] >= ref.dual[unrestored] - 1e-9)
    else:
        assert np.all(sol.dual[unrestored] >= ref.primal[unrestored] - 1e-9)
        assert np.all(sol.primal[unrestored] <= ref.dual[unrestored] + 1e-9)
    assert np.all(sol.gap <= 1e-4 * scale + 1e-12)
    diff = np.abs(sol.values - ref.values)[unrestored]
    assert diff.max() <= 1e-4 * scale + 1e-8
    assert sol.exact_solves < len(xq)  # most queries certified from anchors
    assert not np.all(sol.anchor)


def test_path_reuses_anchors_across_calls_and_stays_certified():
    z, xq, beta, F, v = _path_instance(seed=3)
    path = SupportPath(beta, factor=F, states=xq, n_init=6)
    first = path.solve(v, 0.05, tol=1e-4)
    v2 = np.clip(v * 0.9 + 0.05 * np.cos(7 * z), 0.0, 1.0)
    second = path.solve(v2, 0.05, tol=1e-4)
    fresh = SupportPath(beta, factor=F, states=xq, n_init=6).solve(v2, 0.05, tol=1e-4)
    assert np.all(second.anchor[first.anchor])  # anchors persist
    tol = 1e-4 * float(np.ptp(v2))
    assert np.all(np.abs(second.values - fresh.values) <= 2 * tol + 1e-9)
    assert np.all(second.gap <= tol + 1e-12)


def test_path_values_monotone_in_eps_and_within_range():
    _z, xq, beta, F, v = _path_instance(seed=4)
    path = SupportPath(beta, factor=F, states=xq)
    vals = [path.solve(v, e, tol=1e-5).values for e in (0.03, 0.06, 0.12)]
    for a, b in itertools.pairwise(vals):
        assert np.all(b <= a + 2e-5)  # infimum over a larger ball, up to the two gaps
    for x in vals:
        assert np.all((x >= v.min() - 1e-12) & (x <= v.max() + 1e-12))


def test_path_restored_queries_and_per_query_radii():
    _z, xq, beta, F, v = _path_instance(seed=5)
    path = SupportPath(beta, factor=F, states=xq)
    sol = path.solve(v, 0.0, tol=1e-4)
    assert np.all(sol.restored == (sol.eps_min > 0))
    assert np.all(sol.eps_used >= sol.eps_min)
    assert np.all(sol.eps_min_lower <= sol.eps_min + 1e-12)
    eps = np.linspace(0.04, 0.1, len(xq))
    sol2 = path.solve(v, eps, tol=1e-4)
    assert np.allclose(sol2.eps_used[~sol2.restored], eps[~sol2.restored])
    with pytest.raises(InputError, match="no distribution on the support"):
        path.solve(v, 0.0, on_infeasible="raise")


def test_path_bad_input():
    _z, xq, beta, F, v = _path_instance(seed=6, q=20)
    path = SupportPath(beta, factor=F, states=xq)
    with pytest.raises(ShapeError, match="v must have"):
        path.solve(v[:-1], 0.05)
    with pytest.raises(InputError, match="eps must be finite and >= 0"):
        path.solve(v, -0.1)
    with pytest.raises(ShapeError, match="eps must be a number or have 20 entries"):
        path.solve(v, np.ones(3))
    with pytest.raises(InputError, match="sense"):
        path.solve(v, 0.05, sense="max")
    with pytest.raises(InputError, match="tol"):
        path.solve(v, 0.05, tol=0.0)
    with pytest.raises(InputError, match="n_init"):
        SupportPath(beta, factor=F, n_init=1)
    with pytest.raises(ShapeError, match="one row per query"):
        SupportPath(beta, factor=F, states=xq[:-3])
