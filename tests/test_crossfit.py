"""Cross-fitting (kdrc.control.crossfit): the double DP and the fixed-policy evaluation,
each against an independent implementation with the embedding's explicit weights, the
reductions that must hold exactly, the grid DP of a fixed policy, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import kdrc
from kdrc.control.crossfit import evaluate_policy, solve_crossfit, split_folds
from kdrc.core.errors import InputError

PROBLEM = kdrc.SafetyProblem(horizon=5, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,)))
SYSTEM = kdrc.TCL(noise=stats.norm(0.0, 0.4))
POINTS = np.linspace(18.5, 22.5, 13)[:, None]


def fixed_cme() -> kdrc.ConditionalMeanEmbedding:
    """Fixed kernel and λ (no selection: fast, and the same on every fold)."""
    kernel = kdrc.StateActionKernel(kdrc.Gaussian(20.0), kdrc.Delta())
    return kdrc.ConditionalMeanEmbedding(kernel, 0.1, bandwidth="fixed")


@pytest.fixture(scope="module")
def data():
    return kdrc.sample_transitions(SYSTEM, 600, lower=[19.0], upper=[22.0], seed=4)


def explicit_values(problem, W, terms, choose):
    """Safety DP with explicit weight matrices: ``W`` a list of (n, M, m) per fold over the
    same n query rows (the first m rows the data's next states); ``choose(k, Qs)`` -> the
    stage's value before the problem's terms (n,).  Returns the stage values (N + 1, n)."""
    N, m = problem.horizon, W[0].shape[2]
    V = np.empty((N + 1, W[0].shape[0]))
    V[N] = terms.terminal
    for k in range(N - 1, -1, -1):
        qs = [w @ V[k + 1, :m] for w in W]
        V[k] = problem.stage_values(choose(k, qs), terms)
    return V


def test_split_folds_is_a_seeded_partition():
    f = split_folds(101, 3, seed=7)
    assert sorted(np.concatenate(f).tolist()) == list(range(101))
    assert [len(x) for x in f] == [34, 34, 33]
    assert all(np.array_equal(a, b) for a, b in zip(f, split_folds(101, 3, seed=7), strict=True))
    assert not np.array_equal(f[0], split_folds(101, 3, seed=8)[0])
    for bad in (1, 0, True, 2.5):
        with pytest.raises(InputError, match="folds"):
            split_folds(10, bad)


def test_identical_folds_are_the_ordinary_dp(data):
    """With every fold the whole data set, choosing with one fold and evaluating with the
    other is the max: exactly kdrc.solve's nominal DP (values and policy)."""
    ref = kdrc.solve(PROBLEM, fixed_cme().fit(data), points=POINTS)
    every = np.arange(data.m)
    cf = solve_crossfit(PROBLEM, data, fixed_cme(), folds=[every, every], points=POINTS)
    np.testing.assert_allclose(cf.values, ref.values, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(cf.policy_index, ref.policy_index)
    np.testing.assert_allclose(cf.value(POINTS[:4], 2)[:, 0], ref.value(POINTS[:4], 2)[:, 0])


def test_two_folds_against_explicit_weights(data):
    """The double DP against an independent implementation on the folds' explicit weights:
    v = ½ (Q_B(a_A) + Q_A(a_B)), a_f = argmax Q_f, on the rows of every next state."""
    cf = solve_crossfit(PROBLEM, data, fixed_cme(), folds=2, seed=3, points=POINTS)
    A, B = cf.fold_index
    Q = np.vstack([data.next_states, POINTS])  # every transition is in a fold
    terms = PROBLEM.terms(Q)
    acts = PROBLEM.action_array
    W = []
    for idx in (A, B):
        w = fixed_cme().fit(data.subset(idx)).weights(Q, acts)  # (n, M, m_f)
        full = np.zeros((Q.shape[0], acts.shape[0], data.m))
        full[:, :, idx] = w  # on the rows of the whole data's next states
        W.append(full)

    def double(k, qs):
        qa, qb = qs
        ia, ib = qa.argmax(axis=1), qb.argmax(axis=1)
        pick = lambda q, i: np.take_along_axis(q, i[:, None], 1)[:, 0]  # noqa: E731
        return 0.5 * (pick(qb, ia) + pick(qa, ib))

    V = explicit_values(PROBLEM, W, terms, double)
    m = data.m
    np.testing.assert_allclose(cf.values[0], V[:, m:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(cf.sample_values[:, :, 0], V[:, :m], rtol=0, atol=1e-10)
    # the values at the output points are what evaluate gives there
    np.testing.assert_allclose(cf.value(POINTS)[:, 0], cf.values[0, 0], rtol=0, atol=1e-12)
    # from the same next values it lies below the best of the folds' mean Q-values, and
    # the "mean" rule is that best
    qa, qb = (w @ V[1, :m] for w in W)
    mean_max = PROBLEM.stage_values(0.5 * (qa + qb).max(axis=1), terms)[m:]
    assert np.all(cf.values[0, 0] <= mean_max + 1e-12)
    assert np.any(cf.values[0, 0] < mean_max - 1e-6)
    mean = solve_crossfit(PROBLEM, data, fixed_cme(), folds=2, seed=3, points=POINTS, rule="mean")
    W2 = [0.5 * (W[0] + W[1])]
    V2 = explicit_values(PROBLEM, W2, terms, lambda k, qs: qs[0].max(axis=1))
    np.testing.assert_allclose(mean.values[0], V2[:, m:], rtol=0, atol=1e-10)
    assert cf.metadata["crossfit"]["fold_sizes"] == [300, 300]
    with pytest.raises(InputError, match="cannot be saved"):
        cf.save("unused")


def test_fixed_policy_against_explicit_weights(data):
    """evaluate_policy under the nominal set is the chain v_k = W[π_k] v_{k+1}."""
    cme = fixed_cme().fit(data)
    Q = np.vstack([data.next_states, POINTS])
    W = cme.weights(Q, PROBLEM.action_array)

    def policy(k, X):  # heater on below a stage-dependent threshold
        return (X[:, :1] < 20.0 + 0.2 * k).astype(float)

    idx = [policy(k, Q)[:, 0].astype(int) for k in range(PROBLEM.horizon)]
    pick = lambda q, i: np.take_along_axis(q, i[:, None], 1)[:, 0]  # noqa: E731
    V = explicit_values(PROBLEM, [W], PROBLEM.terms(Q), lambda k, qs: pick(qs[0], idx[k]))
    pv = evaluate_policy(PROBLEM, cme, policy, points=POINTS)
    m = data.m
    np.testing.assert_allclose(pv.values[0], V[:, m:], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(pv.policy_index[0], np.stack(idx)[:, m:])
    # evaluate applies the fixed policy, not the max
    np.testing.assert_allclose(pv.value(POINTS, 1)[:, 0], V[1, m:], rtol=0, atol=1e-10)
    # it is at most the optimal nominal value of the same data (same chain, max ≥ π)
    opt = kdrc.solve(PROBLEM, cme, points=POINTS)
    assert np.all(pv.values[0, 0] <= opt.values[0, 0] + 1e-12)


def test_fixed_policy_reproduces_its_own_dp(data):
    """The policy a solve returns, evaluated on the same data and set, gives that solve's
    values exactly (nominal and calibrated)."""
    cme = fixed_cme().fit(data)
    for amb in (kdrc.Nominal(), kdrc.Calibrated(confidence=0.9)):
        res = kdrc.solve(PROBLEM, cme, amb, points=POINTS)
        pv = evaluate_policy(PROBLEM, cme, res.policy_fn(), amb, points=POINTS)
        np.testing.assert_allclose(pv.values, res.values, rtol=0, atol=1e-12)


def test_fixed_policy_against_the_grid_dp():
    """Against the exact value of the same policy (kdrc.grid_dp(policy=...)): the
    estimate's error at m = 3000, 3 stages, is the embedding's error, of the size the
    optimal value shows on the same data: measured 0.022 in the mean over S on this seed
    (0.022-0.040 on seeds 0-2; the optimal value's 0.011-0.024), so 0.05.  The policy is
    0.37 below the optimum in the same mean, so an evaluation that took the max instead
    would fail by far."""
    prob = kdrc.SafetyProblem(
        horizon=3, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
    )
    d = kdrc.sample_transitions(SYSTEM, 3000, lower=[19.0], upper=[22.0], seed=0)
    cme = fixed_cme().fit(d)
    pts = np.linspace(19.05, 21.95, 15)[:, None]

    def policy(k, X):
        return (X[:, :1] < 20.5).astype(float)

    pv = evaluate_policy(prob, cme, policy, points=pts)
    exact = kdrc.grid_dp(SYSTEM, prob, 19.0, 22.0, cells=2000, policy=policy).value(pts)
    assert np.mean(np.abs(pv.values[0, 0] - exact)) <= 0.05
    optimum = kdrc.grid_dp(SYSTEM, prob, 19.0, 22.0, cells=2000).value(pts)
    assert np.mean(optimum - exact) > 0.3


def test_bad_input(data):
    cme = fixed_cme().fit(data)
    with pytest.raises(InputError, match="not one of the problem's actions"):
        evaluate_policy(PROBLEM, cme, lambda k, X: np.full((X.shape[0], 1), 0.5))
    with pytest.raises(InputError, match="callable"):
        evaluate_policy(PROBLEM, cme, "greedy")
    with pytest.raises(InputError, match="rule"):
        solve_crossfit(PROBLEM, data, fixed_cme(), rule="max")
    with pytest.raises(InputError, match="at least 2 folds"):
        solve_crossfit(PROBLEM, data, fixed_cme(), folds=[np.arange(10)])
    with pytest.raises(InputError, match="outside"):
        solve_crossfit(PROBLEM, data, fixed_cme(), folds=[np.arange(10), np.array([data.m])])


def test_tabulated_policy_and_stage_values_apply_each_results_own_backup(data):
    """``policy_fn(states=X)`` and ``evaluate_stages`` (what the coverage benchmark, the
    exported policy table and the exact DP of a policy use) give, at every stage, what
    ``evaluate`` gives: the cross-fitted backup for a CrossFitResult, the fixed policy for
    a PolicyValue — not the plain max-over-actions backup of the base class."""
    cf = solve_crossfit(PROBLEM, data, fixed_cme(), folds=2, seed=3, points=POINTS)
    pv = evaluate_policy(
        PROBLEM, fixed_cme().fit(data), lambda k, X: np.ones((X.shape[0], 1)), points=POINTS
    )
    X = np.linspace(19.0, 22.0, 9)[:, None]
    for res in (cf, pv):
        vals, idx = res.evaluate_stages(X)
        assert vals.shape[0] == idx.shape[0] == PROBLEM.horizon
        table = res.policy_fn(states=X)
        plain = res.policy_fn()
        for k in range(PROBLEM.horizon):
            v, i = res.evaluate(X, k)
            np.testing.assert_array_equal(vals[k], v)
            np.testing.assert_array_equal(idx[k], i)
            np.testing.assert_array_equal(table(k, X), plain(k, X))
    # the fixed policy's action is 1 everywhere, which the max would not always pick
    assert np.all(pv.evaluate_stages(X)[1] == 1)
