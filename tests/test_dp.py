"""The robust DP against independent answers: exact grid DP and Monte Carlo rollouts."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from kdrc import (
    TCL,
    Box,
    ConditionalMeanEmbedding,
    CostProblem,
    CubicSpline,
    Delta,
    Gaussian,
    MMDBall,
    Nominal,
    QuadraticCost,
    ReachAvoidProblem,
    SafetyProblem,
    StateActionKernel,
    sample_transitions,
    solve,
)
from kdrc.core.errors import InputError, NotFittedError, ShapeError
from kdrc.reference.groundtruth import grid_dp, monte_carlo

GRID = np.linspace(18.0, 23.0, 35)[:, None]
S = Box((19.0,), (22.0,))
IN_S = S.contains(GRID)
ACTIONS = [[0.0], [1.0]]


def tcl(sd):
    return TCL(noise=stats.norm(0.0, sd))


@pytest.fixture(scope="module")
def case_sd04():
    """TCL with N(0, 0.4²) noise: true safety 0.50–0.87 over S for 18 transitions."""
    system = tcl(0.4)
    problem = SafetyProblem(horizon=18, actions=ACTIONS, safe_set=S)
    truth = grid_dp(system, problem, 19.0, 22.0, cells=3000)
    return system, problem, truth


@pytest.mark.slow
def test_default_settings_meet_accuracy_target_at_m7000(case_sd04):
    """Issue target: MAE of the ε = 0 safety value over grid points in S <= 0.02 at m = 7000.

    The error floor is statistical: the value of 18 transitions is very sensitive to the
    spread of the noise, and a 1.3 % low empirical noise sd in one data set (sd 0.5 case)
    moved the values by +0.04 for *every* estimator.  For sd 0.4, data seeds 1-5 gave MAE
    0.018, 0.013, 0.020, 0.011, 0.026 (benchmarks/accuracy.py); this test uses seed 1.
    """
    system, problem, truth = case_sd04
    tr = sample_transitions(system, 7000, lower=[19], upper=[22], seed=1)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)
    res = solve(problem, cme, Nominal(), points=GRID)
    err = np.abs(res.values[0, 0] - truth.value(GRID))[IN_S]
    assert err.mean() <= 0.02
    # the paper's settings run too, and are far less accurate
    paper = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(100.0), CubicSpline(), "sum"),
        200.0,
        bandwidth=None,
        normalize=False,
    ).fit(tr)
    perr = np.abs(solve(problem, paper, Nominal(), points=GRID).values[0, 0] - truth.value(GRID))
    assert perr[IN_S].mean() > 3 * err.mean()


@pytest.fixture(scope="module")
def fitted_sd05():
    system = tcl(0.5)
    tr = sample_transitions(system, 2000, lower=[19], upper=[22], seed=11)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)
    return system, tr, cme


def test_values_close_to_ground_truth_where_safety_is_uncertain(fitted_sd05):
    """sd 0.5: true safety 0.34–0.62 over S.  At m = 2000 the statistical error of an
    18-step value is a few hundredths (see the slow test's note); 0.06 is ~2.5 of its sd."""
    system, _tr, cme = fitted_sd05
    problem = SafetyProblem(horizon=18, actions=ACTIONS, safe_set=S)
    truth = grid_dp(system, problem, 19.0, 22.0, cells=2000).value(GRID)
    v = solve(problem, cme, points=GRID).values[0, 0]
    assert np.mean(np.abs(v - truth)[IN_S]) < 0.06
    assert np.all(v[~IN_S] == 0.0)


def test_policy_rollouts_agree_with_exact_value_of_that_policy(fitted_sd05):
    system, _tr, cme = fitted_sd05
    problem = SafetyProblem(horizon=10, actions=ACTIONS, safe_set=S)
    res = solve(problem, cme, points=GRID)
    policy = res.policy_fn()
    exact = grid_dp(system, problem, 19.0, 22.0, cells=2000, policy=policy)
    x0 = np.array([[19.5], [20.5], [21.5]])
    mc = monte_carlo(system, problem, policy, x0, rollouts=20000, seed=3, confidence=0.999)
    # the exact value of the same policy must lie in the 99.9 % interval (+ grid error 2e-3)
    ev = exact.value(x0)
    assert np.all((mc.lower - 2e-3 <= ev) & (ev <= mc.upper + 2e-3))
    # and the policy is near-optimal: within 0.02 of the optimum
    opt = grid_dp(system, problem, 19.0, 22.0, cells=2000).value(x0)
    assert np.all(opt - ev < 0.02)


def test_safety_values_in_unit_interval_and_nonincreasing_in_radius(fitted_sd05):
    _, _tr, cme = fitted_sd05
    problem = SafetyProblem(horizon=6, actions=ACTIONS, safe_set=S)
    res = solve(problem, cme, MMDBall((0.0, 0.001, 0.01, 0.1)), points=GRID)
    assert np.all((res.values >= 0) & (res.values <= 1))
    assert np.all((res.sample_values >= 0) & (res.sample_values <= 1))
    assert np.all(np.diff(res.values, axis=0) <= 1e-12)


@settings(max_examples=8, deadline=None)
@given(st.lists(st.floats(0.0, 0.2), min_size=2, max_size=4), st.integers(1, 8))
def test_property_robust_values_monotone_in_radius(fitted_sd05, radii, horizon):
    _, _tr, cme = fitted_sd05
    radii = sorted(radii)
    problem = SafetyProblem(horizon=horizon, actions=ACTIONS, safe_set=S)
    res = solve(problem, cme, MMDBall(tuple(radii)), points=GRID)
    assert np.all((res.values >= 0) & (res.values <= 1))
    assert np.all(np.diff(res.values[:, 0], axis=0) <= 1e-12)


def test_radii_in_one_pass_equal_separate_runs(fitted_sd05):
    _, _tr, cme = fitted_sd05
    problem = SafetyProblem(horizon=5, actions=ACTIONS, safe_set=S)
    both = solve(problem, cme, MMDBall((0.0, 0.02)), points=GRID)
    for i, r in enumerate((0.0, 0.02)):
        one = solve(problem, cme, MMDBall((r,)), points=GRID)
        np.testing.assert_allclose(both.values[i], one.values[0], atol=1e-12)
    np.testing.assert_allclose(
        solve(problem, cme, Nominal(), points=GRID).values[0], both.values[0], atol=1e-12
    )


def test_blockwise_path_equals_cached_path(fitted_sd05):
    _, _tr, cme = fitted_sd05
    problem = SafetyProblem(horizon=4, actions=ACTIONS, safe_set=S)
    cached = solve(problem, cme, MMDBall((0.0, 0.01)), points=GRID)
    blocked = solve(problem, cme, MMDBall((0.0, 0.01)), points=GRID, max_cache_bytes=1)
    np.testing.assert_allclose(blocked.values, cached.values, atol=1e-12)
    np.testing.assert_array_equal(blocked.policy_index, cached.policy_index)


def test_policy_and_value_methods_reproduce_grid_results(fitted_sd05):
    _, _tr, cme = fitted_sd05
    problem = SafetyProblem(horizon=5, actions=ACTIONS, safe_set=S)
    res = solve(problem, cme, MMDBall((0.0, 0.01)), points=GRID)
    for stage in range(5):
        for r in range(2):
            a = res.policy(stage, GRID, radius_index=r)
            np.testing.assert_array_equal(
                a[:, 0], res.problem.action_array[res.policy_index[r, stage], 0]
            )
        np.testing.assert_allclose(res.value(GRID, stage), res.values[:, stage].T, atol=1e-12)
    np.testing.assert_array_equal(res.value(GRID, 5, radius=0.01), IN_S.astype(float))


def test_cost_problem_matches_exact_dp():
    """Quadratic tracking cost around 20.5 °C, 6 transitions, N(0, 0.3²) noise."""
    system = tcl(0.3)
    cost = QuadraticCost((20.5,), ((1.0,),), ((0.1,),))
    problem = CostProblem(horizon=6, actions=ACTIONS, stage_cost=cost, terminal_cost=cost)
    tr = sample_transitions(system, 3000, lower=[17.5], upper=[23.5], seed=5)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)
    x = np.linspace(19.0, 22.0, 13)[:, None]
    res = solve(problem, cme, points=x)
    truth = grid_dp(system, problem, 15.0, 26.0, cells=3000).value(x)
    # Costs are 1-7.  Two error sources: sampling (1500 samples per action over 6 °C) and
    # smoothing bias (a kernel window of sd w adds ~horizon (alpha w)^2 to a quadratic).
    # Measured for this seed: mean relative error 3.5 %, max 9 % (at the edge x = 19).
    rel = np.abs(res.values[0, 0] - truth) / truth
    assert rel.mean() < 0.06 and rel.max() < 0.15
    # the robust (sup) cost is larger
    rob = solve(problem, cme, MMDBall((0.0, 0.05)), points=x)
    assert np.all(rob.values[1, 0] >= rob.values[0, 0])


