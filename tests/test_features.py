import tracemalloc

import numpy as np
import pytest

from kdrc import (
    Box,
    ConditionalMeanEmbedding,
    CubicSpline,
    Delta,
    Gaussian,
    Laplacian,
    Matern32,
    Matern52,
    MMDBall,
    SafetyProblem,
    StateActionKernel,
    solve,
)
from kdrc.core.errors import InputError
from kdrc.kernels.features import Nystrom, RandomFourier, approximation_from_dict, fit_feature_map

GRID = np.linspace(18, 23, 35)[:, None]
PROBLEM = SafetyProblem(horizon=10, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))


def test_nystrom_is_exact_on_its_landmarks_and_close_elsewhere():
    r = np.random.default_rng(0)
    X = r.uniform(0, 3, (500, 1))
    k = Gaussian(10.0)
    fm = fit_feature_map(Nystrom(rank=200, tol=1e-12), k, X)
    F = fm.transform(X)
    np.testing.assert_allclose(F @ F.T, k.matrix(X, X), atol=1e-8)


@pytest.mark.parametrize("kernel", [Gaussian(2.0), Laplacian(0.7), Matern32(0.7), Matern52(0.7)])
def test_random_fourier_features_approximate_the_kernel(kernel):
    r = np.random.default_rng(1)
    X = r.normal(size=(200, 2))
    F = fit_feature_map(RandomFourier(features=4000, seed=2), kernel, X).transform(X)
    # Monte Carlo error of a kernel value with D features is ~ 1 / sqrt(D) = 0.016
    assert np.mean(np.abs(F @ F.T - kernel.matrix(X, X))) < 0.02


@pytest.mark.parametrize("combine, action", [("product", Delta()), ("sum", CubicSpline())])
def test_nystrom_path_values_match_exact_path(combine, action, tcl_data):
    tr = tcl_data(2000, seed=4)
    k = StateActionKernel(Gaussian(100.0), action, combine)
    exact = ConditionalMeanEmbedding(k, 1.0, bandwidth=None).fit(tr)
    low = ConditionalMeanEmbedding(k, 1.0, bandwidth=None, approximation=Nystrom(300)).fit(tr)
    a = solve(PROBLEM, exact, MMDBall((0.0, 0.01)), points=GRID).values
    b = solve(PROBLEM, low, MMDBall((0.0, 0.01)), points=GRID).values
    assert np.max(np.abs(a - b)) < 0.01
    np.testing.assert_allclose(
        low.weights([[20.0]], [[0.0]]).sum(), 1.0, atol=1e-10
    )  # normalised weights on the feature path too


def test_low_rank_path_forms_no_m_by_m_array(tcl_data):
    """m = 20000: an m x m float64 array is 3.2 GB; the whole fit + solve stays far below."""
    tr = tcl_data(20000, seed=5)
    cme = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(100.0), Delta()), approximation=Nystrom(200)
    )
    tracemalloc.start()
    cme.fit(tr)
    res = solve(PROBLEM, cme, MMDBall((0.0, 0.01)), points=GRID)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 400 * 2**20
    assert np.all((res.values >= 0) & (res.values <= 1))


def test_approximation_specs_are_validated():
    with pytest.raises(InputError, match="rank"):
        Nystrom(rank=0)
    with pytest.raises(InputError, match="landmarks"):
        Nystrom(landmarks="random")
    with pytest.raises(InputError, match="'nystrom' or 'random-fourier'"):
        approximation_from_dict({"type": "svd"})
    with pytest.raises(InputError, match="unknown key"):
        approximation_from_dict({"type": "nystrom", "size": 3})
    assert approximation_from_dict({"type": "nystrom", "rank": 50}) == Nystrom(50)
    with pytest.raises(InputError, match="shift-invariant"):
        fit_feature_map(RandomFourier(10), CubicSpline(), np.zeros((3, 1)))


@pytest.mark.parametrize("landmarks", ["kmeans", "uniform"])
def test_other_landmark_choices_run(landmarks):
    X = np.random.default_rng(3).uniform(0, 1, (300, 2))
    F = fit_feature_map(Nystrom(rank=40, landmarks=landmarks), Gaussian(5.0), X).transform(X)
    assert F.shape[0] == 300 and F.shape[1] <= 40
    assert np.mean(np.abs(F @ F.T - Gaussian(5.0).matrix(X, X))) < 0.01
