"""Tests of the moment-based (Yang 2018) worst case on a finite support (kdrc._moment)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from kdrc._moment import moment_directions, moment_worst_case
from kdrc.errors import InputError, ShapeError

HAS_CVXPY = importlib.util.find_spec("cvxpy") is not None
needs_cvxpy = pytest.mark.skipif(not HAS_CVXPY, reason="cvxpy is not installed")


def _scalar(seed: int, m: int = 40, q: int = 5):
    rng = np.random.default_rng(seed)
    Z = rng.uniform(18.5, 22.5, m)
    v = rng.uniform(0.0, 1.0, m)
    mean = rng.uniform(19.0, 22.0, q)
    var = rng.uniform(0.02, 0.08, q)
    return Z, v, mean, var


def _cvxpy_lp(Z, v, mean, var, b, c, sense):
    import cvxpy as cp

    mu = cp.Variable(len(Z), nonneg=True)
    D = Z - mean
    obj = cp.Minimize(v @ mu) if sense == "inf" else cp.Maximize(v @ mu)
    cons = [cp.sum(mu) == 1, cp.abs(D @ mu) <= b, (D**2) @ mu <= c * var]
    prob = cp.Problem(obj, cons)
    prob.solve(solver="CLARABEL")
    assert prob.status == "optimal"
    return float(prob.value)


@needs_cvxpy
@pytest.mark.parametrize("sense", ["inf", "sup"])
@pytest.mark.parametrize("batch", ["block", "loop"])
@pytest.mark.parametrize("b,c", [(0.1, 1.5), (0.0, 1.0), (0.3, 4.0)])
def test_lp_matches_cvxpy(sense, batch, b, c):
    Z, v, mean, var = _scalar(0)
    vals = moment_worst_case(v, Z, mean, var, b, c, sense=sense, batch=batch)
    refs = [_cvxpy_lp(Z, v, mean[i], var[i], b, c, sense) for i in range(len(mean))]
    np.testing.assert_allclose(vals, refs, atol=1e-6)


def test_block_equals_loop_and_weights_feasible():
    Z, v, mean, var = _scalar(1, m=300, q=12)
    a = moment_worst_case(v, Z, mean, var, 0.1, 1.5, batch="block", block_size=5, full_output=True)
    b = moment_worst_case(v, Z, mean, var, 0.1, 1.5, batch="loop")
    np.testing.assert_allclose(a.values, b, atol=1e-7)
    W = a.weights
    assert np.all(W >= -1e-12)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-9)
    D = Z[None, :] - mean[:, None]
    assert np.all(np.abs((W * D).sum(axis=1)) <= 0.1 + 1e-7)
    assert np.all((W * D**2).sum(axis=1) <= 1.5 * var + 1e-7)
    np.testing.assert_allclose(W @ v, a.values, atol=1e-9)


@needs_cvxpy
def test_b_zero_large_c_is_mean_only():
    import cvxpy as cp

    Z, v, mean, var = _scalar(2)
    vals = moment_worst_case(v, Z, mean, var, 0.0, 1e8)
    for i in range(len(mean)):
        mu = cp.Variable(len(Z), nonneg=True)
        prob = cp.Problem(cp.Minimize(v @ mu), [cp.sum(mu) == 1, (Z - mean[i]) @ mu == 0])
        prob.solve(solver="CLARABEL")
        assert abs(vals[i] - prob.value) <= 1e-6


@pytest.mark.parametrize("sense", ["inf", "sup"])
def test_monotone_in_b_and_c_and_in_range(sense):
    Z, v, mean, var = _scalar(3, m=80, q=6)
    prev = None
    for b in (0.0, 0.05, 0.1, 0.3):
        vals = moment_worst_case(v, Z, mean, var, b, 1.5, sense=sense)
        assert np.all((vals >= v.min() - 1e-12) & (vals <= v.max() + 1e-12))
        if prev is not None:
            assert np.all(vals <= prev + 1e-8) if sense == "inf" else np.all(vals >= prev - 1e-8)
        prev = vals
    prev = None
    for c in (1.0, 1.5, 3.0, 10.0):
        vals = moment_worst_case(v, Z, mean, var, 0.1, c, sense=sense)
        if prev is not None:
            assert np.all(vals <= prev + 1e-8) if sense == "inf" else np.all(vals >= prev - 1e-8)
        prev = vals


def test_vector_directions_is_outer_relaxation():
    rng = np.random.default_rng(4)
    Z = rng.uniform(0.0, 1.0, (60, 2))
    v = rng.uniform(0.0, 1.0, 60)
    mean = rng.uniform(0.3, 0.7, (4, 2))
    cov = np.array([[0.02, 0.006], [0.006, 0.03]])
    few = moment_worst_case(v, Z, mean, cov, 0.05, 1.5, directions=np.eye(2))
    many = moment_worst_case(v, Z, mean, cov, 0.05, 1.5)  # eigvecs and pair sums
    more = moment_worst_case(
        v, Z, mean, cov, 0.05, 1.5, directions=moment_directions(cov, n_random=40)
    )
    # more directions: smaller set, larger infimum
    assert np.all(few <= many + 1e-8)
    assert np.all(many <= more + 1e-8)
    if HAS_CVXPY:
        exact = moment_worst_case(v, Z, mean, cov, 0.05, 1.5, method="sdp")
        assert np.all(more <= exact + 1e-6)  # conservative for a lower bound


def test_infeasible_set_restore_nan_raise():
    Z, v, _, var = _scalar(5, m=30, q=3)
    far = np.array([10.0, 30.0, 40.0])  # outside the support's hull: empty for small b
    sol = moment_worst_case(v, Z, far, var, 0.1, 1.5, full_output=True)
    assert np.all(np.isfinite(sol.values)) and np.all(sol.relax > 0)
    assert np.all((sol.values >= v.min()) & (sol.values <= v.max()))
    nan = moment_worst_case(v, Z, far, var, 0.1, 1.5, on_infeasible="nan")
    assert np.all(np.isnan(nan))
    with pytest.raises(InputError, match="moment constraints"):
        moment_worst_case(v, Z, far, var, 0.1, 1.5, on_infeasible="raise")


def test_input_errors():
    Z, v, mean, var = _scalar(6)
    with pytest.raises(InputError, match="b must be >= 0"):
        moment_worst_case(v, Z, mean, var, -0.1, 1.5)
    with pytest.raises(InputError, match="c must be >= 1"):
        moment_worst_case(v, Z, mean, var, 0.1, 0.5)
    with pytest.raises(ShapeError):
        moment_worst_case(v[:3], Z, mean, var, 0.1, 1.5)
    with pytest.raises(InputError, match="positive definite"):
        moment_worst_case(v, Z, mean, -var, 0.1, 1.5)
    with pytest.raises(InputError, match="sense"):
        moment_worst_case(v, Z, mean, var, 0.1, 1.5, sense="max")
    with pytest.raises(InputError, match="exact only for d = 1"):
        moment_worst_case(v, np.c_[Z, Z], np.c_[mean, mean], np.eye(2), 0.1, 1.5, method="lp")
