"""Tests of the exact MMD-ball solver on a finite support (kdrc.solvers.mmd_support)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kdrc.core.errors import InputError, ShapeError
from kdrc.kernels.base import Gaussian
from kdrc.solvers._support_records import _factor_from_gram
from kdrc.solvers.mmd_support import (
    SupportProblem,
    pivoted_cholesky,
    support_worst_case,
)


def _instance(seed: int, m: int, d: int = 1, gamma: float = 10.0, q: int = 4, noise=0.0):
    rng = np.random.default_rng(seed)
    Z = rng.uniform(0.0, 1.0, (m, d))
    K = Gaussian(gamma).matrix(Z, Z)
    beta = rng.dirichlet(np.ones(m), q)
    if noise:
        beta = beta * rng.uniform(0.9, 1.1, (q, 1)) + rng.normal(0.0, noise, (q, m))
    v = rng.uniform(0.0, 1.0, m)
    return Z, K, beta, v


def _reference(F, b, v, eps, sense):
    import cvxpy as cp

    w = cp.Variable(F.shape[0])
    obj = cp.Minimize(v @ w) if sense == "inf" else cp.Maximize(v @ w)
    ball = cp.norm(F.T @ w - b) <= eps if eps > 1e-7 else F.T @ w == b  # radius ~ 0
    prob = cp.Problem(obj, [w >= 0, cp.sum(w) == 1, ball])
    try:
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    except cp.SolverError:
        prob.solve(solver="CLARABEL")
    if prob.status != "optimal":  # tight tolerances can stall on degenerate balls
        prob.solve(solver="CLARABEL")
    assert prob.status == "optimal"
    return float(prob.value)


def _check_certificates(sol, ref, sense, slack=2e-7):
    if sense == "inf":
        assert np.all(sol.dual <= ref + slack)
        assert np.all(ref <= sol.primal + slack)
    else:
        assert np.all(sol.dual >= ref - slack)
        assert np.all(ref >= sol.primal - slack)


# ---------------------------------------------------------------------------
# against cvxpy + Clarabel
# ---------------------------------------------------------------------------


@pytest.mark.cvxpy
@pytest.mark.parametrize("sense", ["inf", "sup"])
@pytest.mark.parametrize(
    "seed,m,d,gamma", [(0, 12, 1, 10.0), (1, 30, 2, 10.0), (2, 45, 1, 50.0), (3, 60, 1, 1.0)]
)
def test_matches_cvxpy_in_simplex(seed, m, d, gamma, sense):
    _, K, beta, v = _instance(seed, m, d, gamma)
    prob = SupportProblem(beta, K=K)
    for eps in (0.02, 0.1, 0.5, 3.0):
        sol = prob.solve(v, eps, sense=sense)
        assert np.all(sol.converged)
        refs = np.array(
            [_reference(prob.F, prob.b[i], v, sol.eps_used[i], sense) for i in range(prob.q)]
        )
        np.testing.assert_allclose(sol.values, refs, atol=1e-6)
        _check_certificates(sol, refs, sense)


@pytest.mark.cvxpy
@pytest.mark.parametrize("sense", ["inf", "sup"])
@pytest.mark.parametrize("seed,m,gamma", [(4, 25, 10.0), (5, 50, 50.0)])
def test_matches_cvxpy_signed_weights(seed, m, gamma, sense):
    """CME-like weights: negative entries, sums off one (some radii are restored)."""
    _, K, beta, v = _instance(seed, m, 1, gamma, noise=0.01)
    prob = SupportProblem(beta, K=K)
    for eps in (0.05, 0.2, 1.0):
        sol = prob.solve(v, eps, sense=sense)
        refs = np.array(
            [_reference(prob.F, prob.b[i], v, sol.eps_used[i], sense) for i in range(prob.q)]
        )
        _check_certificates(sol, refs, sense, slack=1e-6)
        ok = ~sol.restored
        np.testing.assert_allclose(sol.values[ok], refs[ok], atol=1e-6)
        # restored (near-degenerate) balls: certified, gap small
        assert np.all(np.abs(sol.values - refs) <= sol.gap + 1e-6)
        assert np.all(sol.gap[~ok] <= 1e-4)


@pytest.mark.cvxpy
def test_low_rank_factor_matches_cvxpy():
    rng = np.random.default_rng(7)
    Z = np.sort(rng.uniform(0.0, 2.0, 80))
    F, _ = pivoted_cholesky(Gaussian(20.0), Z, tol=1e-9)
    beta = rng.dirichlet(np.ones(80), 3)
    v = (Z > 0.7).astype(float) * rng.uniform(0.8, 1.0, 80)
    sol = support_worst_case(v, beta, 0.05, factor=F)
    refs = [_reference(F, beta[i] @ F, v, sol.eps_used[i], "inf") for i in range(3)]
    np.testing.assert_allclose(sol.values, refs, atol=1e-6)


# ---------------------------------------------------------------------------
# properties
# ---------------------------------------------------------------------------


def test_primal_point_is_feasible():
    _, K, beta, v = _instance(11, 40, 1, 10.0, noise=0.01)
    prob = SupportProblem(beta, K=K)
    sol = prob.solve(v, 0.1)
    W = sol.weights()
    assert W.shape == (prob.q, prob.m)
    assert np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    mmd = np.linalg.norm(W @ prob.F - prob.b, axis=1)
    assert np.all(mmd <= sol.eps_used * (1 + 1e-9) + 1e-15)
    np.testing.assert_allclose(W @ v, sol.primal, atol=1e-12)
    assert np.all(sol.dual <= sol.primal + 1e-12)


def test_eps_zero_in_simplex_gives_nominal():
    # a well-conditioned Gram matrix: the zero ball is {β} up to the 1e-7 floor
    rng = np.random.default_rng(12)
    Z = np.linspace(0.0, 1.0, 8)[:, None]
    K = Gaussian(50.0).matrix(Z, Z)
    beta = rng.dirichlet(np.ones(8), 4)
    v = rng.uniform(0.0, 1.0, 8)
    sol = support_worst_case(v, beta, 0.0, K=K)
    assert not np.any(sol.restored)
    assert np.all(sol.eps_used <= 2e-7)
    np.testing.assert_allclose(sol.values, beta @ v, atol=1e-6)
    sol = support_worst_case(v, beta, 0.0, K=K, sense="sup")
    np.testing.assert_allclose(sol.values, beta @ v, atol=1e-6)


def test_large_eps_gives_extremes():
    _, K, beta, v = _instance(13, 30, 2, 10.0)
    sol = support_worst_case(v, beta, 10.0, K=K)
    np.testing.assert_allclose(sol.values, v.min(), atol=1e-12)
    sol = support_worst_case(v, beta, 10.0, K=K, sense="sup")
    np.testing.assert_allclose(sol.values, v.max(), atol=1e-12)


def test_values_within_range_and_sup_is_negated_inf():
    _, K, beta, v = _instance(14, 25, 1, 10.0, noise=0.01)
    a = support_worst_case(v, beta, 0.1, K=K, sense="sup")
    b = support_worst_case(-v, beta, 0.1, K=K, sense="inf")
    np.testing.assert_allclose(a.values, -b.values, atol=1e-9)
    assert np.all((a.values >= v.min() - 1e-12) & (a.values <= v.max() + 1e-12))


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    m=st.integers(3, 25),
    noise=st.sampled_from([0.0, 0.01]),
    sense=st.sampled_from(["inf", "sup"]),
)
def test_monotone_in_eps(seed, m, noise, sense):
    _, K, beta, v = _instance(seed, m, 1, 10.0, q=2, noise=noise)
    prob = SupportProblem(beta, K=K)
    prev = None
    for eps in (0.0, 0.01, 0.03, 0.1, 0.3, 1.0):
        sol = prob.solve(v, eps, sense=sense)
        if prev is not None:
            slack = 1e-6 + sol.gap + prev.gap
            if sense == "inf":
                assert np.all(sol.values <= prev.values + slack)
            else:
                assert np.all(sol.values >= prev.values - slack)
        prev = sol


def test_warm_start_and_reuse():
    _, K, beta, v = _instance(15, 40, 1, 10.0, noise=0.01)
    prob = SupportProblem(beta, K=K)
    s1 = prob.solve(v, 0.1)
    s2 = prob.solve(0.9 * v + 0.05, 0.1, warm=s1)
    s3 = SupportProblem(beta, K=K).solve(0.9 * v + 0.05, 0.1)
    np.testing.assert_allclose(s2.values, s3.values, atol=2e-6)
    s4 = support_worst_case(0.9 * v + 0.05, beta, 0.1, factor=prob.F, warm=s1)
    assert s4.problem is prob
    np.testing.assert_allclose(s4.values, s2.values, atol=2e-6)


# ---------------------------------------------------------------------------
# infeasibility
# ---------------------------------------------------------------------------


def test_infeasible_ball_is_restored_or_flagged():
    _, K, beta, v = _instance(16, 20, 1, 10.0)
    half = 0.5 * beta  # sums to 0.5: far from every distribution
    sol = support_worst_case(v, half, 0.01, K=K)
    assert np.all(sol.restored)
    assert np.all(sol.eps_used >= sol.eps_min)
    assert np.all(sol.eps_min_lower <= sol.eps_min + 1e-12)
    assert np.all(sol.eps_min_lower > 0.01)
    assert np.all((sol.values >= v.min()) & (sol.values <= v.max()))
    # continuity: solving at the restored radius directly gives the same answer
    again = support_worst_case(v, half, sol.eps_used, K=K)
    assert not np.any(again.restored)
    np.testing.assert_allclose(again.values, sol.values, atol=1e-5)
    nan = support_worst_case(v, half, 0.01, K=K, on_infeasible="nan")
    assert np.all(np.isnan(nan.values))
    with pytest.raises(InputError, match="no distribution on the support"):
        support_worst_case(v, half, 0.01, K=K, on_infeasible="raise")


# ---------------------------------------------------------------------------
# pivoted Cholesky
# ---------------------------------------------------------------------------


class _Counting:
    def __init__(self, kernel):
        self.kernel = kernel
        self.cols = 0

    def matrix(self, X, Y):
        assert np.asarray(Y).shape[0] == 1, "pivoted_cholesky must evaluate single columns"
        self.cols += 1
        return self.kernel.matrix(X, Y)

    def diag(self, X):
        return self.kernel.diag(X)


def test_pivoted_cholesky_accuracy_and_columns():
    rng = np.random.default_rng(0)
    Z = rng.uniform(0.0, 3.0, (300, 1))
    ker = _Counting(Gaussian(5.0))
    F, piv = pivoted_cholesky(ker, Z, tol=1e-10)
    assert ker.cols == F.shape[1] == len(piv) < 300
    K = Gaussian(5.0).matrix(Z, Z)
    R = K - F @ F.T
    assert np.abs(R).max() <= 1e-9
    assert np.all(np.linalg.eigvalsh(R) >= -1e-9)
    assert np.allclose(np.triu(F[piv], 1), 0.0)
    F2, _ = pivoted_cholesky(Gaussian(5.0), Z, tol=1e-10, max_rank=5)
    assert F2.shape == (300, 5)


def test_factor_from_gram_and_errors():
    _, K, beta, v = _instance(17, 10, 1, 10.0)
    F = _factor_from_gram(K)
    np.testing.assert_allclose(F @ F.T, K, atol=1e-12)
    with pytest.raises(InputError, match="exactly one of K"):
        SupportProblem(beta)
    with pytest.raises(InputError, match="exactly one of K"):
        SupportProblem(beta, K=K, factor=F)
    with pytest.raises(ShapeError):
        SupportProblem(beta[:, :5], K=K)
    prob = SupportProblem(beta, K=K)
    with pytest.raises(InputError, match="sense"):
        prob.solve(v, 0.1, sense="max")
    with pytest.raises(InputError, match="eps"):
        prob.solve(v, -0.1)
    with pytest.raises(ShapeError):
        prob.solve(v[:3], 0.1)
    with pytest.raises(InputError, match="not positive semidefinite"):
        SupportProblem(beta, K=K - 2 * np.eye(10))
    with pytest.raises(InputError, match="tol"):
        pivoted_cholesky(Gaussian(1.0), np.zeros((3, 1)), tol=-1)


def test_anchored_mode_is_certified():
    rng = np.random.default_rng(21)
    Z = np.sort(rng.uniform(0.0, 2.0, 120))
    F, _ = pivoted_cholesky(Gaussian(20.0), Z, tol=1e-9)
    centres = np.sort(rng.uniform(0.2, 1.8, 40))
    beta = np.exp(-40.0 * (Z[None, :] - centres[:, None]) ** 2)
    beta /= beta.sum(axis=1, keepdims=True)
    v = 1.0 / (1.0 + np.exp(-(Z - 0.8) / 0.05))
    prob = SupportProblem(beta, factor=F)
    exact = prob.solve(v, 0.05, tol=1e-7)
    anch = prob.solve(v, 0.05, tol=1e-4, anchors=8)
    assert np.all(anch.gap <= 1e-4 + 1e-12)
    assert np.all(anch.dual <= exact.primal + 1e-9)
    assert np.all(exact.dual <= anch.primal + 1e-9)
    W = anch.weights()
    assert np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(np.linalg.norm(W @ F - prob.b, axis=1) <= anch.eps_used * (1 + 1e-9))
    np.testing.assert_allclose(W @ v, anch.primal, atol=1e-10)


def test_spd_system_solves_and_survives_bad_members():
    """The IPMs' factored Newton systems: exact on SPD members (vs numpy's LU
    solve, to round-off), a shifted factor on a PSD-singular or indefinite one,
    and a finite diagonal fallback on a non-finite one, without failing the batch."""
    from kdrc.solvers._ipm import _SPDSystem

    rng = np.random.default_rng(3)
    s = 12
    A = rng.standard_normal((5, s, s))
    H = A @ A.transpose(0, 2, 1) + np.eye(s)
    Q = np.linalg.qr(A[1])[0]
    lam = np.concatenate([np.geomspace(1.0, 1e-3, s - 1), [-1e-13]])
    H[1] = (Q * lam) @ Q.T  # indefinite by round-off: one eigenvalue -1e-13
    H[2] = -np.eye(s)  # indefinite
    H[3, 0, 0] = np.nan
    rhs = rng.standard_normal((5, s))
    H0 = H.copy()
    X, Y = _SPDSystem(H).solve(rhs)
    good = [0, 4]
    np.testing.assert_allclose(
        X[good], np.linalg.solve(H0[good], rhs[good][..., None])[..., 0], rtol=1e-10, atol=1e-12
    )
    np.testing.assert_allclose(
        Y[good], np.linalg.solve(H0[good], np.ones((2, s, 1)))[..., 0], rtol=1e-10, atol=1e-12
    )
    # the member indefinite by round-off is solved with one of the documented
    # shifts, 1e-12 (1 + max |diag|) 100^k (the first; condition ~1e12, hence 1e-3)
    base = 1e-12 * (1.0 + np.abs(np.diag(H0[1])).max())
    shifted = [np.linalg.solve(H0[1] + base * 100.0**k * np.eye(s), rhs[1]) for k in range(8)]
    np.testing.assert_allclose(X[1], shifted[0], rtol=1e-3)
    assert not np.allclose(X[1], shifted[1], rtol=1e-3)
    assert np.all(np.isfinite(X))
    np.testing.assert_allclose(X[2], rhs[2])  # the |diagonal| fallback of -I is I
