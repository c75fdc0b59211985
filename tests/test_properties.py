"""Invariants on small random data (hypothesis): MMD is a metric on embeddings, safety
values are probabilities, and the MMD-ball backup is monotone in the radius.

Monotonicity in ε is asserted where it is a theorem: the relaxed MMD ball's worst case
``⟨v, ψ̂⟩ − ε‖v‖`` falls with ε for a fixed v, so every stage that backs up the same v
for all radii (the last decision stage, from the terminal indicator or terminal cost)
is monotone.  Earlier stages back up different v per radius, and the relaxation is
not a monotone operator (its RKHS ball holds signed measures, and the CME weights are
signed), so ε-monotonicity of the full DP is not guaranteed and is not asserted.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kdrc import (
    Box,
    CostProblem,
    Delta,
    Gaussian,
    MMDBall,
    Nominal,
    QuadraticCost,
    ReachAvoidProblem,
    SafetyProblem,
    mmd,
    solve,
)

SAFE = Box((19.0,), (22.0,))
TARGET = Box((20.25,), (20.75,))
ACTIONS = [[0.0], [1.0]]
POINTS = np.linspace(18.5, 22.5, 9)[:, None]

samples = st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=1, max_size=12)
data = st.fixed_dictionaries(
    {"m": st.integers(20, 80), "seed": st.integers(0, 2**16), "sd": st.floats(0.1, 0.8)}
)
radii = st.lists(st.floats(0.0, 0.5), min_size=2, max_size=4, unique=True).map(
    lambda r: tuple(sorted(r))
)


# ------------------------------------------------------------------------- MMD


@settings(max_examples=40, deadline=None)
@given(samples, samples, samples, st.floats(0.1, 10.0))
def test_mmd_is_a_metric_on_empirical_embeddings(x, y, z, gamma):
    """>= 0, 0 on identical samples, symmetric, triangle inequality; slack 1e-7: each
    value is sqrt of a sum of O(1) kernel means, rounding ~1e-16 under the root."""
    k = Gaussian(gamma)
    X, Y, Z = (np.asarray(s)[:, None] for s in (x, y, z))
    dxy, dyz, dxz = mmd(k, X, Y), mmd(k, Y, Z), mmd(k, X, Z)
    assert min(dxy, dyz, dxz) >= 0.0
    assert mmd(k, X, X) == 0.0
    assert mmd(k, Y, X) == pytest.approx(dxy, abs=1e-7)
    assert dxz <= dxy + dyz + 1e-7


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.integers(0, 4), min_size=1, max_size=15),
    st.lists(st.integers(0, 4), min_size=1, max_size=15),
)
def test_mmd_with_the_delta_kernel_is_the_distance_of_the_histograms(x, y):
    """Closed form: with k = 1{a == b} the embedding of a sample is its frequency vector,
    so MMD = ‖p̂ − q̂‖₂; rel 1e-12 / abs 1e-12 (means of 0/1 entries, one sqrt)."""
    p = np.bincount(x, minlength=5) / len(x)
    q = np.bincount(y, minlength=5) / len(y)
    got = mmd(Delta(), np.asarray(x, float)[:, None], np.asarray(y, float)[:, None])
    assert got == pytest.approx(np.linalg.norm(p - q), rel=1e-12, abs=1e-12)


# ------------------------------------------------------------- values of the DP


def _last_decision_stage_is_monotone(values, decreasing):
    """values (R, N + 1, G), radii ascending: stage N − 1 moves one way in ε."""
    step = np.diff(values[:, -2], axis=0)
    return np.all(step <= 1e-12) if decreasing else np.all(step >= -1e-12)


@settings(max_examples=12, deadline=None)
@given(data, radii, st.integers(1, 4))
def test_safety_values_are_probabilities_and_fall_with_the_radius(tcl_cme, d, eps, horizon):
    cme = tcl_cme(**d)
    prob = SafetyProblem(horizon=horizon, actions=ACTIONS, safe_set=SAFE)
    res = solve(prob, cme, MMDBall(eps), points=POINTS)
    for v in (res.values, res.sample_values):
        assert np.all((v >= 0.0) & (v <= 1.0))
    # outside the safe set the value is 0 at every stage; at stage N it is 1_S
    outside = ~SAFE.contains(POINTS)
    assert np.all(res.values[:, :, outside] == 0.0)
    assert np.array_equal(res.values[:, -1], np.broadcast_to(~outside, res.values[:, -1].shape))
    # 1e-12: the radii multiply one shared norm; rounding of one subtraction
    assert _last_decision_stage_is_monotone(res.values, decreasing=True)
    if horizon == 1:  # the whole DP is one backup of 1_S
        assert np.all(np.diff(res.sample_values, axis=2) <= 1e-12)


@settings(max_examples=8, deadline=None)
@given(data, st.integers(1, 3))
def test_radius_zero_is_the_nominal_dp(tcl_cme, d, horizon):
    """ε = 0 of the MMD ball and the Nominal set are two code paths for one DP; 1e-12:
    the same expectations, the ball adding 0 · ‖v‖."""
    cme = tcl_cme(**d)
    prob = SafetyProblem(horizon=horizon, actions=ACTIONS, safe_set=SAFE)
    ball = solve(prob, cme, MMDBall((0.0,)), points=POINTS)
    nom = solve(prob, cme, Nominal(), points=POINTS)
    np.testing.assert_allclose(ball.values, nom.values, rtol=0, atol=1e-12)


@settings(max_examples=8, deadline=None)
@given(data, radii, st.integers(1, 3))
def test_reach_avoid_values_are_probabilities_one_on_the_target(tcl_cme, d, eps, horizon):
    cme = tcl_cme(**d)
    prob = ReachAvoidProblem(horizon=horizon, actions=ACTIONS, safe_set=SAFE, target=TARGET)
    res = solve(prob, cme, MMDBall(eps), points=POINTS)
    assert np.all((res.values >= 0.0) & (res.values <= 1.0))
    on_target = TARGET.contains(POINTS)
    assert on_target.any() and np.all(res.values[:, :, on_target] == 1.0)
    assert _last_decision_stage_is_monotone(res.values, decreasing=True)


@settings(max_examples=8, deadline=None)
@given(data, radii, st.integers(1, 3))
def test_cost_values_rise_with_the_radius_at_the_last_stage(tcl_cme, d, eps, horizon):
    """Costs: the worst case is a sup, ⟨v, ψ̂⟩ + ε‖v‖, so the last stage rises with ε."""
    cme = tcl_cme(**d)
    cost = QuadraticCost((20.5,), 1.0, [[0.1]])
    prob = CostProblem(horizon=horizon, actions=ACTIONS, stage_cost=cost, terminal_cost=cost)
    res = solve(prob, cme, MMDBall(eps), points=POINTS)
    assert np.all(np.isfinite(res.values))
    assert _last_decision_stage_is_monotone(res.values, decreasing=False)
