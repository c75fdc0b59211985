"""kdrc.kernels.lowrank against numpy/scipy dense linear algebra.

Independent answers: the Gram matrix formed in full, ``numpy.linalg.cholesky`` of its
pivoted block, Schur complements for the greedy pivot order, ``numpy.linalg.eigvalsh``
for the best possible rank-r residual, and ``numpy.linalg.solve`` for every solver.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.kernels.base import Gaussian, Laplacian
from kdrc.kernels.lowrank import (
    DEFAULT_RTOL,
    DenseSolver,
    LowRankSolver,
    dense_factor,
    factorize_kernel,
    pivoted_cholesky,
)


def _points(seed, m, d=1, width=3.0):
    return np.random.default_rng(seed).uniform(0.0, width, (m, d))


# ---------------------------------------------------------- pivoted Cholesky


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(2, 60),
    d=st.integers(1, 2),
    gamma=st.floats(0.5, 20.0),
    tol=st.sampled_from([1e-2, 1e-6, 1e-10]),
)
def test_residual_meets_the_documented_bound(seed, m, d, gamma, tol):
    """K − F Fᵀ (K formed densely) is PSD with diagonal <= tol · max diag K.

    Slack 1e-12: the residual is formed by one subtraction of O(1) entries after
    r <= 60 rank-one updates, so its rounding is a few hundred ulps of 1 at most.
    """
    Z = _points(seed, m, d)
    k = Gaussian(gamma)
    K = k.matrix(Z, Z)
    F, piv = pivoted_cholesky(k, Z, tol=tol)
    E = K - F @ F.T
    assert np.diag(E).max() <= tol * np.diag(K).max() + 1e-12
    assert np.linalg.eigvalsh(E).min() >= -1e-12
    # no rank-r matrix does better in trace than the trailing eigenvalues (Eckart–Young)
    r = F.shape[1]
    eig = np.linalg.eigvalsh(K)  # ascending
    assert np.trace(E) >= eig[: m - r].sum() - 1e-12
    assert len(set(piv.tolist())) == r == len(piv)


def test_full_rank_factor_is_numpys_cholesky_of_the_pivoted_block():
    """With tol = 0 on a positive definite K, F[piv] is the (unique, positive-diagonal)
    Cholesky factor of K[piv][:, piv]; rtol 1e-10: K is well conditioned (min eigenvalue
    of the Laplacian-kernel Gram on 12 spread points is ~0.1), so both factors are
    accurate to ~cond · eps."""
    Z = np.linspace(0.0, 5.0, 12)[:, None]
    k = Laplacian(1.0)
    K = k.matrix(Z, Z)
    assert np.linalg.eigvalsh(K).min() > 0.05
    F, piv = pivoted_cholesky(k, Z, tol=0.0)
    assert sorted(piv.tolist()) == list(range(12))
    np.testing.assert_allclose(F[piv], np.linalg.cholesky(K[np.ix_(piv, piv)]), atol=1e-10)
    np.testing.assert_allclose(F @ F.T, K, atol=1e-12)


def test_pivots_are_the_greedy_largest_schur_complement_diagonal():
    """Each pivot maximises the diagonal of the Schur complement of the pivots before it
    (computed here by a dense solve); the first is the largest diagonal entry (all equal to
    1 for a Gaussian kernel, so index 0: numpy's argmax takes the first)."""
    Z = _points(3, 40)
    k = Gaussian(2.0)
    K = k.matrix(Z, Z)
    _, piv = pivoted_cholesky(k, Z, tol=1e-8)
    assert piv[0] == 0
    for j in range(1, len(piv)):
        P = piv[:j]
        S = K - K[:, P] @ np.linalg.solve(K[np.ix_(P, P)], K[P, :])
        s = np.diag(S).copy()
        s[P] = -np.inf
        # ties within rounding may pick either: compare values, not indices
        assert s[piv[j]] == pytest.approx(s.max(), abs=1e-10)


def test_max_rank_caps_the_factor_and_kernels_without_diag_work():
    class NoDiag:  # only matrix(); the diagonal is then read off 1x1 blocks
        def matrix(self, X, Y):
            return Gaussian(5.0).matrix(X, Y)

    Z = _points(1, 50)
    F, piv = pivoted_cholesky(NoDiag(), Z, tol=0.0, max_rank=4)
    assert F.shape == (50, 4) and piv.shape == (4,)
    G, piv2 = pivoted_cholesky(Gaussian(5.0), Z, tol=0.0, max_rank=4)
    np.testing.assert_array_equal(piv, piv2)
    np.testing.assert_allclose(F, G, rtol=0, atol=0)
    # a flat Z is m points in 1-D
    H, _ = pivoted_cholesky(Gaussian(5.0), Z[:, 0], tol=0.0, max_rank=4)
    np.testing.assert_array_equal(H, G)


def test_zero_kernel_has_rank_zero():
    class Zero:
        def matrix(self, X, Y):
            return np.zeros((len(X), len(Y)))

        def diag(self, X):
            return np.zeros(len(X))

    F, piv = pivoted_cholesky(Zero(), np.zeros((5, 1)))
    assert F.shape == (5, 0) and piv.shape == (0,)


def test_pivoted_cholesky_errors():
    Z = np.zeros((3, 1))
    with pytest.raises(InputError, match="tol must be a finite number >= 0"):
        pivoted_cholesky(Gaussian(1.0), Z, tol=-1e-3)
    with pytest.raises(InputError, match="tol must be a finite number >= 0"):
        pivoted_cholesky(Gaussian(1.0), Z, tol=np.nan)
    with pytest.raises(InputError, match="max_rank must be >= 1"):
        pivoted_cholesky(Gaussian(1.0), Z, max_rank=0)
    with pytest.raises(ShapeError, match="expected a 2-D array"):
        pivoted_cholesky(Gaussian(1.0), np.zeros((3, 1, 1)))

    class BadDiag:
        def matrix(self, X, Y):
            return np.ones((len(X), len(Y)))

        def diag(self, X):
            return np.full(len(X), np.nan)

    with pytest.raises(NumericalError, match="kernel diagonal is not finite"):
        pivoted_cholesky(BadDiag(), Z)


# ------------------------------------------------------------------ solvers


def _spd(seed, m, lam):
    Z = _points(seed, m)
    K = Gaussian(3.0).matrix(Z, Z)
    B = np.random.default_rng(seed + 1).normal(size=(m, 3))
    return Z, K, B, K + lam * np.eye(m)


@pytest.mark.parametrize("lam", [1e-3, 1.0])
def test_low_rank_solver_from_factor_matches_numpy_solve(lam):
    """F Fᵀ + λI with any F (here 7 random columns): Woodbury against numpy.linalg.solve.

    The tolerance: both are backward stable, so each is within ~cond · eps of the
    truth; cond(F Fᵀ + λI) <= (‖F‖² + λ)/λ ~ 1e5 for λ = 1e-3, so a relative 1e-9
    of ‖x‖ leaves a 50-fold margin over 1e5 · 2.2e-16."""
    rng = np.random.default_rng(0)
    F = rng.normal(size=(30, 7))
    B = rng.normal(size=(30, 4))
    A = F @ F.T + lam * np.eye(30)
    s = LowRankSolver.from_factor(F, lam)
    assert s.rank == 7 and np.isnan(s.residual_trace) and s.jitter == 0.0
    want = np.linalg.solve(A, B)
    np.testing.assert_allclose(s.solve(B), want, rtol=0, atol=1e-9 * np.abs(want).max())
    # ridge_norm_sq = vᵀα − λ‖α‖² = αᵀ(A − λI)α = ‖Fᵀα‖² with α = A⁻¹v from numpy (the
    # first form cancels: vᵀα ~ ‖v‖²/λ for the part of v outside the range of F)
    ref = np.sum((F.T @ want) ** 2, axis=0)
    np.testing.assert_allclose(s.ridge_norm_sq(B), ref, rtol=1e-8)
    cancelling = np.einsum("ir,ir->r", B, want) - lam * np.einsum("ir,ir->r", want, want)
    np.testing.assert_allclose(cancelling, ref, atol=1e-12 * np.sum(B**2) / lam)
    # a single right-hand side keeps its shape
    assert s.solve(B[:, 0]).shape == (30,)


def test_dense_factor_matches_numpy_solve_and_records_no_jitter():
    """rtol 1e-9: cond(K + 0.01 I) <= (m + 0.01)/0.01 = 4e3, two backward-stable solves."""
    _, K, B, A = _spd(0, 40, 0.01)
    s = dense_factor(lambda: K.copy(), 0.01)
    assert isinstance(s, DenseSolver) and s.jitter == 0.0 and s.rank is None
    np.testing.assert_allclose(s.solve(B), np.linalg.solve(A, B), rtol=1e-9)


def test_dense_factor_retries_with_jitter_and_rebuilds():
    """An indefinite diagonal −1e-11 fails; the retry adds 1e-10 · mean(diag) = 1e-10 · 2/3
    and succeeds; ``build`` is called once per try (a failed factorisation overwrites)."""
    calls = []

    def build():
        calls.append(1)
        return np.diag([1.0, 1.0, -1e-11])

    s = dense_factor(build, 0.0)
    assert len(calls) == 2
    assert s.jitter == pytest.approx(1e-10 * (2.0 - 1e-11) / 3.0, rel=1e-12)
    # the factor is of diag(1 + j, 1 + j, j − 1e-11)
    x = s.solve(np.ones(3))
    np.testing.assert_allclose(x, 1.0 / (np.array([1.0, 1.0, -1e-11]) + s.jitter), rtol=1e-6)


def test_dense_factor_gives_up_with_numerical_error():
    calls = []

    def build():  # eigenvalues 3 and -1: no jitter this small helps
        calls.append(1)
        return np.array([[1.0, 2.0], [2.0, 1.0]])

    with pytest.raises(NumericalError, match=r"Gram \+ 0\.5 I failed .* increase the regul"):
        dense_factor(build, 0.5, max_tries=2)
    assert len(calls) == 3  # the first try and two retries


def test_dense_factor_error_names_the_largest_jitter_tried():
    # indefinite, mean diagonal 1; max_tries = 1 tries jitter 0, then 1e-10 · 1 = 1e-10
    G = np.array([[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(NumericalError, match=r"jitter 1e-10;"):
        dense_factor(lambda: G.copy(), 0.0, max_tries=1)


# -------------------------------------------------------- factorize_kernel


def _resid_bound_check(s, K, lam, B, rtol):
    """‖(K+λI)⁻¹B − (FFᵀ+λI)⁻¹B‖ <= ‖A⁻¹‖ ‖E‖ ‖Ã⁻¹B‖ <= (tr E / λ) ‖Ã⁻¹B‖ per column,
    with tr E <= rtol · λ (the documented stopping rule): a relative rtol of the solution,
    plus 1e-9 for the dense reference's rounding (cond <= (m + λ)/λ ~ 2e5)."""
    want = np.linalg.solve(K + lam * np.eye(len(K)), B)
    got = s.solve(B)
    err = np.linalg.norm(got - want, axis=0)
    assert np.all(err <= (rtol + 1e-9) * np.linalg.norm(got, axis=0))


@pytest.mark.parametrize("rtol", [DEFAULT_RTOL, 1e-4])
def test_factorize_kernel_low_rank_path_is_exact_to_rtol(rtol):
    lam = 1e-3
    Z, K, B, _ = _spd(4, 200, lam)
    k = Gaussian(3.0)
    built = []
    s = factorize_kernel(k, Z, lam, lambda: built.append(1) or K.copy(), rtol=rtol)
    assert isinstance(s, LowRankSolver) and not built  # the m x m Gram is never built
    assert s.rank < 50  # 0.25 · m: a smooth kernel in 1-D has a small numerical rank
    # the recorded residual trace is the dense one and meets the stopping rule
    true_trace = np.trace(K - s.F @ s.F.T)
    assert s.residual_trace == pytest.approx(max(true_trace, 0.0), abs=1e-12)
    assert true_trace <= rtol * lam
    _resid_bound_check(s, K, lam, B, rtol)


def test_factorize_kernel_dense_path_when_rank_is_high_or_m_is_small_or_forced():
    """rtol 1e-9 against numpy: cond(K + λI) <= (m + λ)/λ <= 2e4 here."""
    lam = 0.01
    # a rough kernel on spread points has full numerical rank
    Z = np.linspace(0.0, 100.0, 200)[:, None]
    k = Laplacian(5.0)
    K = k.matrix(Z, Z)
    B = np.random.default_rng(0).normal(size=(200, 2))
    for s in (
        factorize_kernel(k, Z, lam, lambda: K.copy()),
        factorize_kernel(Gaussian(3.0), Z[:60], lam, lambda: K[:60, :60].copy()),  # m < 64
        factorize_kernel(Gaussian(3.0), Z, lam, lambda: K.copy(), max_rank_fraction=0.0),
    ):
        assert isinstance(s, DenseSolver)
        n = s.factor[0].shape[0]
        want = np.linalg.solve(K[:n, :n] + lam * np.eye(n), B[:n])
        np.testing.assert_allclose(s.solve(B[:n]), want, rtol=1e-9)