def test_reach_avoid_matches_exact_dp():
    system = tcl(0.3)
    problem = ReachAvoidProblem(
        horizon=8, actions=ACTIONS, safe_set=S, target=Box((20.0,), (20.6,))
    )
    tr = sample_transitions(system, 3000, lower=[19], upper=[22], seed=6)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)
    res = solve(problem, cme, points=GRID)
    truth = grid_dp(system, problem, 19.0, 22.0, cells=3000).value(GRID)
    assert np.mean(np.abs(res.values[0, 0] - truth)[IN_S]) < 0.04
    inside_t = problem.target.contains(GRID)
    assert np.all(res.values[0, 0][inside_t] == 1.0)


def test_bad_problem_input():
    with pytest.raises(InputError, match="empty box"):
        Box((22.0,), (19.0,))
    with pytest.raises(InputError, match="horizon"):
        SafetyProblem(horizon=0, actions=ACTIONS, safe_set=S)
    with pytest.raises(InputError, match="empty action set"):
        SafetyProblem(horizon=3, actions=[], safe_set=S)
    with pytest.raises(InputError, match="radius"):
        MMDBall((0.0, -0.1))
    with pytest.raises(InputError, match="finite number"):
        MMDBall((np.nan,))


def test_solve_rejects_incompatible_inputs(fitted_sd05):
    _, _tr, cme = fitted_sd05
    with pytest.raises(ShapeError, match="safe_set has dimension 2"):
        solve(SafetyProblem(horizon=2, actions=ACTIONS, safe_set=Box((0, 0), (1, 1))), cme)
    with pytest.raises(ShapeError, match="actions have dimension 2"):
        solve(SafetyProblem(horizon=2, actions=[[0, 0], [1, 1]], safe_set=S), cme)
    with pytest.raises(ShapeError, match="dimension"):
        solve(SafetyProblem(horizon=2, actions=ACTIONS, safe_set=S), cme, points=np.zeros((3, 2)))
    with pytest.raises(NotFittedError):
        solve(SafetyProblem(horizon=2, actions=ACTIONS, safe_set=S), ConditionalMeanEmbedding())
    res = solve(SafetyProblem(horizon=2, actions=ACTIONS, safe_set=S), cme, points=GRID)
    with pytest.raises(InputError, match="stage"):
        res.policy(2, GRID)
    with pytest.raises(InputError, match=r"radius 0\.5 was not solved"):
        res.value(GRID, radius=0.5)


