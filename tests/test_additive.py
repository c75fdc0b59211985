"""The additive-noise model (``kdrc.AdditiveNoiseModel``) and its grid DP
(``kdrc.solve_additive``): the closed-form leave-one-out against refits, the mean and
noise it recovers on a known linear system, the value against the exact DP of the true
system (1-D and 2-D), the residual checks that refuse state-dependent or correlated
noise, and bad input."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

import kdrc
from kdrc.control.additive import solve_additive
from kdrc.core.errors import InputError, NotFittedError
from kdrc.embedding.additive import (
    MIN_TRANSITIONS_PER_ACTION,
    AdditiveNoiseModel,
    EmpiricalLaw,
    ResidualCheckError,
    loo_ridge,
)
from kdrc.embedding.base import clone

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def linear_data(n, sd_fn, seed=0, actions=(0.0, 1.0)):
    """x⁺ = 0.8 x + 0.5 a + w on x ~ U[-1, 1], w ~ N(0, sd_fn(x, a)²)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 1))
    A = rng.choice(np.asarray(actions), size=(n, 1))
    W = rng.normal(size=(n, 1)) * sd_fn(X, A)
    return kdrc.Transitions(X, A, 0.8 * X + 0.5 * A + W)


def test_loo_ridge_residuals_equal_refits():
    """e_i / (1 − h_ii) is the residual of the fit without row i (exact for a quadratic
    penalty): checked against 25 refits by least squares on the augmented system."""
    rng = np.random.default_rng(3)
    n, q = 25, 6
    Phi = rng.normal(size=(n, q))
    Y = rng.normal(size=(n, 2))
    pen = np.array([1e-9, 0.5, 0.5, 2.0, 2.0, 2.0])
    _, e, h = loo_ridge(Phi.copy(), Y, pen)
    loo = e / (1.0 - h)[:, None]
    for i in range(n):
        keep = np.arange(n) != i
        aug = np.vstack([Phi[keep], np.diag(np.sqrt(pen))])
        rhs = np.vstack([Y[keep], np.zeros((q, 2))])
        c = np.linalg.lstsq(aug, rhs, rcond=None)[0]
        np.testing.assert_allclose(loo[i], Y[i] - Phi[i] @ c, rtol=1e-8, atol=1e-10)


def test_linear_system_mean_and_noise_recovered():
    """2000 transitions, noise sd 0.1: the affine part fits the linear mean, so the error
    of f̂ is the least-squares error, ≈ 0.003–0.006 per action at the ends of [-1, 1]
    (1 SE); 0.025 is ≈ 4 SE.  The residual sd has a relative sampling sd of 1.6 %."""
    data = linear_data(2000, lambda X, A: 0.1)
    model = AdditiveNoiseModel().fit(data)
    assert model.fit(data) is model
    xs = np.linspace(-1, 1, 21)[:, None]
    for a in (0.0, 1.0):
        err = model.mean_next(xs, [[a]]) - (0.8 * xs + 0.5 * a)
        assert np.abs(err).max() < 0.025
    assert model.residuals_.std() == pytest.approx(0.1, rel=0.05)
    assert abs(model.residuals_.mean()) < 1e-12  # centred
    assert model.counts_.sum() == 2000
    assert model.actions_.tolist() == [[0.0], [1.0]]
    assert model.residual_checks_["failed"] is None


def test_tcl_value_against_exact_dp():
    """TCL, N(0, 0.4²), m = 3000, 18 transitions: the model's grid DP against the exact DP
    of the true TCL.  Measured over seeds 0-4: MAE over S 0.0035-0.026 (the embedding's
    defaults on the same data 0.012-0.030); tolerance 0.035."""
    tcl = kdrc.TCL(noise=stats.norm(0, 0.4))
    problem = kdrc.SafetyProblem(horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box([19], [22]))
    data = kdrc.sample_transitions(tcl, 3000, lower=[19], upper=[22], seed=0)
    model = AdditiveNoiseModel().fit(data, actions=problem.action_array)
    pts = np.linspace(19.05, 21.95, 30)[:, None]
    res = solve_additive(problem, model, points=pts)
    truth = kdrc.grid_dp(tcl, problem, 19.0, 22.0, cells=3000).value(pts)
    assert np.abs(res.values[0, 0] - truth).mean() < 0.035
    assert np.all((res.values >= 0) & (res.values <= 1))
    np.testing.assert_allclose(res.value(pts, 0), res.values[0, 0])
    # the policy is a grid policy with the problem's actions
    acts = res.policy_fn()(0, pts)
    assert set(np.unique(acts)) <= {0.0, 1.0}
    assert res.metadata["solver"] == "additive-grid"
    assert res.metadata["model"]["transitions_per_action"] == model.counts_.tolist()
    assert "kdrc_version" in res.metadata


