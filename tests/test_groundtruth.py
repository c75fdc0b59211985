"""Tests of the independent ground truth: grid dynamic programming and Monte Carlo.

Every reference value here comes from a closed form, a quadrature
(scipy.integrate.quad) or a published interval, never from kdrc itself.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, special, stats

from kdrc.core.errors import InputError, NotFittedError, ShapeError
from kdrc.core.problems import Box, CostProblem, Predicate, ReachAvoidProblem, SafetyProblem
from kdrc.reference.grid import _transition_matrices
from kdrc.reference.groundtruth import (
    GridDPResult,
    MonteCarloResult,
    grid_dp,
    monte_carlo,
)
from kdrc.reference.montecarlo import _wilson
from kdrc.reference.systems import TCL, AdditiveNoiseSystem

S = Box((-1.0,), (1.0,))


def random_walk(noise, actions=((0.0,),)) -> AdditiveNoiseSystem:
    """x+ = x + a + w (with the single action 0 it is a pure random walk)."""
    return AdditiveNoiseSystem(lambda x, a: x + a, noise, actions=actions)


def stay_prob(x, sd, lo=-1.0, hi=1.0):
    """P(x + w in [lo, hi]) for w ~ N(0, sd^2)."""
    return stats.norm.cdf((hi - x) / sd) - stats.norm.cdf((lo - x) / sd)


def zero_policy(stage, states):
    return np.zeros((states.shape[0], 1))


# ---------------------------------------------------------------------------
# (a) closed forms
# ---------------------------------------------------------------------------


def test_random_walk_horizon_one_matches_normal_cdf():
    # Safety at x is 1_S(x) P(x + w in S).  With the grid equal to S, the cell
    # probabilities from a centre telescope to cdf(1 - x) - cdf(-1 - x): at the
    # centres the grid value is exact up to rounding.  Between centres value()
    # interpolates q(x) = P(x + w in S) linearly: error <= h^2/8 max|q''| with
    # max|q''| <= 2 max|phi'| / sd^2 = 2 * 0.242 / 0.09 ~ 5.4, h = 1e-3, so
    # <= 7e-7; the outer half cells are extrapolated linearly (same order).
    sd = 0.3
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    res = grid_dp(random_walk(stats.norm(0, sd)), prob, -1.0, 1.0, cells=2000)
    assert isinstance(res, GridDPResult)
    assert res.values.shape == (2, 2000) and res.policy_index.shape == (1, 2000)
    np.testing.assert_allclose(res.values[0], stay_prob(res.centres, sd), atol=1e-12)
    x = np.concatenate([np.random.default_rng(1).uniform(-1.3, 1.3, 400), [-1.0, 1.0, -0.9996]])
    exact = np.where(np.abs(x) <= 1.0, stay_prob(x, sd), 0.0)
    err = np.abs(res.value(x) - exact)
    assert err.max() < 1e-5  # the brief asks ~1e-3; the reasoning above gives < 1e-6
    np.testing.assert_array_equal(res.value(x, stage=1), (np.abs(x) <= 1.0).astype(float))


def test_uniform_noise_horizon_one_uses_band_and_matches_closed_form():
    # Compact noise: the transition matrix is stored as a band (sparse).
    # q(x) = P(x + w in S) is piecewise linear with slope 2 and kinks at
    # +-0.75; linear interpolation is exact except in the cells holding a
    # kink, where the error is <= h/4 * |jump of slope| = 2.5e-4 (h = 5e-4).
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    noise = stats.uniform(-0.25, 0.5)
    res = grid_dp(random_walk(noise), prob, -1.0, 1.0, cells=4000)
    x = np.random.default_rng(2).uniform(-1.0, 1.0, 500)
    exact = np.clip((np.minimum(1.0, x + 0.25) - np.maximum(-1.0, x - 0.25)) / 0.5, 0.0, 1.0)
    assert np.abs(res.value(x) - exact).max() < 1e-3


def test_band_equals_dense_matrix():
    # the banded (sparse) matrix holds the same numbers as the dense formula,
    # also for a non-monotone drift and with clamping at the domain's ends
    edges = np.linspace(-1.0, 1.0, 301)
    centres = 0.5 * (edges[1:] + edges[:-1])
    f = 0.5 - 1.2 * centres**2
    for noise in (stats.uniform(-0.25, 0.5), stats.truncnorm(-2, 2, scale=0.1)):
        (P,) = _transition_matrices([f], edges, noise, clamp=False)
        assert not isinstance(P, np.ndarray)
        cdf = noise.cdf(edges[None, :] - f[:, None])
        np.testing.assert_allclose(P.toarray(), np.diff(cdf, axis=1), atol=1e-14)
        (Pc,) = _transition_matrices([f], edges, noise, clamp=True)
        e = edges.copy()
        e[0], e[-1] = -np.inf, np.inf
        cdf = noise.cdf(e[None, :] - f[:, None])
        np.testing.assert_allclose(Pc.toarray(), np.diff(cdf, axis=1), atol=1e-14)
        np.testing.assert_allclose(Pc.sum(axis=1), 1.0, atol=1e-12)
    (D,) = _transition_matrices([f], edges, stats.norm(0, 1.0), clamp=False)
    assert isinstance(D, np.ndarray)  # wide noise: dense

    class CdfOnly:  # no support / ppf: the whole grid is used
        def cdf(self, x):
            return special.ndtr(x / 0.05)

    (U,) = _transition_matrices([f], edges, CdfOnly(), clamp=False)
    assert isinstance(U, np.ndarray)
    np.testing.assert_allclose(U, np.diff(special.ndtr((edges - f[:, None]) / 0.05), axis=1))


def test_two_step_two_actions_matches_quadrature():
    # x+ = 0.9 x + a + w, a in {-0.2, 0, 0.2}, horizon 2:
    # v_0(x) = 1_S(x) max_a int_S phi(y - f(x,a)) max_a' P(f(y,a') + w in S) dy.
    # On the grid the outer integral is a midpoint rule (error O(h^2) ~ 1e-6).
    sd = 0.3
    acts = (-0.2, 0.0, 0.2)
    system = AdditiveNoiseSystem(lambda x, a: 0.9 * x + a, stats.norm(0, sd))
    prob = SafetyProblem(horizon=2, actions=[[a] for a in acts], safe_set=S)
    res = grid_dp(system, prob, -1.0, 1.0, cells=2000)

    def v1(y):  # scalar, fast: quad calls it thousands of times
        return max(
            special.ndtr((1 - 0.9 * y - a) / sd) - special.ndtr((-1 - 0.9 * y - a) / sd)
            for a in acts
        )

    def pdf(y, m):
        return math.exp(-0.5 * ((y - m) / sd) ** 2) / (sd * math.sqrt(2 * math.pi))

    def v0(x):
        return max(
            integrate.quad(
                lambda y, m=0.9 * x + a: pdf(y, m) * v1(y),
                -1.0,
                1.0,
                points=[0.0],
                epsabs=1e-11,
                limit=200,
            )[0]
            for a in acts
        )

    x = np.array([-0.95, -0.6, -0.1, 0.0, 0.3, 0.77, 0.99])
    np.testing.assert_allclose(res.value(x), [v0(xi) for xi in x], atol=1e-4)
    np.testing.assert_allclose(res.value(x, stage=1), [v1(xi) for xi in x], atol=1e-5)
    # the optimal first action pushes towards 0
    np.testing.assert_array_equal(res.policy(0, [[-0.9], [0.9]]), [[0.2], [-0.2]])


@settings(max_examples=25, deadline=None)
@given(sd=st.floats(0.1, 1.0), x=st.floats(-1.0, 1.0))
def test_horizon_one_closed_form_property(sd, x):
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    res = grid_dp(random_walk(stats.norm(0, sd)), prob, -1.0, 1.0, cells=500)
    assert abs(res.value([x])[0] - stay_prob(x, sd)) < 1e-3


def test_reach_avoid_horizon_one_closed_form():
    # v_0 = 1_T + 1_{S\T} P(x + w in T); T = [0.5, 1] lies on cell edges.
    sd = 0.3
    T = Box((0.5,), (1.0,))
    prob = ReachAvoidProblem(horizon=1, actions=[[0.0]], safe_set=S, target=T)
    res = grid_dp(random_walk(stats.norm(0, sd)), prob, -1.0, 1.0, cells=2000)
    x = np.linspace(-1.2, 1.2, 97)
    exact = np.where(
        (x >= 0.5) & (x <= 1.0), 1.0, np.where(np.abs(x) <= 1, stay_prob(x, sd, 0.5, 1.0), 0.0)
    )
    assert np.abs(res.value(x) - exact).max() < 1e-5


def test_monte_carlo_matches_closed_form():
    sd = 0.3
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    x0 = np.array([[-1.5], [-0.9], [0.0], [0.5], [0.95]])
    mc = monte_carlo(
        random_walk(stats.norm(0, sd)),
        prob,
        zero_policy,
        x0,
        rollouts=20000,
        seed=3,
        confidence=0.999,
    )
    assert isinstance(mc, MonteCarloResult)
    exact = np.where(np.abs(x0[:, 0]) <= 1, stay_prob(x0[:, 0], sd), 0.0)
    assert mc.covers(exact).all()
    assert mc.estimate[0] == 0.0 and mc.lower[0] == 0.0
    assert np.all(mc.upper - mc.lower < 0.025)


# ---------------------------------------------------------------------------
# (b) grid DP against Monte Carlo on the TCL
# ---------------------------------------------------------------------------

TCL_S = Box((19.0,), (22.0,))
TCL_PROB = SafetyProblem(horizon=18, actions=[[0.0], [1.0]], safe_set=TCL_S)
TCL_X = np.array([18.9, 19.05, 19.4, 20.0, 20.5, 21.0, 21.5, 21.9, 22.1])


@pytest.fixture(scope="module")
def tcl_normal():
    system = TCL(noise=stats.norm(0, 0.5))
    return system, grid_dp(system, TCL_PROB, 19.0, 22.0, cells=2000)


def test_tcl_grid_dp_agrees_with_monte_carlo(tcl_normal):
    # The MC runs the grid policy (nearest cell) on the true continuous system;
    # the grid value is that of the cell-centre chain: they differ by the
    # discretisation error only (refinement moves values by ~2e-4, see (c)).
    system, res = tcl_normal
    dp = res.value(TCL_X)
    assert 0.3 < dp[4] < 0.9  # a non-trivial probability
    mc = monte_carlo(
        system, TCL_PROB, res.policy, TCL_X[:, None], rollouts=100_000, seed=11, confidence=0.999
    )
    assert mc.covers(dp, slack=2e-3).all(), (dp, mc.estimate, mc.lower, mc.upper)
    assert np.all(mc.upper - mc.lower < 0.011)


def test_tcl_authors_noise_agrees_with_monte_carlo():
    # The paper's truncated-normal noise (banded transition matrix).  NOTES.md:
    # the true optimal safety is about 1 in the interior of S.
    system = TCL()
    res = grid_dp(system, TCL_PROB, 19.0, 22.0, cells=1500)
    dp = res.value(TCL_X)
    assert np.all(dp[2:6] > 0.999)
    mc = monte_carlo(
        system, TCL_PROB, res.policy, TCL_X[:, None], rollouts=20_000, seed=5, confidence=0.999
    )
    assert mc.covers(dp, slack=3e-3).all(), (dp, mc.estimate, mc.lower, mc.upper)


def test_tcl_reach_avoid_agrees_with_monte_carlo():
    system = TCL(noise=stats.norm(0, 0.3))
    prob = ReachAvoidProblem(
        horizon=10, actions=[[0.0], [1.0]], safe_set=TCL_S, target=Box((20.25,), (20.75,))
    )
    res = grid_dp(system, prob, 19.0, 22.0, cells=1200)
    x = np.array([19.1, 19.6, 20.5, 21.3, 21.9])
    dp = res.value(x)
    assert dp[2] == 1.0 and 0.2 < dp[0] < 1.0
    mc = monte_carlo(
        system, prob, res.policy, x[:, None], rollouts=40_000, seed=2, confidence=0.999
    )
    assert mc.covers(dp, slack=3e-3).all(), (dp, mc.estimate, mc.lower, mc.upper)


# ---------------------------------------------------------------------------
# (c) convergence under refinement
# ---------------------------------------------------------------------------


def test_refining_the_grid_changes_values_little(tcl_normal):
    system, coarse = tcl_normal
    fine = grid_dp(system, TCL_PROB, 19.0, 22.0, cells=4000)
    x = np.linspace(18.8, 22.2, 200)
    for k in (0, 9, 17):
        assert np.abs(fine.value(x, k) - coarse.value(x, k)).max() < 1e-3


# ---------------------------------------------------------------------------
# (d) policy evaluation
# ---------------------------------------------------------------------------


def test_policy_evaluation_reproduces_optimum_and_bounds_worse(tcl_normal):
    system, res = tcl_normal
    again = grid_dp(system, TCL_PROB, 19.0, 22.0, cells=2000, policy=res.policy)
    assert again.evaluated and not res.evaluated
    np.testing.assert_allclose(again.values, res.values, atol=1e-12)
    np.testing.assert_array_equal(again.policy_index, res.policy_index)
    worse = grid_dp(system, TCL_PROB, 19.0, 22.0, cells=2000, policy=zero_policy)
    assert np.all(worse.values <= res.values + 1e-12)
    assert np.max(res.values[0] - worse.values[0]) > 0.1
    x = np.linspace(18.9, 22.1, 111)
    assert np.all(worse.value(x) <= res.value(x) + 1e-12)
    np.testing.assert_array_equal(worse.policy(3, x), np.zeros((x.size, 1)))


def test_policy_outside_action_set_is_rejected(tcl_normal):
    system, _ = tcl_normal
    with pytest.raises(InputError, match="not in the problem's action set"):
        grid_dp(
            system,
            TCL_PROB,
            19.0,
            22.0,
            cells=100,
            policy=lambda k, X: np.full((X.shape[0], 1), 0.5),
        )


# ---------------------------------------------------------------------------
# (e) ranges and monotonicity
# ---------------------------------------------------------------------------


def test_values_are_probabilities_and_fall_with_horizon(tcl_normal):
    _, res = tcl_normal
    assert res.values.min() >= 0.0 and res.values.max() <= 1.0
    # values[k] is the safety over N - k remaining transitions
    assert np.all(np.diff(res.values, axis=0) >= -1e-12)
    np.testing.assert_array_equal(res.values[-1], 1.0)  # grid = S: every centre safe
    system = TCL(noise=stats.norm(0, 0.5))
    v = [
        grid_dp(
            system,
            SafetyProblem(horizon=n, actions=[[0.0], [1.0]], safe_set=TCL_S),
            19.0,
            22.0,
            cells=600,
        ).values[0]
        for n in (1, 2, 5, 6)
    ]
    for a, b in itertools.pairwise(v):
        assert np.all(b <= a + 1e-12)
    x = np.linspace(18, 23, 60)
    assert np.all((res.value(x) >= 0) & (res.value(x) <= 1))


def test_grid_wider_than_safe_set():
    # cells outside S carry 0 and the jump at the boundary stays exact in value()
    sd = 0.3
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    res = grid_dp(random_walk(stats.norm(0, sd)), prob, -2.0, 2.0, cells=4000)
    assert np.all(res.values[0][np.abs(res.centres) > 1] == 0.0)
    x = np.array([-1.0, -0.9999, 0.3, 0.9999, 1.0, 1.0001])
    exact = np.where(np.abs(x) <= 1, stay_prob(x, sd), 0.0)
    assert np.abs(res.value(x) - exact).max() < 1e-5


# ---------------------------------------------------------------------------
# (f) cost problems
# ---------------------------------------------------------------------------


def quad_cost(r: float):
    return lambda X, A: X[:, 0] ** 2 + r * A[:, 0] ** 2


def test_cost_random_walk_closed_form():
    # One action, x+ = x + w, c = g = x^2:  E sum_{k=0}^{N} x_k^2
    # = (N + 1) x0^2 + sd^2 N (N + 1) / 2.  The clamped domain [-8, 8] is more
    # than 6 sd sqrt(N) from the start states; the cell-centre (midpoint)
    # error is ~ h^2 N^2 / 24 ~ 7e-5.
    sd, N = 0.5, 5
    prob = CostProblem(
        horizon=N, actions=[[0.0]], stage_cost=quad_cost(0.0), terminal_cost=lambda X: X[:, 0] ** 2
    )
    res = grid_dp(random_walk(stats.norm(0, sd)), prob, -8.0, 8.0, cells=2000)
    x = np.linspace(-1.0, 1.0, 41)
    exact = (N + 1) * x**2 + sd**2 * N * (N + 1) / 2
    np.testing.assert_allclose(res.value(x), exact, atol=1e-3)


def test_cost_horizon_one_minimum_closed_form():
    # v_0(x) = min_a [x^2 + r a^2 + E (x + a + w)^2] = x^2 + sd^2 + min_a [r a^2 + (x + a)^2]
    sd, r = 0.5, 0.5
    acts = np.array([-1.0, 0.0, 1.0])
    prob = CostProblem(
        horizon=1,
        actions=acts[:, None],
        stage_cost=quad_cost(r),
        terminal_cost=lambda X: X[:, 0] ** 2,
    )
    res = grid_dp(
        random_walk(stats.norm(0, sd), tuple((a,) for a in acts)), prob, -8.0, 8.0, cells=2000
    )
    x = np.linspace(-2.0, 2.0, 81)
    q = r * acts[None, :] ** 2 + (x[:, None] + acts[None, :]) ** 2
    np.testing.assert_allclose(res.value(x), x**2 + sd**2 + q.min(axis=1), atol=1e-3)
    far = np.array([[-1.9], [1.9]])
    np.testing.assert_array_equal(res.policy(0, far), [[1.0], [-1.0]])


def test_cost_linear_quadratic_agrees_with_monte_carlo():
    sd, r, N = 0.5, 0.5, 6
    acts = ((-1.0,), (0.0,), (1.0,))
    system = random_walk(stats.norm(0, sd), acts)
    prob = CostProblem(
        horizon=N, actions=acts, stage_cost=quad_cost(r), terminal_cost=lambda X: X[:, 0] ** 2
    )
    res = grid_dp(system, prob, -10.0, 10.0, cells=2000)
    x0 = np.array([[-3.0], [-0.4], [0.0], [1.2], [2.5]])
    dp = res.value(x0)
    mc = monte_carlo(system, prob, res.policy, x0, rollouts=40_000, seed=9, confidence=0.999)
    assert mc.covers(dp, slack=1e-2).all(), (dp, mc.estimate, mc.lower, mc.upper)
    assert np.all(mc.upper - mc.lower < 0.1 * np.abs(dp))
    lazy = grid_dp(system, prob, -10.0, 10.0, cells=2000, policy=zero_policy)
    assert np.all(res.values <= lazy.values + 1e-9)
    # a = 0 always: the closed form of the random walk again
    np.testing.assert_allclose(
        lazy.value(x0), (N + 1) * x0[:, 0] ** 2 + sd**2 * N * (N + 1) / 2, atol=2e-3
    )


# ---------------------------------------------------------------------------
# Monte Carlo details
# ---------------------------------------------------------------------------


def test_wilson_matches_published_values():
    z = stats.norm.ppf(0.975)
    # Newcombe (1998), Stat. Med. 17:857, Table II: 81/263 -> 0.2553-0.3662, 0/20 -> 0-0.1611
    lo, hi = _wilson(np.array([81, 0]), 263, z)
    np.testing.assert_allclose([lo[0], hi[0]], [0.2553, 0.3662], atol=6e-5)
    lo, hi = _wilson(np.array([0, 20]), 20, z)
    assert lo[0] == 0.0 and abs(hi[0] - 0.1611) < 6e-5
    assert hi[1] == 1.0 and abs(lo[1] - (1 - 0.1611)) < 6e-5


def test_monte_carlo_is_seeded_and_chunking_is_consistent():
    system = TCL(noise=stats.norm(0, 0.5))
    x0 = [[19.5], [20.5], [21.5]]
    a = monte_carlo(system, TCL_PROB, zero_policy, x0, rollouts=3000, seed=4)
    b = monte_carlo(system, TCL_PROB, zero_policy, x0, rollouts=3000, seed=4)
    c = monte_carlo(system, TCL_PROB, zero_policy, x0, rollouts=3000, seed=5)
    np.testing.assert_array_equal(a.estimate, b.estimate)
    assert not np.array_equal(a.estimate, c.estimate)
    assert a.rollouts == 3000 and a.seed == 4 and a.confidence == 0.95
    d = monte_carlo(system, TCL_PROB, zero_policy, x0, rollouts=3000, seed=4, batch=1000)
    assert np.all(np.abs(d.estimate - a.estimate) < 5 * np.maximum(a.std_error, 1e-3))


def test_monte_carlo_cost_interval():
    # deterministic system: zero-width interval at the exact cost
    class NoNoise:
        def rvs(self, size, random_state=None):
            return np.zeros(size)

    system = AdditiveNoiseSystem(lambda x, a: x + a, NoNoise(), actions=((1.0,),))
    prob = CostProblem(horizon=3, actions=[[1.0]], stage_cost=quad_cost(1.0))
    mc = monte_carlo(system, prob, lambda k, X: np.ones((X.shape[0], 1)), [[0.0]], rollouts=10)
    np.testing.assert_allclose(mc.estimate, [(0 + 1) + (1 + 1) + (4 + 1)])
    np.testing.assert_allclose(mc.upper - mc.lower, 0.0, atol=1e-12)


# ---------------------------------------------------------------------------
# (g) bad input
# ---------------------------------------------------------------------------


def test_two_dimensional_system_is_rejected():
    system = AdditiveNoiseSystem(lambda x, a: x, stats.norm(0, 1), state_dim=2)
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=Box((-1.0, -1.0), (1.0, 1.0)))
    with pytest.raises(InputError, match=r"1-D systems only.*state_dim=2"):
        grid_dp(system, prob, -1.0, 1.0, cells=100)


def test_grid_not_covering_safe_set_is_rejected():
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    system = random_walk(stats.norm(0, 0.3))
    with pytest.raises(InputError, match=r"does not cover the safe set \[-1.0, 1.0\]"):
        grid_dp(system, prob, -0.5, 1.0, cells=100)
    pred = SafetyProblem(
        horizon=1, actions=[[0.0]], safe_set=Predicate(lambda X: np.abs(X[:, 0]) < 3, dim=1)
    )
    with pytest.raises(InputError, match="outside the grid"):
        grid_dp(system, pred, -2.0, 2.0, cells=100)
    ra = ReachAvoidProblem(horizon=1, actions=[[0.0]], safe_set=S, target=Box((0.5,), (1.5,)))
    with pytest.raises(InputError, match="does not cover the target"):
        grid_dp(system, ra, -1.0, 1.0, cells=100)


@pytest.mark.parametrize(
    ("lower", "upper", "cells", "match"),
    [
        (1.0, -1.0, 100, "lower < upper"),
        (-1.0, np.inf, 100, "lower < upper"),
        (-1.0, 1.0, 1, "cells"),
        (-1.0, 1.0, 10.5, "cells"),
    ],
)
def test_bad_grid_is_rejected(lower, upper, cells, match):
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    with pytest.raises(InputError, match=match):
        grid_dp(random_walk(stats.norm(0, 0.3)), prob, lower, upper, cells=cells)


def test_bad_monte_carlo_input_is_rejected():
    system = random_walk(stats.norm(0, 0.3))
    prob = SafetyProblem(horizon=1, actions=[[0.0]], safe_set=S)
    with pytest.raises(InputError, match="confidence"):
        monte_carlo(system, prob, zero_policy, [[0.0]], confidence=1.0)
    with pytest.raises(InputError, match="rollouts"):
        monte_carlo(system, prob, zero_policy, [[0.0]], rollouts=0)
    with pytest.raises(ShapeError):
        monte_carlo(system, prob, zero_policy, [[0.0, 1.0]])
    with pytest.raises(ShapeError, match="policy returned"):
        monte_carlo(system, prob, lambda k, X: np.zeros((1, 1)), [[0.0], [0.5]])
    with pytest.raises(InputError, match="step"):
        monte_carlo(object(), prob, zero_policy, [[0.0]])
    with pytest.raises(InputError, match="SafetyProblem"):
        monte_carlo(system, "safety", zero_policy, [[0.0]])
    with pytest.raises(InputError, match="stage must be"):
        grid_dp(system, prob, -1.0, 1.0, cells=50).policy(1, [[0.0]])


# -- the embedding's own error ----------------------------------------------


def _hermite_reference(cme, system, x, a, nodes: int):
    """‖ψ̂ − ψ‖² by Gauss–Hermite quadrature of both expectations (no closed form):
    E f(X⁺) over the true normal law of X⁺, on a tensor rule in the state dimensions."""
    from kdrc.reference._axes import _marginals

    t, w = np.polynomial.hermite.hermgauss(nodes)
    d = cme.transitions_.state_dim
    marg = _marginals(system, d)
    mu = system.mean_next(x[None, :], a[None, :])[0] + np.array([m.mean() for m in marg])
    sd = np.array([m.std() for m in marg])
    pts = np.array(list(itertools.product(t, repeat=d)))
    Y = mu + math.sqrt(2.0) * sd * pts  # (nodes^d, d)
    W = np.prod(np.array(list(itertools.product(w, repeat=d))), axis=1) / math.pi ** (d / 2)
    k = cme.output_kernel_
    Xn = cme.transitions_.next_states
    b = cme.weights(x[None, :], a[None, :])[0, 0]
    quad = b @ k.matrix(Xn, Xn) @ b
    cross = W @ (k.matrix(Y, Xn) @ b)
    const = W @ k.matrix(Y, Y) @ W
    return quad - 2.0 * cross + const


@pytest.mark.parametrize("dim", [1, 2])
def test_embedding_error_matches_gauss_hermite_quadrature(dim):
    from kdrc import ConditionalMeanEmbedding, Delta, Gaussian, StateActionKernel
    from kdrc.reference.groundtruth import embedding_error
    from kdrc.reference.systems import DoubleIntegrator, sample_transitions

    if dim == 1:
        system = TCL(noise=stats.norm(0.1, 0.4))  # a noise mean is part of the law
        tr = sample_transitions(system, 200, lower=[19], upper=[22], seed=1)
        X = np.array([[19.4], [20.6], [21.9]])
        gamma, nodes = 20.0, 80
    else:
        system = DoubleIntegrator(noise_sd=(0.15, 0.2))
        tr = sample_transitions(system, 200, lower=[-1, -1], upper=[1, 1], seed=1)
        X = np.array([[0.0, 0.0], [0.5, -0.3]])
        gamma, nodes = (4.0, 2.0), 40
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(gamma), Delta()), bandwidth=None).fit(
        tr
    )
    A = np.asarray(system.actions, dtype=float)
    err = embedding_error(cme, system, X, A, block=37)  # blocks that do not divide m
    assert err.shape == (X.shape[0], A.shape[0]) and np.all(err > 0)
    for i, j in itertools.product(range(X.shape[0]), range(A.shape[0])):
        ref = _hermite_reference(cme, system, X[i], A[j], nodes)
        # the rule integrates these entire functions to round-off; err² is O(0.1)
        assert err[i, j] ** 2 == pytest.approx(ref, abs=1e-9)


def test_embedding_error_bad_input(tcl_data):
    from kdrc import ConditionalMeanEmbedding, Delta, Gaussian, Laplacian, StateActionKernel
    from kdrc.reference.groundtruth import embedding_error

    system = TCL(noise=stats.norm(0.0, 0.4))  # the law of tcl_data
    tr = tcl_data(60, seed=0)
    X, A = np.array([[20.0]]), np.array([[0.0], [1.0]])
    with pytest.raises(NotFittedError):
        embedding_error(ConditionalMeanEmbedding(), system, X, A)
    lap = ConditionalMeanEmbedding(StateActionKernel(Laplacian(1.0), Delta())).fit(tr)
    with pytest.raises(InputError, match="Gaussian output kernel, got Laplacian"):
        embedding_error(lap, system, X, A)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(10.0), Delta())).fit(tr)
    with pytest.raises(InputError, match="normal noise; coordinate 0"):
        embedding_error(cme, TCL(), X, A)  # the authors' truncated normal
    with pytest.raises(ShapeError):
        embedding_error(cme, system, np.zeros((2, 3)), A)
