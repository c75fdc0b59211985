import numpy as np
import pytest

from kdrc import (
    Box,
    MMDBall,
    SafetyProblem,
    solve,
)
from kdrc.ambiguity.calibration import bootstrap_radius
from kdrc.core.errors import InputError

ACTIONS = [[0.0], [1.0]]


@pytest.fixture(scope="module")
def cme(tcl_cme):
    return tcl_cme(600, seed=0)


def test_bootstrap_distance_is_the_rkhs_distance_of_the_embeddings(cme):
    """Check the Gram algebra against an explicit computation for one replicate."""
    cal = bootstrap_radius(cme, ACTIONS, replicates=2, seed=3, queries=[[20.0]], rank_tol=0.0)
    tr = cme.transitions_
    rng = np.random.default_rng(3)
    idx = rng.integers(0, tr.m, size=tr.m)
    from dataclasses import replace

    boot = replace(
        cme,
        kernel=cme.kernel_,
        regularization=cme.lambda_eff_,
        convention="unscaled",
        bandwidth=None,
    ).fit(tr.subset(idx))
    L = cme.output_kernel_.matrix(tr.next_states, tr.next_states)
    for j in range(2):
        b0 = cme.weights([[20.0]], [ACTIONS[j]])[0, 0]
        w = np.bincount(idx, weights=boot.weights([[20.0]], [ACTIONS[j]])[0, 0], minlength=tr.m)
        d = w - b0
        assert cal.distances[0, j] == pytest.approx(np.sqrt(d @ L @ d), rel=1e-6)


def test_radius_is_a_quantile_and_grows_with_confidence(cme):
    lo = bootstrap_radius(cme, ACTIONS, confidence=0.5, replicates=20, seed=1)
    hi = bootstrap_radius(cme, ACTIONS, confidence=0.95, replicates=20, seed=1)
    assert 0 < lo.radius <= hi.radius
    assert hi.radius == pytest.approx(np.quantile(hi.distances.max(axis=1), 0.95))
    assert np.all(hi.per_query <= hi.radius + 1e-12)
    again = bootstrap_radius(cme, ACTIONS, confidence=0.95, replicates=20, seed=1)
    assert again.radius == hi.radius  # seeded


def test_auto_radius_is_recorded_in_the_result(cme):
    problem = SafetyProblem(horizon=3, actions=ACTIONS, safe_set=Box((19.0,), (22.0,)))
    res = solve(problem, cme, MMDBall("auto", replicates=10), points=[[20.0]])
    cal = res.calibration
    assert res.radii == (cal.radius,) and cal.radius > 0 and cal.confidence == 0.95


@pytest.mark.parametrize("conf", [0.0, 1.0, 1.5, -0.1, float("nan")])
def test_confidence_outside_unit_interval_is_rejected(conf):
    with pytest.raises(InputError, match=r"confidence \(1 − δ\) must lie strictly between 0 and 1"):
        MMDBall("auto", confidence=conf)


def test_bad_radius_specs():
    with pytest.raises(InputError, match="'auto'"):
        MMDBall("calibrated")
    with pytest.raises(InputError, match="replicates"):
        MMDBall("auto", replicates=1)
