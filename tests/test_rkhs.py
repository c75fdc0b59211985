"""kdrc.embedding.rkhs.RKHSNorm against closed forms from numpy's eigendecomposition.

The estimator (module docstring): ``α = (K + λI)⁻¹ f`` and ``‖f‖ ≈ sqrt(αᵀ K α)``.
With ``K = U diag(k) Uᵀ`` and ``g = Uᵀ f`` that is ``sqrt(Σ k_i g_i² / (k_i + λ)²)``,
and for ``f = K c`` (an element of the span, true norm ``sqrt(cᵀ K c)``) it is
``sqrt(Σ k_i³ (Uᵀc)_i² / (k_i + λ)²)``: never above the true norm, and equal to it
as λ → 0.  The tests compare every factorisation path to these forms.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kdrc.core.errors import InputError, NotFittedError, ShapeError
from kdrc.embedding.rkhs import RKHSNorm
from kdrc.kernels.base import Gaussian
from kdrc.kernels.features import Nystrom


def _closed_form(K, lam, F):
    """sqrt(αᵀKα) per column of F, from the eigendecomposition (no solve, no cancellation)."""
    k, U = np.linalg.eigh(K)
    k = np.maximum(k, 0.0)  # K is PSD; eigh can return -1e-16 for the smallest
    G = U.T @ F
    return np.sqrt(np.einsum("i,ir->r", k / (k + lam) ** 2, G**2))


def _case(seed, m, gamma=5.0):
    rng = np.random.default_rng(seed)
    P = rng.uniform(0.0, 1.0, (m, 1))
    k = Gaussian(gamma)
    K = k.matrix(P, P)
    C = rng.normal(size=(m, 3))
    F = np.column_stack([K @ C, rng.normal(size=(m, 2))])  # 3 span elements, 2 rough
    return k, P, K, C, F


@pytest.mark.parametrize("dense", [True, False])
def test_norm_equals_the_eigendecomposition_closed_form(dense):
    """m = 120 (low-rank path when not dense: rank < 30 for this smooth kernel).

    Tolerance rtol 1e-6: the low-rank path is exact to a relative 1e-8 of the solve
    (kdrc.kernels.lowrank).  The reference itself is limited by eigh: its absolute
    eigenvalue error ~ eps · ‖K‖ ~ 1e-14 moves k/(k+λ)² by up to that / λ² = 1e-8 per
    unit of g² for the eigenvalues near 0, and the dense path's fᵀα − λ‖α‖² cancels
    terms of size ‖f‖²/λ to a relative eps · cond(K + λI) ~ 2e-11.  Measured: 3e-9
    (dense) and 5e-9 (low-rank), so 1e-6 has a 200-fold margin."""
    k, P, K, _, F = _case(0, 120)
    lam = 1e-3
    est = RKHSNorm(k, P, lam).fit(dense=dense)
    assert (est.factor_ is None) == dense
    np.testing.assert_allclose(est.norm(F), _closed_form(K, lam, F), rtol=1e-6)


def test_span_elements_approach_the_true_norm_from_below():
    """f = K c: the estimate is below sqrt(cᵀKc) by the factors k/(k+λ) and reaches it as λ
    falls; with λ = 1e-10 the components with k_i >> λ carry all of cᵀKc here (c is
    supported on 4 points far apart relative to the length scale, K c is dominated by the
    large eigenvalues), so rel 1e-4."""
    rng = np.random.default_rng(1)
    P = rng.uniform(0.0, 1.0, (60, 1))
    k = Gaussian(5.0)
    K = k.matrix(P, P)
    c = np.zeros(60)
    c[[3, 17, 41, 50]] = [1.0, -2.0, 0.5, 1.5]
    true = np.sqrt(c @ K @ c)
    previous = 0.0
    for lam in (1e-1, 1e-3, 1e-6, 1e-10):
        e = RKHSNorm(k, P, lam).fit(dense=True).norm(K @ c)
        assert previous <= e <= true * (1 + 1e-12)  # rises with falling λ, never above
        previous = e
    assert previous == pytest.approx(true, rel=1e-4)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(2, 40),
    lam=st.floats(1e-6, 1.0),
)
def test_estimate_never_exceeds_the_norm_of_a_span_element(seed, m, lam):
    """Σ k³ g²/(k+λ)² <= Σ k g² termwise; slack 1e-9 of the norm (the dense path's rounding,
    cond <= (m + λ)/λ <= 4e7, times eps, relative to the squared norm)."""
    rng = np.random.default_rng(seed)
    P = rng.uniform(0.0, 1.0, (m, 1))
    k = Gaussian(3.0)
    K = k.matrix(P, P)
    c = rng.normal(size=m)
    true = np.sqrt(max(c @ K @ c, 0.0))
    got = RKHSNorm(k, P, lam).fit(dense=True).norm(K @ c)
    assert 0.0 <= got <= true + 1e-9 * max(true, 1.0) + 1e-12


def test_feature_approximation_path_matches_the_dense_closed_form():
    """A Nyström factor with tol 1e-12 reproduces K to ~1e-12 entrywise (‖E‖ <= m · 1e-12):
    the squared norm then moves by O(‖E‖/λ) relative <= 1.5e-7 with λ = 1e-3 (measured
    3e-8), so rtol 1e-5."""
    k, P, K, _, F = _case(2, 150)
    lam = 1e-3
    est = RKHSNorm(k, P, lam).fit(approximation=Nystrom(rank=80, tol=1e-12))
    assert est.factor_ is not None and est.factor_.shape[0] == 150
    np.testing.assert_allclose(est.norm(F), _closed_form(K, lam, F), rtol=1e-5)


def test_shapes_zero_and_linearity():
    k, P, _, _, F = _case(3, 30)
    est = RKHSNorm(k, P, 1e-2).fit()
    one = est.norm(F[:, 0])
    assert np.ndim(one) == 0
    assert est.norm(F).shape == (5,)
    assert est.norm(F[:, :1]).shape == (1,)
    assert est.norm(np.zeros(30)) == 0.0
    # a norm: |t| ‖f‖ for t f (the estimate is sqrt of a quadratic form in f); rtol of
    # a few roundings
    assert est.norm(-3.0 * F[:, 0]) == pytest.approx(3.0 * one, rel=1e-12)


def test_spec_fields_take_precedence_over_fit_arguments():
    k, P, K, _, F = _case(4, 40)
    est = RKHSNorm(regularization=0.5).fit(P, k, regularization=1e-6)
    assert est.lambda_ == 0.5 and est.kernel_ is k and est.points_ is not None
    np.testing.assert_allclose(est.norm(F), _closed_form(K, 0.5, F), rtol=1e-8)


def test_errors():
    k, P, _, _, _ = _case(5, 10)
    with pytest.raises(NotFittedError, match="RKHSNorm is not fitted"):
        RKHSNorm(k, P, 1.0).norm(np.zeros(10))
    with pytest.raises(InputError, match="needs a kernel, points and a regularization"):
        RKHSNorm(k, P).fit()
    with pytest.raises(InputError, match="needs a kernel, points and a regularization"):
        RKHSNorm(points=P, regularization=1.0).fit()
    for bad in (0.0, -1.0, np.inf):
        with pytest.raises(InputError, match="RKHS-norm regularization λ' must be a finite number"):
            RKHSNorm(k, P, bad).fit()
    est = RKHSNorm(k, P, 1.0).fit()
    with pytest.raises(ShapeError, match="values has 9 rows, the norm has 10 points"):
        est.norm(np.zeros(9))