def test_double_integrator_value_against_exact_dp():
    """The double integrator with noise on the velocity only (the position update is
    exact): the position residuals are treated as deterministic, and the model's value on
    80 × 80 cells lies within 0.015 (mean over the points) of the exact DP on 200 × 200
    (measured over seeds 0-4: 0.0021-0.0032; the true system's DP on 80 cells alone
    differs by 0.0016)."""
    accuracy = pytest.importorskip("accuracy")  # benchmarks/accuracy.py: the benchmark's DI
    di = accuracy.velocity_noise_integrator(0.1)
    problem = kdrc.SafetyProblem(
        horizon=8, actions=[[-1.0], [0.0], [1.0]], safe_set=kdrc.Box((-1.0, -1.0), (1.0, 1.0))
    )
    data = kdrc.sample_transitions(di, 3000, lower=[-1, -1], upper=[1, 1], seed=0)
    model = AdditiveNoiseModel().fit(data, actions=problem.action_array)
    assert model.residual_checks_["deterministic_coordinates"] == [0]
    pts = kdrc.tensor_grid([-0.95, -0.95], [0.95, 0.95], 9)
    res = solve_additive(problem, model, points=pts, cells=80)
    truth = kdrc.grid_dp_nd(di, problem, [-1, -1], [1, 1], 200).value(pts)
    assert np.abs(res.values[0, 0] - truth).mean() < 0.015
    assert res.policy_index.shape == (1, 8, pts.shape[0])


def test_state_dependent_noise_is_refused_with_the_check_named():
    data = linear_data(3000, lambda X, A: 0.05 + 0.2 * (X + 1))  # sd 0.05 .. 0.45
    model = AdditiveNoiseModel()
    with pytest.raises(ResidualCheckError, match="'spread' failed: residual coordinate 0") as e:
        model.fit(data)
    assert not hasattr(model, "fits_")  # a failed fit leaves it unfitted
    assert e.value.check == "spread"
    assert "state 0" in str(e.value)
    assert isinstance(e.value, InputError)
    model = AdditiveNoiseModel(check_residuals=False).fit(data)  # the user overrides
    assert max(model.residual_checks_["spread_ratios"].values()) > 2.0


def test_action_dependent_noise_is_refused():
    data = linear_data(3000, lambda X, A: np.where(A > 0.5, 0.3, 0.1))
    with pytest.raises(ResidualCheckError, match="depends on the action"):
        AdditiveNoiseModel().fit(data)


def test_correlated_noise_is_refused_by_the_grid_dp():
    rng = np.random.default_rng(0)
    n = 3000
    X = rng.uniform(-1, 1, (n, 2))
    A = rng.choice([-1.0, 1.0], size=(n, 1))
    W = rng.multivariate_normal([0, 0], [[0.01, 0.008], [0.008, 0.01]], size=n)
    data = kdrc.Transitions(X, A, 0.9 * X + 0.1 * A + W)
    model = AdditiveNoiseModel().fit(data)  # the model itself is fine (rvs keeps rows)
    problem = kdrc.SafetyProblem(
        horizon=3, actions=[[-1.0], [1.0]], safe_set=kdrc.Box((-1.0, -1.0), (1.0, 1.0))
    )
    with pytest.raises(ResidualCheckError, match="'independence' failed") as e:
        solve_additive(problem, model, cells=20)
    assert e.value.check == "independence"


def test_too_few_transitions_for_an_action_names_it():
    data = linear_data(2000, lambda X, A: 0.1)
    A = data.actions.copy()
    A[:10] = 2.0
    data = kdrc.Transitions(data.states, A, data.next_states)
    with pytest.raises(
        InputError, match=rf"action \[2.0\] was taken in 10 .*{MIN_TRANSITIONS_PER_ACTION}"
    ):
        AdditiveNoiseModel().fit(data, actions=[[0.0], [1.0], [2.0]])
    # leaving that action out of the set: its transitions inform no mean, and are dropped
    model = AdditiveNoiseModel().fit(data, actions=[[0.0], [1.0]])
    assert model.residuals_.shape == (1990, 1)


