"""The support warning of kdrc.solve (Kish effective sample size of the weights at the
output points) and the length scales recorded in a result's metadata."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import stats

import kdrc
from kdrc.control.dp import MIN_EFFECTIVE_SAMPLES
from kdrc.core.errors import KdrcSupportWarning

SYSTEM = kdrc.TCL(noise=stats.norm(0.0, 0.4))
ACTIONS = [[0.0], [1.0]]


@pytest.fixture(scope="module")
def cme():
    data = kdrc.sample_transitions(SYSTEM, 1500, lower=[19], upper=[22], seed=3)
    return kdrc.ConditionalMeanEmbedding().fit(data, actions=ACTIONS)


def _kish(B):
    return B.sum(-1) ** 2 / (B**2).sum(-1)


def test_effective_sample_size_is_kish_of_the_weights(cme):
    """The block-wise computation (delta action kernel: one block per action) against the
    Kish formula on the full weight matrix; and equal weights give m."""
    P = np.linspace(18.0, 23.0, 11)[:, None]
    ess = cme.effective_sample_size(P, ACTIONS, block=4)
    np.testing.assert_allclose(ess, _kish(cme.weights(P, ACTIONS)), rtol=1e-9)
    # a smooth action kernel (no blocks) goes through the general path
    sa = kdrc.StateActionKernel(kdrc.Gaussian(10.0), kdrc.Gaussian(1.0))
    other = kdrc.ConditionalMeanEmbedding(sa, bandwidth=None).fit(cme.transitions_)
    np.testing.assert_allclose(
        other.effective_sample_size(P, ACTIONS), _kish(other.weights(P, ACTIONS)), rtol=1e-9
    )
    assert _kish(np.ones((1, 7))) == pytest.approx(7.0)


def test_no_warning_inside_the_data(cme):
    problem = kdrc.SafetyProblem(horizon=3, actions=ACTIONS, safe_set=kdrc.Box((19.0,), (22.0,)))
    with warnings.catch_warnings():
        warnings.simplefilter("error", KdrcSupportWarning)
        # the paper's grid: the points outside S (and outside the data) are not checked
        res = kdrc.solve(problem, cme, points=np.linspace(18.0, 23.0, 35)[:, None])
    s = res.metadata["state_support"]
    assert s["checked_points"] == 21 and s["below_threshold"] == 0
    assert s["min_effective_samples"] > 4 * MIN_EFFECTIVE_SAMPLES


def test_warning_far_outside_the_data(cme):
    """A safe set far wider than the data box: the points 2 °C and more outside the data
    are flagged, once per solve, with their count and the worst points."""
    problem = kdrc.SafetyProblem(horizon=3, actions=ACTIONS, safe_set=kdrc.Box((10.0,), (30.0,)))
    pts = np.array([[15.0], [17.0], [20.0], [21.0], [24.0], [26.0]])
    with pytest.warns(KdrcSupportWarning) as rec:
        res = kdrc.solve(problem, cme, points=pts)
    assert len([w for w in rec if w.category is KdrcSupportWarning]) == 1
    msg = str(rec[0].message)
    assert msg.startswith("4 of 6 output points") and "[15.]" in msg
    assert "[20.]" not in msg and "[21.]" not in msg
    assert res.metadata["state_support"]["below_threshold"] == 4


def test_length_scales_in_metadata_survive_save_load(cme, tmp_path):
    problem = kdrc.SafetyProblem(horizon=2, actions=ACTIONS, safe_set=kdrc.Box((19.0,), (22.0,)))
    res = kdrc.solve(problem, cme, points=np.linspace(19.0, 22.0, 5)[:, None])
    ls = res.metadata["length_scales"]
    assert ls["state"]["length_scale"] == [pytest.approx(1 / np.sqrt(2 * cme.kernel_.state.gamma))]
    assert ls["output"]["length_scale"] == [
        pytest.approx(1 / np.sqrt(2 * cme.output_kernel_.gamma))
    ]
    # the bandwidth selection changed the kernel inside k_Y, not the output kernel
    assert ls["state"]["length_scale"] != ls["output"]["length_scale"]
    assert ls["action"] == {"kernel": "delta", "length_scale": None}
    assert ls["regularization"] == pytest.approx(cme.regularization_)
    kdrc.save_result(res, tmp_path / "r")
    assert kdrc.load_result(tmp_path / "r").metadata["length_scales"] == ls


def test_length_scales_per_dimension():
    di = kdrc.DoubleIntegrator()
    data = kdrc.sample_transitions(di, 300, lower=[-1, -1], upper=[1, 1], seed=0)
    k = kdrc.StateActionKernel(kdrc.Gaussian((2.0, 8.0)), kdrc.Delta())
    cme = kdrc.ConditionalMeanEmbedding(k, bandwidth=None).fit(data)
    ls = cme.length_scales()["state"]["length_scale"]
    np.testing.assert_allclose(ls, [0.5, 0.25])