def test_tied_robust_decisions_follow_the_nominal_q_value(fitted_sd05):
    """With a radius so large that every robust bound is 0, every action ties; the tie is
    broken by the nominal Q-value, so the policy is the nominal one, not 'first action'."""
    _, _tr, cme = fitted_sd05
    problem = SafetyProblem(horizon=6, actions=ACTIONS, safe_set=S)
    nominal = solve(problem, cme, Nominal(), points=GRID)
    huge = solve(problem, cme, MMDBall((50.0,)), points=GRID)
    assert np.all(huge.values[0, :-1] == 0.0)
    np.testing.assert_array_equal(huge.policy_index[0], nominal.policy_index[0])
    assert len(np.unique(huge.policy_index[0][:, IN_S])) == 2  # both actions are used
    np.testing.assert_array_equal(huge.policy(0, GRID)[:, 0], nominal.policy(0, GRID)[:, 0])


def test_actions_closer_than_the_certified_gap_tie_and_go_to_the_nominal_best():
    from kdrc.control.backup import _choose

    W = np.array([[[0.5], [0.50005]]])  # (n, M, R): action 1 better by 5e-5
    nominal = np.array([[0.9, 0.1]])  # the nominal value prefers action 0
    assert _choose(W, nominal, maximize=True)[0, 0] == 1
    assert _choose(W, nominal, maximize=True, slack=1e-4)[0, 0] == 0
    assert _choose(W, nominal, maximize=True, slack=1e-6)[0, 0] == 1