def test_bad_input():
    data = linear_data(500, lambda X, A: 0.1)
    with pytest.raises(NotFittedError):
        AdditiveNoiseModel().mean_next([[0.0]], [[0.0]])
    with pytest.raises(InputError, match="length_scale_factors"):
        AdditiveNoiseModel(length_scale_factors=(0.1, -1.0)).fit(data)
    with pytest.raises(InputError, match="max_spread_ratio"):
        AdditiveNoiseModel(max_spread_ratio=1.0).fit(data)
    model = AdditiveNoiseModel().fit(data)
    with pytest.raises(InputError, match=r"action \[0.5\] is not one of the fitted actions"):
        model.mean_next([[0.0]], [[0.5]])
    cost = kdrc.CostProblem(
        horizon=3,
        actions=[[0.0], [1.0]],
        stage_cost=kdrc.QuadraticCost(x_ref=[0.0], Q=[[1.0]], R=[[0.0]]),
    )
    with pytest.raises(InputError, match="give lower= and upper="):
        solve_additive(cost, model)
    with pytest.warns(kdrc.KdrcSupportWarning, match="extrapolated"):  # data on [-1, 1]
        res = solve_additive(cost, model, lower=[-2.0], upper=[2.0], cells=400, points=[[0.0]])
    assert res.values[0, 0, 0] > 0
    other = kdrc.SafetyProblem(horizon=3, actions=[[0.0], [3.0]], safe_set=kdrc.Box([-1], [1]))
    with pytest.raises(InputError, match=r"action \[3.0\]"):
        solve_additive(other, model)
    with pytest.raises(InputError, match="AdditiveNoiseModel"):
        solve_additive(other, object())


def test_estimator_contract():
    m = AdditiveNoiseModel(rank=50, seed=3)
    assert m.get_params()["rank"] == 50
    c = clone(m)
    assert c is not m and c.get_params() == m.get_params()
    assert not any(k.endswith("_") for k in vars(c))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=40), st.floats(-2e3, 2e3))
def test_empirical_law_is_a_cdf(samples, x):
    law = EmpiricalLaw(np.array(samples))
    F = law.cdf(np.array([x, x + 1.0]))
    assert 0.0 <= F[0] <= F[1] <= 1.0
    lo, hi = law.support()
    assert law.cdf(hi) == 1.0 and law.cdf(lo) == 0.0


# ------------------------------------------------------------ construction (c)
def _tcl_case(m, seed, horizon=10):
    tcl = kdrc.TCL(noise=stats.norm(0, 0.4))
    problem = kdrc.SafetyProblem(
        horizon=horizon, actions=[[0.0], [1.0]], safe_set=kdrc.Box([19], [22])
    )
    data = kdrc.sample_transitions(tcl, m, lower=[19], upper=[22], seed=seed)
    return tcl, problem, AdditiveNoiseModel().fit(data, actions=problem.action_array)


def test_construction_c_one_backup_equals_the_reference_band():
    """One backup of (c) against an independent path: each row's eroded next values and
    masses given to :func:`kdrc.solvers.band.band_worst_case` (the exact worst case at every
    value, no table, no thresholds).  Thresholds at every distinct value make the two
    equal up to the table's rounding of F̂ (up to 1/8192) and of n (down, ratio 1.03):
    both make (c) lower, by at most ≈ 3e-3 here."""
    from scipy.ndimage import minimum_filter1d

    from kdrc.control.additive import robust_expectation
    from kdrc.reference.grid import _transition_matrices
    from kdrc.solvers.band import band_worst_case

    _, _, model = _tcl_case(800, 2)
    edges = np.linspace(19.0, 22.0, 121)
    centres = 0.5 * (edges[1:] + edges[:-1])
    means = [model.mean_next(centres[:, None], [[a]])[:, 0] for a in (0.0, 1.0)]
    P = _transition_matrices(means, edges, model.noise, clamp=False)
    v = np.clip(1.0 - ((centres - 20.5) / 1.6) ** 2, 0.0, 1.0)
    n, alpha = model.residuals_.shape[0], 0.2
    Q = robust_expectation(P, v, [2, 3], n, alpha, levels=10_000)
    for j, w in enumerate((2, 3)):
        ve = minimum_filter1d(v, size=2 * w + 1, mode="constant", cval=0.0)
        dense = P[j].toarray() if hasattr(P[j], "toarray") else P[j]
        lost = 1.0 - dense.sum(axis=1)
        W = np.hstack([dense, lost[:, None]])  # the lost mass sits at value 0
        vals = np.append(ve, 0.0)
        ref = band_worst_case(W, vals, np.full(W.shape[0], float(n)), alpha)
        assert np.all(Q[j] <= ref + 1e-12)
        np.testing.assert_allclose(Q[j], ref, atol=3e-3)
        assert np.all(Q[j] <= dense @ v + 1e-12)  # never above the nominal backup


