import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kdrc.core.errors import InputError, ShapeError
from kdrc.kernels.base import (
    CubicSpline,
    Delta,
    Gaussian,
    Laplacian,
    Matern32,
    Matern52,
    StateActionKernel,
    gram_matvec,
    kernel_from_dict,
    kernel_to_dict,
    sq_dist,
)


def test_gaussian_matches_formula_per_dimension(rng):
    X, Y = rng.normal(size=(7, 3)), rng.normal(size=(5, 3))
    g = (0.5, 2.0, 10.0)
    K = Gaussian(g).matrix(X, Y)
    ref = np.exp(-(((X[:, None, :] - Y[None, :, :]) ** 2) * np.array(g)).sum(-1))
    np.testing.assert_allclose(K, ref, rtol=1e-14)
    # the paper's sign: exp(-gamma |x - x'|^2) <= 1
    assert np.all(K <= 1.0)


def test_length_scale_constructor():
    assert Gaussian.from_length_scale(0.5).gamma == pytest.approx(2.0)
    assert Gaussian.from_length_scale([1.0, 0.5]).gamma == pytest.approx((0.5, 2.0))


@pytest.mark.parametrize(
    "kernel, fn",
    [
        (Laplacian(0.7), lambda r: np.exp(-r)),
        (Matern32(0.7), lambda r: (1 + np.sqrt(3) * r) * np.exp(-np.sqrt(3) * r)),
        (Matern52(0.7), lambda r: (1 + np.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-np.sqrt(5) * r)),
    ],
)
def test_stationary_closed_forms(kernel, fn, rng):
    X, Y = rng.normal(size=(6, 2)), rng.normal(size=(4, 2))
    r = np.linalg.norm(X[:, None] - Y[None], axis=-1) / 0.7
    np.testing.assert_allclose(kernel.matrix(X, Y), fn(r), rtol=1e-12, atol=1e-15)


def test_cubic_spline_on_binary_actions():
    a = np.array([[0.0], [1.0]])
    np.testing.assert_allclose(CubicSpline().matrix(a, a), [[1, 1], [1, 7 / 3]])


def test_delta_kernel():
    a = np.array([[0.0, 1.0], [1.0, 1.0], [0.0, 1.0]])
    np.testing.assert_array_equal(Delta().matrix(a, a), [[1, 0, 1], [0, 1, 0], [1, 0, 1]])


@settings(max_examples=25, deadline=None)
@given(
    st.sampled_from([Gaussian(3.0), Laplacian(0.5), Matern32(0.5), Matern52(0.5), CubicSpline()]),
    st.integers(2, 25),
    st.integers(1, 4),
    st.integers(0, 10_000),
)
def test_gram_is_symmetric_psd(kernel, n, d, seed):
    X = np.abs(np.random.default_rng(seed).normal(size=(n, d)))
    K = kernel.matrix(X, X)
    np.testing.assert_allclose(K, K.T, atol=1e-12)
    assert np.linalg.eigvalsh(K).min() > -1e-9 * max(1.0, np.abs(K).max())


def test_sq_dist_high_dimension_matches_direct(rng):
    X, Y = rng.normal(size=(9, 12)), rng.normal(size=(8, 12))
    direct = ((X[:, None] - Y[None]) ** 2).sum(-1)
    np.testing.assert_allclose(sq_dist(X, Y), direct, rtol=1e-10, atol=1e-12)


def test_blocked_matvec_equals_dense_product(rng):
    X, Y, V = rng.normal(size=(103, 2)), rng.normal(size=(57, 2)), rng.normal(size=(57, 3))
    k = Gaussian(0.8)
    dense = k.matrix(X, Y) @ V
    # a block of 4 rows at a time
    np.testing.assert_allclose(gram_matvec(k, X, Y, V, max_bytes=8 * 57 * 4), dense, rtol=1e-13)


def test_state_action_combinations(rng):
    X, A = rng.normal(size=(5, 1)), np.array([[0.0], [1.0], [1.0], [0.0], [1.0]])
    kx, ka = Gaussian(2.0).matrix(X, X), CubicSpline().matrix(A, A)
    prod = StateActionKernel(Gaussian(2.0), CubicSpline(), "product").matrix(X, A, X, A)
    summ = StateActionKernel(Gaussian(2.0), CubicSpline(), "sum").matrix(X, A, X, A)
    np.testing.assert_allclose(prod, kx * ka)
    np.testing.assert_allclose(summ, kx + ka)


def test_kernel_dict_round_trip():
    for k in [Gaussian((1.0, 2.0)), Laplacian(0.3), Matern52(2.0), CubicSpline(), Delta()]:
        assert kernel_from_dict(kernel_to_dict(k)) == k
    assert kernel_from_dict({"type": "gaussian", "length_scale": 0.5}) == Gaussian(2.0)


def test_bad_kernel_input():
    with pytest.raises(InputError, match="gamma"):
        Gaussian(-1.0)
    with pytest.raises(InputError, match="length_scale"):
        Matern32(0.0)
    with pytest.raises(InputError, match="must be one of"):
        kernel_from_dict({"type": "rbf"})
    with pytest.raises(InputError, match="unknown parameter"):
        kernel_from_dict({"type": "gaussian", "sigma": 1.0})
    with pytest.raises(ShapeError, match="dimension 2"):
        Gaussian((1.0, 1.0)).matrix(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(InputError, match="non-finite"):
        Gaussian(1.0).matrix(np.array([[np.nan]]), np.zeros((1, 1)))
    with pytest.raises(InputError, match="combine"):
        StateActionKernel(Gaussian(1.0), Delta(), "max")


@pytest.mark.parametrize("ls", [1e-300, 1e300, (1.0, 1e-200)])
def test_length_scales_whose_inverse_square_leaves_float64_are_refused(ls):
    # a Laplacian with length_scale 1e-300 had 1 / ls² = inf and 0 · inf = nan kernel values
    for make in (Laplacian, Matern32, Matern52, Gaussian.from_length_scale):
        with pytest.raises(InputError, match=r"length_scale must lie in \[1e-150, 1e\+150\]"):
            make(ls)


def test_distances_past_float64_give_kernel_zero_without_a_warning():
    import warnings

    X = np.array([[0.0], [1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning may escape
        K = Gaussian(1e308).matrix(X, X)
        L = Laplacian(1e-150).matrix(X, X)
    np.testing.assert_array_equal(K, np.eye(2))
    np.testing.assert_array_equal(L, np.eye(2))
