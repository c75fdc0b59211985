"""Construction (b), the interval MDP on cells (``kdrc.solve_imdp``): the O-maximisation
against an LP, the Clopper–Pearson intervals, the solve's invariants (robust ≤ nominal
cell model, monotone in the confidence, probabilities in [0, 1], a reduced coverage
check against the exact value of the returned policy) and its bad input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.optimize import linprog

import kdrc
from kdrc.control.imdp import IntervalMDP, solve_imdp
from kdrc.core.errors import InputError
from kdrc.reference.groundtruth import grid_dp
from kdrc.solvers.interval import cp_interval, omax, omax_distribution


# ------------------------------------------------------------------ O-maximisation
def random_intervals(rng, rows: int, n: int):
    """Intervals around a random law per row (so the set is never empty), some tight,
    some with zero lower bounds, some with upper bounds of 1."""
    p = rng.dirichlet(np.ones(n) * 0.7, size=rows)
    lo = np.clip(p - rng.uniform(0, 0.3, (rows, n)) * (rng.random((rows, n)) < 0.8), 0, 1)
    hi = np.clip(p + rng.uniform(0, 0.3, (rows, n)), 0, 1)
    hi[rng.random((rows, n)) < 0.1] = 1.0
    return lo, hi


def lp_extreme(lo, hi, v, sense):
    """min (or max) of p·v over {lo <= p <= hi, Σp = 1} by HiGHS: the independent answer."""
    c = v if sense == "inf" else -v
    res = linprog(
        c,
        A_eq=np.ones((1, v.size)),
        b_eq=[1.0],
        bounds=list(zip(lo, hi, strict=True)),
        method="highs",
    )
    assert res.status == 0
    return res.fun if sense == "inf" else -res.fun


@pytest.mark.parametrize("sense", ["inf", "sup"])
@pytest.mark.parametrize("n", [1, 2, 5, 12])
def test_omax_matches_the_lp(rng, sense, n):
    lo, hi = random_intervals(rng, 40, n)
    if n == 1:
        lo[:], hi[:] = rng.uniform(0, 1, (40, 1)), 1.0
    v = rng.uniform(0, 1, n)
    v[rng.random(n) < 0.3] = v[0]  # ties
    got = omax(lo, hi, v, sense)
    want = np.array([lp_extreme(lo[i], hi[i], v, sense) for i in range(40)])
    # HiGHS solves to ~1e-9 primal feasibility; the greedy vertex is exact in floating point
    np.testing.assert_allclose(got, want, atol=1e-8)


def test_omax_with_values_per_row_matches_the_lp(rng):
    lo, hi = random_intervals(rng, 30, 6)
    V = rng.uniform(0, 1, (30, 6))
    got = omax(lo, hi, V)
    want = np.array([lp_extreme(lo[i], hi[i], V[i], "inf") for i in range(30)])
    np.testing.assert_allclose(got, want, atol=1e-8)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 9))
def test_omax_law_is_in_the_set_and_between_the_extremes(seed, n):
    rng = np.random.default_rng(seed)
    lo, hi = random_intervals(rng, 8, n)
    if n == 1:
        lo[:], hi[:] = 0.0, 1.0
    v = rng.uniform(-1, 2, n)
    for sense in ("inf", "sup"):
        p = omax_distribution(lo, hi, v, sense)
        assert np.all(p >= lo - 1e-12) and np.all(p <= hi + 1e-12)
        np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    low, high = omax(lo, hi, v, "inf"), omax(lo, hi, v, "sup")
    assert np.all(low <= high + 1e-12)
    assert np.all(low >= v.min() - 1e-12) and np.all(high <= v.max() + 1e-12)


def test_omax_refuses_an_empty_set():
    with pytest.raises(InputError, match="empty interval set"):
        omax(np.array([[0.6, 0.6]]), np.array([[1.0, 1.0]]), np.array([0.0, 1.0]))
    with pytest.raises(InputError, match="empty interval set"):
        omax(np.array([[0.0, 0.0]]), np.array([[0.3, 0.3]]), np.array([0.0, 1.0]))


# ------------------------------------------------------------- Clopper–Pearson
def test_cp_interval_against_beta_quantiles():
    n = np.array([10.0, 50.0, 200.0])
    s = np.array([0.0, 7.0, 200.0])
    lo, hi = cp_interval(n, s / n, 0.1)
    want_lo = np.where(s > 0, stats.beta.ppf(0.05, np.maximum(s, 1e-300), n - s + 1), 0.0)
    want_hi = np.where(s < n, stats.beta.ppf(0.95, s + 1, np.maximum(n - s, 1e-300)), 1.0)
    np.testing.assert_allclose(lo, want_lo, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(hi, want_hi, rtol=1e-9, atol=1e-12)


def test_cp_interval_is_nested_in_the_level(rng):
    n = rng.uniform(1, 500, 200)
    f = rng.uniform(0, 1, 200)
    f[:20] = 0.0
    last = (f, f)
    for alpha in (0.9, 0.5, 0.2, 0.05, 0.01):
        lo, hi = cp_interval(n, f, alpha)
        assert np.all(lo <= f) and np.all(hi >= f)
        assert np.all(lo <= last[0] + 1e-12) and np.all(hi >= last[1] - 1e-12)
        last = (lo, hi)
    lo, hi = cp_interval(0.0, 0.3, 0.2)  # no data: the whole unit interval
    assert lo == 0.0 and hi == 1.0


# ------------------------------------------------------------------ the solve
@pytest.fixture(scope="module")
def tcl_problem():
    return kdrc.SafetyProblem(
        horizon=8, actions=kdrc.TCL().actions, safe_set=kdrc.Box((19.0,), (22.0,))
    )


def test_robust_below_nominal_cell_model_and_in_the_unit_interval(tcl_cme, tcl_problem):
    cme = tcl_cme(800, 3)
    res = solve_imdp(tcl_problem, cme, IntervalMDP(cells=20), points=np.linspace(19, 22, 9))
    # the centre's masses lie in every interval, so the nominal cell model's law is in the
    # set: the robust value is below its optimal value at every stage and cell (exactly)
    assert np.all(res.cell_values <= res.nominal_cell_values + 1e-12)
    assert np.all((res.cell_values >= 0) & (res.cell_values <= 1))
    assert np.all((res.nominal_cell_values >= 0) & (res.nominal_cell_values <= 1))
    assert np.all(res.cell_values[-1] == 1.0)
    assert res.values.shape == (1, 9, 9) and res.policy_index.shape == (1, 8, 9)
    assert res.diagnostics["cells"] == [20] and res.diagnostics["level"] == pytest.approx(0.2)
    assert 0.0 < res.cell_values[0].mean() < res.nominal_cell_values[0].mean()


def test_monotone_in_the_confidence(tcl_cme, tcl_problem):
    cme = tcl_cme(800, 3)
    vals = [
        solve_imdp(tcl_problem, cme, IntervalMDP(confidence=c, cells=15)).cell_values
        for c in (0.8, 0.9, 0.95, 0.99)
    ]
    for looser, tighter in itertools.pairwise(vals):
        assert np.all(tighter <= looser + 1e-12)
    assert vals[-1][0].mean() < vals[0][0].mean()


def test_point_sets_and_signed_weights(tcl_cme, tcl_problem):
    cme = tcl_cme(800, 3)
    box = solve_imdp(tcl_problem, cme, IntervalMDP(cells=12))
    pts = solve_imdp(tcl_problem, cme, IntervalMDP(cells=12, hull="points"))
    # each point's set lies in the box hull: its worst case is higher, still below nominal
    assert np.all(pts.cell_values >= box.cell_values - 1e-12)
    assert np.all(pts.cell_values <= pts.nominal_cell_values + 1e-12)
    signed = solve_imdp(tcl_problem, cme, IntervalMDP(cells=12, weights="signed"))
    assert np.all(signed.cell_values <= signed.nominal_cell_values + 1e-12)
    assert signed.diagnostics["weights"] == "signed" and pts.diagnostics["hull"] == "points"


def test_values_and_policy_are_piecewise_constant_on_cells(tcl_cme, tcl_problem):
    cme = tcl_cme(800, 3)
    res = solve_imdp(tcl_problem, cme, IntervalMDP(cells=10))
    x = np.array([[19.01], [19.29], [19.31], [21.99], [22.0], [18.5], [22.5]])
    idx = res.cell_index(x)
    assert idx.tolist() == [0, 0, 1, 9, 9, -1, -1]
    v = res.value(x)
    assert v[0] == v[1] == res.cell_values[0, 0] and v[3] == v[4] == res.cell_values[0, 9]
    assert v[5] == v[6] == 0.0  # outside S
    a = res.policy(0, x)
    assert a.shape == (7, 1) and np.all(a[0] == a[1])
    np.testing.assert_array_equal(res.value(x, 8), [1, 1, 1, 1, 1, 0, 0])


def test_reduced_coverage_on_the_tcl(tcl_cme):
    """The robust value lies below the exact value of the returned policy (grid DP on the
    known model, 1000 cells) at every point, on one small data set; the margin is wide
    (the construction is conservative), so this is a smoke test of the direction."""
    system = kdrc.TCL(noise=stats.norm(0.0, 0.4))
    problem = kdrc.SafetyProblem(
        horizon=10, actions=system.actions, safe_set=kdrc.Box((19.0,), (22.0,))
    )
    xs = np.linspace(19.0, 22.0, 25)[:, None]
    res = solve_imdp(problem, tcl_cme(1000, 5), IntervalMDP(cells=20), points=xs)
    truth = grid_dp(system, problem, 19.0, 22.0, cells=1000, policy=res.policy_fn()).value(xs)
    assert np.all(res.values[0, 0] <= truth + 0.005)
    assert res.values[0, 0].mean() > 0.1 * truth.mean()


def test_reach_avoid_in_two_dimensions():
    system = kdrc.DoubleIntegrator()
    acts = np.array([[-0.5], [0.0], [0.5]])
    data = kdrc.sample_transitions(
        system, 600, lower=[-1.0, -1.0], upper=[1.0, 1.0], seed=2, actions=acts
    )
    cme = kdrc.ConditionalMeanEmbedding().fit(data)
    problem = kdrc.ReachAvoidProblem(
        horizon=3,
        actions=acts,
        safe_set=kdrc.Box([-1.0, -1.0], [1.0, 1.0]),
        target=kdrc.Box([-0.2, -0.2], [0.2, 0.2]),
    )
    xs = np.array([[0.3, 0.0], [0.0, 0.0], [-0.5, 0.2], [1.5, 0.0]])
    res = kdrc.solve_imdp(problem, cme, kdrc.IntervalMDP(cells=(8, 6)), points=xs)
    assert res.cell_values.shape == (4, 48)
    assert np.all(res.cell_values <= res.nominal_cell_values + 1e-12)
    assert np.all((res.values >= 0) & (res.values <= 1))
    v = res.values[0, 0]
    assert v[1] == 1.0 and v[3] == 0.0  # in the target; outside S
    assert np.all(res.cell_values[-1] == 0.0)  # terminal: only the target counts
    assert res.policy(0, xs).shape == (4, 1)


# --------------------------------------------------------------------- bad input
@pytest.mark.parametrize("c", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_confidence_outside_the_unit_interval(c):
    with pytest.raises(InputError, match="confidence"):
        IntervalMDP(confidence=c)


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(level=0.0), "level"),
        (dict(level=1.0), "level"),
        (dict(cells=0), "cells"),
        (dict(cells=2.5), "cells"),
        (dict(cells=(3, True)), "cells"),
        (dict(cell_points=1), "cell_points"),
        (dict(max_cells=0), "max_cells"),
        (dict(weights="abs"), "weights"),
        (dict(hull="convex"), "hull"),
    ],
)
def test_bad_spec(bad, match):
    with pytest.raises(InputError, match=match):
        IntervalMDP(**bad)


def test_too_many_cells(tcl_cme, tcl_problem):
    cme = tcl_cme(300, 1)
    with pytest.raises(InputError, match=r"3000 cells, more than max_cells = 2500"):
        solve_imdp(tcl_problem, cme, IntervalMDP(cells=3000))
    with pytest.raises(InputError, match="gives 2 axes; the states have 1"):
        solve_imdp(tcl_problem, cme, IntervalMDP(cells=(5, 5)))


def test_refuses_cost_problems_and_non_box_safe_sets(tcl_cme):
    cme = tcl_cme(300, 1)
    cost = kdrc.CostProblem(
        horizon=3,
        actions=((0.0,), (1.0,)),
        stage_cost=kdrc.QuadraticCost(x_ref=(20.5,), Q=((1.0,),)),
    )
    with pytest.raises(InputError, match="safety and reach-avoid"):
        solve_imdp(cost, cme)
    pred = kdrc.SafetyProblem(
        horizon=3,
        actions=((0.0,), (1.0,)),
        safe_set=kdrc.Predicate(lambda x: np.abs(x[:, 0] - 20.5) < 1.5, dim=1),
    )
    with pytest.raises(InputError, match="needs it as a Box"):
        solve_imdp(pred, cme)


def test_refuses_an_action_with_too_few_transitions(tcl_cme):
    cme = tcl_cme(300, 1)
    problem = kdrc.SafetyProblem(
        horizon=3, actions=((0.0,), (1.0,), (7.0,)), safe_set=kdrc.Box((19.0,), (22.0,))
    )
    with pytest.raises(InputError, match=r"action \[7.0\] has 0 transition"):
        solve_imdp(problem, cme)