def test_construction_c_covers_and_orders():
    """Reduced coverage smoke test (the real figures are benchmarks/coverage.py's): on
    three data sets at m = 2000 the certified value lies below the exact value of its own
    policy at every point in S (measured ratio 0.71-0.86 at 10 transitions); it is never
    above the model's nominal value, and it decreases as the confidence rises."""
    xs = np.linspace(19.0, 22.0, 25)[:, None]
    for seed in range(3):
        tcl, problem, model = _tcl_case(2000, seed)
        nominal = solve_additive(problem, model, points=xs).values[0, 0]
        vals = {}
        for c in (0.8, 0.95, 0.99):
            res = solve_additive(problem, model, kdrc.Calibrated(confidence=c), points=xs)
            vals[c] = res.values[0, 0]
            truth = kdrc.grid_dp(tcl, problem, 19.0, 22.0, cells=2000, policy=res.policy_fn())
            assert np.all(vals[c] <= truth.value(xs) + 1e-9)
            assert np.all((vals[c] >= 0) & (vals[c] <= 1))
        assert np.all(vals[0.99] <= vals[0.95] + 1e-12)
        assert np.all(vals[0.95] <= vals[0.8] + 1e-12)
        assert np.all(vals[0.8] <= nominal + 1e-9)
        assert vals[0.95].mean() > 0.6 * nominal.mean()  # not vacuous
    cert = res.metadata["certificate"]
    assert cert["residuals"] == 2000 and cert["confidence"] == 0.99
    assert len(cert["erosion_cells"]) == 2 and min(w[0] for w in cert["erosion_cells"]) >= 1


def test_mean_band_covers_a_linear_mean():
    """The Scheffé band of the mean holds the true linear mean over all of [-1, 1] in most
    data sets at confidence 0.95 (measured: 18 of 20, seeds 0-19, whose data the test
    draws; a band that held everywhere by a wide margin would give 20, one that failed
    often fewer than 15)."""
    xs = np.linspace(-1, 1, 41)[:, None]
    held = 0
    for seed in range(20):
        model = AdditiveNoiseModel().fit(linear_data(600, lambda X, A: 0.1, seed=seed))
        err = np.abs(model.mean_next(xs, [[1.0]]) - (0.8 * xs + 0.5))
        held += bool(np.all(err <= model.mean_halfwidth(xs, [[1.0]], 0.95)))
    assert held >= 16


def test_construction_c_refuses_what_it_does_not_cover():
    _, problem, model = _tcl_case(500, 0, horizon=3)
    with pytest.raises(InputError, match="Nominal\\(\\) or Calibrated"):
        solve_additive(problem, model, kdrc.MMDBall(radii=[0.1]))
    cost = kdrc.CostProblem(
        horizon=3,
        actions=[[0.0], [1.0]],
        stage_cost=kdrc.QuadraticCost(x_ref=[20.5], Q=[[1.0]], R=[[0.0]]),
    )
    with pytest.raises(InputError, match="construction \\(c\\)"):
        solve_additive(cost, model, kdrc.Calibrated(), lower=[18.0], upper=[23.0])


def test_construction_c_cumulative_path_equals_the_indicator_product(monkeypatch):
    # Two ways to the CDF of the eroded value at the thresholds: runs of cells from the
    # rows' cumulative sums (the default up to MAX_CUMSUM_CELLS), and the transition
    # matrices times the indicators. The same up to rounding of the cumulative sums.
    import kdrc.control.additive as add

    _, problem, model = _tcl_case(1500, 4, horizon=6)
    xs = np.linspace(19.0, 22.0, 13)[:, None]
    spec = kdrc.Calibrated(confidence=0.9)
    fast = solve_additive(problem, model, spec, points=xs, cells=600)
    monkeypatch.setattr(add, "MAX_CUMSUM_CELLS", 0)
    slow = solve_additive(problem, model, spec, points=xs, cells=600)
    np.testing.assert_allclose(fast.grid.continuation, slow.grid.continuation, atol=1e-9)
    np.testing.assert_array_equal(fast.policy_index, slow.policy_index)


def test_a_grid_beyond_the_data_warns_and_is_recorded():
    # Data on [19.5, 21.5] only, the safe box [19, 22]: the mean is extrapolated at both
    # ends for both actions; data covering the box give no warning.
    tcl = kdrc.TCL(noise=stats.norm(0, 0.4))
    problem = kdrc.SafetyProblem(horizon=3, actions=[[0.0], [1.0]], safe_set=kdrc.Box([19], [22]))
    narrow = kdrc.sample_transitions(tcl, 1000, lower=[19.5], upper=[21.5], seed=0)
    model = AdditiveNoiseModel().fit(narrow, actions=problem.action_array)
    with pytest.warns(kdrc.KdrcSupportWarning, match=r"reaches past the states where action"):
        res = solve_additive(problem, model, cells=300)
    assert len(res.metadata["extrapolated"]) == 2
    assert res.metadata["extrapolated"][0]["grid"] == [19.0, 22.0]
    wide = kdrc.sample_transitions(tcl, 1000, lower=[19], upper=[22], seed=0)
    model = AdditiveNoiseModel().fit(wide, actions=problem.action_array)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", kdrc.KdrcSupportWarning)
        assert solve_additive(problem, model, cells=300).metadata["extrapolated"] == []
