"""Tests of the moment-based (Yang 2018) worst case on a finite support (kdrc.solvers.moment)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from kdrc.core.errors import InputError, ShapeError
from kdrc.solvers.moment import moment_directions, moment_worst_case

HAS_CVXPY = importlib.util.find_spec("cvxpy") is not None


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


@pytest.mark.cvxpy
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


@pytest.mark.cvxpy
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


# ------------------------------------------------- the vectorised exact d = 1 solver


def _random_instance(seed: int, m: int, q: int, *, ties: bool = False, step: bool = False):
    rng = np.random.default_rng(seed)
    Z = rng.uniform(18.5, 22.5, m)
    if ties:  # repeated support points
        Z[: m // 4] = Z[m // 4 : 2 * (m // 4)]
    if step:  # a safety-like value: 0 outside [19, 22], smooth inside
        v = np.where((Z >= 19.0) & (Z <= 22.0), 0.5 + 0.5 * np.sin(3 * Z), 0.0)
    else:
        v = rng.uniform(0.0, 1.0, m)
    mean = rng.uniform(18.0, 23.0, q)  # some outside the support: restoration
    var = rng.uniform(0.01, 0.08, q)
    return Z, v, mean, var


@pytest.mark.parametrize("sense", ["inf", "sup"])
@pytest.mark.parametrize(
    "seed,m,q,b,c,kw",
    [
        (10, 30, 25, 0.1, 1.5, {}),
        (11, 200, 60, 0.0, 1.0, {}),
        (12, 200, 60, 0.3, 4.0, {"ties": True}),
        (13, 500, 80, 0.05, 1.2, {"step": True}),
        (14, 8, 30, 0.02, 1.0, {}),
    ],
)
def test_simplex_matches_highs(sense, seed, m, q, b, c, kw):
    Z, v, mean, var = _random_instance(seed, m, q, **kw)
    sol = moment_worst_case(v, Z, mean, var, b, c, sense=sense, full_output=True)
    ref = moment_worst_case(v, Z, mean, var, b, c, sense=sense, batch="loop", full_output=True)
    np.testing.assert_allclose(sol.values, ref.values, atol=1e-7)
    np.testing.assert_allclose(sol.relax, ref.relax, rtol=1e-6, atol=1e-9)
    # certificates: the feasible weights attain the value, the dual bound is on the other side
    span = np.ptp(v)
    assert np.all(sol.gap <= 1e-9 * span + 1e-15)
    if sense == "inf":
        assert np.all(sol.bound <= sol.values + 1e-12)
    else:
        assert np.all(sol.bound >= sol.values - 1e-12)
    W = sol.weights
    bq = b + sol.relax * np.sqrt(var)
    S = (c + sol.relax) * var
    D = Z[None, :] - mean[:, None]
    assert np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(np.abs((W * D).sum(axis=1)) <= bq * (1 + 1e-9) + 1e-12)
    assert np.all((W * D**2).sum(axis=1) <= S * (1 + 1e-9) + 1e-12)
    np.testing.assert_allclose(W @ v, sol.values, atol=1e-12)


def test_simplex_restoration_is_the_phase_one_lp():
    from kdrc.solvers._moment_highs import _phase1
    from kdrc.solvers._moment_simplex import _restoration_1d

    rng = np.random.default_rng(20)
    for _ in range(10):
        Z = np.sort(rng.uniform(0.0, 1.0, int(rng.integers(2, 12))))
        mean = rng.uniform(-0.3, 1.3, 15)
        sig = rng.uniform(0.005, 0.1, 15)
        b, c = float(rng.uniform(0.0, 0.05)), float(rng.uniform(1.0, 2.0))
        t = _restoration_1d(Z, mean, sig, b, c)
        ref = [
            _phase1(Z[:, None], mean[i : i + 1], np.array([[sig[i] ** 2]]), np.array([b]), c, None)
            for i in range(15)
        ]
        np.testing.assert_allclose(t, ref, rtol=1e-7, atol=1e-9)


def test_simplex_many_queries_warm_start_and_units():
    # enough queries for the neighbour warm start (every 32nd, every 4th, the rest)
    from kdrc.solvers.moment import MomentWarmStart

    Z, v, mean, var = _random_instance(30, 700, 500, step=True)
    mean = np.sort(mean)
    warm = MomentWarmStart()
    first = moment_worst_case(v, Z, mean, var, 0.1, 1.5, warm=warm)
    sub = np.arange(0, 500, 7)
    ref = moment_worst_case(v, Z, mean[sub], var[sub], 0.1, 1.5, batch="loop")
    np.testing.assert_allclose(first[sub], ref, atol=1e-7)
    # the next stage's values, from the previous optimal bases: the same optimum
    v2 = np.clip(v + 0.05 * np.cos(5 * Z), 0.0, 1.0)
    cold = moment_worst_case(v2, Z, mean, var, 0.1, 1.5)
    hot = moment_worst_case(v2, Z, mean, var, 0.1, 1.5, warm=warm)
    np.testing.assert_allclose(hot, cold, atol=2e-9)
    assert warm.basis is not None and warm.basis.shape == (500, 4)
    # a warm start of other queries is ignored
    other = moment_worst_case(v2, Z, mean[::-1], var[::-1], 0.1, 1.5, warm=warm)
    np.testing.assert_allclose(other[::-1], cold, atol=2e-9)
    # units: z, m̂, b in mK, variances in mK², the same LP
    k = 1000.0
    scaled = moment_worst_case(v, k * Z, k * mean, k**2 * var, k * 0.1, 1.5)
    np.testing.assert_allclose(scaled, first, atol=2e-9)


def test_simplex_constant_values_and_nan_mode():
    Z, _, mean, var = _random_instance(40, 50, 12)
    sol = moment_worst_case(np.full(50, 0.25), Z, mean, var, 0.1, 1.5, full_output=True)
    np.testing.assert_allclose(sol.values, 0.25, atol=1e-15)
    assert np.all(sol.gap <= 1e-15)
    far = np.r_[mean, 10.0]
    vals = moment_worst_case(
        np.linspace(0, 1, 50),
        Z,
        far,
        np.r_[var, 0.05],
        0.1,
        1.5,
        on_infeasible="nan",
        full_output=True,
    )
    restored = moment_worst_case(
        np.linspace(0, 1, 50), Z, far, np.r_[var, 0.05], 0.1, 1.5, full_output=True
    )
    assert restored.relax[-1] > 0 and np.all(vals.relax == 0.0)
    np.testing.assert_array_equal(np.isnan(vals.values), restored.relax > 0)
    ok = restored.relax == 0
    np.testing.assert_allclose(vals.values[ok], restored.values[ok], atol=1e-12)


def test_batch_and_tol_errors():
    Z, v, mean, var = _scalar(7)
    with pytest.raises(InputError, match="batch"):
        moment_worst_case(v, Z, mean, var, 0.1, 1.5, batch="nope")
    with pytest.raises(InputError, match="tol"):
        moment_worst_case(v, Z, mean, var, 0.1, 1.5, tol=0.0)
    with pytest.raises(InputError, match="simplex"):
        moment_worst_case(v, np.c_[Z, Z], np.c_[mean, mean], np.eye(2), 0.1, 1.5, batch="simplex")


def test_simplex_falls_back_to_highs(monkeypatch):
    # queries the vectorised simplex does not certify are solved by HiGHS, with a dual bound
    import kdrc.solvers._moment_1d as mom  # where _lp_1d looks _cg_1d up

    def broken(line, mh, S, bq, basis, pool, tol_rc, **kw):
        n = mh.size
        return basis, np.zeros((n, 4)), np.full(n, -np.inf), pool, np.full(n, -1, np.int8)

    Z, v, mean, var = _random_instance(50, 120, 15)
    ref = moment_worst_case(v, Z, mean, var, 0.1, 1.5, batch="loop")
    monkeypatch.setattr(mom, "_cg_1d", broken)
    sol = moment_worst_case(v, Z, mean, var, 0.1, 1.5, full_output=True)
    np.testing.assert_allclose(sol.values, ref, atol=1e-7)
    assert np.all(sol.bound <= sol.values + 1e-7) and np.all(sol.gap <= 1e-6)
    np.testing.assert_allclose(sol.weights @ v, sol.values, atol=1e-12)
