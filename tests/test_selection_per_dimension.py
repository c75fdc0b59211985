"""The per-dimension length-scale selection (coordinate descent on the closed-form LOO
error, kdrc.embedding.selection.select_per_dimension)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import kdrc
from kdrc.core.errors import InputError
from kdrc.core.transitions import Transitions
from kdrc.embedding.selection import (
    DIMENSION_LENGTH_FACTORS,
    bandwidth_candidates,
    select_per_dimension,
    select_regularization,
    with_length_scales,
)
from kdrc.kernels.base import Delta, Gaussian, Matern52, StateActionKernel


def _tcl(m: int = 800, seed: int = 2) -> Transitions:
    return kdrc.sample_transitions(
        kdrc.TCL(noise=stats.norm(0.0, 0.4)), m, lower=[19], upper=[22], seed=seed
    )


def _anisotropic(m: int = 600, seed: int = 0) -> Transitions:
    """Next state depends on x1 only, sharply (a step), and not at all on x2."""
    r = np.random.default_rng(seed)
    X = r.uniform(-1.0, 1.0, (m, 2))
    A = np.zeros((m, 1))
    step = np.tanh(X[:, :1] / 0.05)
    Xn = np.hstack([step + 0.05 * r.standard_normal((m, 1)), 0.05 * r.standard_normal((m, 1))])
    return Transitions(X, A, Xn)


def test_one_dimension_reduces_to_the_shared_selection_exactly():
    """In 1-D "per-dimension" fits the very kernel, λ and weights of "shared"."""
    tr = _tcl()
    shared = kdrc.ConditionalMeanEmbedding(bandwidth="shared").fit(tr, actions=[[0.0], [1.0]])
    per = kdrc.ConditionalMeanEmbedding(bandwidth="per-dimension").fit(tr, actions=[[0.0], [1.0]])
    assert per.kernel_ == shared.kernel_
    assert per.regularization_ == shared.regularization_
    P = np.linspace(19.0, 22.0, 7)[:, None]
    np.testing.assert_array_equal(per.weights(P, [[0.0], [1.0]]), shared.weights(P, [[0.0], [1.0]]))
    # the selection function itself returns its start, with the factor recorded
    k = StateActionKernel(Gaussian(100.0), Delta())
    start = select_regularization(tr, k, candidates=bandwidth_candidates(k.state, tr.states))
    out = select_per_dimension(tr, k, start)
    assert out.state_kernel == start.state_kernel and out.lambda_paper == start.lambda_paper
    sd = float(np.std(tr.states))
    ls = float(np.sqrt(1 / (2 * start.state_kernel.gamma)))
    assert out.dimension_factors == (pytest.approx(ls / sd),)


def test_per_dimension_scales_recover_a_known_anisotropy():
    """x2 carries no information: its length scale goes to the top of the grid, 16 ×
    x1's and more, while x1's falls below the shared choice (measured: 0.23 and 5.12 ×
    the states' std 0.58; the shared selection picks 0.32 for both)."""
    tr = _anisotropic()
    cme = kdrc.ConditionalMeanEmbedding(bandwidth="per-dimension").fit(tr)
    f1, f2 = cme.selection_.dimension_factors
    assert f2 == DIMENSION_LENGTH_FACTORS[-1] and f2 >= 16 * f1
    # the shared selection cannot tell them apart: one factor for both
    shared = kdrc.ConditionalMeanEmbedding(bandwidth="shared").fit(tr)
    ls = shared.length_scales()["state"]
    assert ls["factors"][0] == pytest.approx(ls["factors"][1])
    assert ls["factors"][0] > f1
    # recorded in the result's metadata, per dimension
    problem = kdrc.SafetyProblem(
        horizon=2, actions=[[0.0]], safe_set=kdrc.Box((-1.0, -1.0), (1.0, 1.0))
    )
    res = kdrc.solve(problem, cme, points=np.array([[0.0, 0.0], [0.5, 0.5]]))
    state = res.metadata["length_scales"]["state"]
    assert state["selection"] == "per-dimension"
    assert state["factors"] == [pytest.approx(f1), pytest.approx(f2)]
    sd = np.std(tr.states, axis=0)
    np.testing.assert_allclose(state["length_scale"], [f1 * sd[0], f2 * sd[1]], rtol=1e-12)


def test_refinement_never_scores_worse_and_scores_each_kernel_once():
    tr = _anisotropic(400, seed=1)
    k = StateActionKernel(Gaussian(1.0), Delta())
    start = select_regularization(
        tr, k, candidates=bandwidth_candidates(k.state, tr.states), subsample=400
    )
    out = select_per_dimension(tr, k, start, subsample=400)
    assert out.dimension_score <= np.min(start.scores) + 1e-15
    assert out.dimension_score == pytest.approx(
        np.min(select_regularization(tr, replace_state(k, out.state_kernel), subsample=400).scores)
    )
    assert 1 <= out.dimension_evaluations <= 3 * 2 * len(DIMENSION_LENGTH_FACTORS)
    assert out.lambda_paper in start.lambdas_paper


def replace_state(k: StateActionKernel, state) -> StateActionKernel:
    return StateActionKernel(state, k.action, k.combine)


def test_with_length_scales_keeps_the_kernel_family():
    assert with_length_scales(Gaussian(1.0), [0.5, 2.0]) == Gaussian((2.0, 0.125))
    assert with_length_scales(Matern52(1.0), [0.5]) == Matern52(0.5)
    assert with_length_scales(Delta(), [1.0]) is None


def test_per_dimension_selection_survives_save_and_load():
    tr = _anisotropic(300)
    cme = kdrc.ConditionalMeanEmbedding(bandwidth="per-dimension").fit(tr)
    back = kdrc.ConditionalMeanEmbedding.from_fitted_state(tr, cme.fitted_state())
    assert back.selection_ == cme.selection_
    assert back.length_scales() == cme.length_scales()


def test_unknown_bandwidth_word_is_refused():
    with pytest.raises(InputError, match="per-dimension"):
        kdrc.ConditionalMeanEmbedding(bandwidth="anisotropic").fit(_tcl(100))


def test_the_default_bandwidth_is_the_shared_selection():
    """bandwidth="auto" is AUTO_BANDWIDTH ("shared": the per-dimension LOO choice loses on
    the double integrator, docs/accuracy.md)."""
    from kdrc.embedding.cme import AUTO_BANDWIDTH

    tr = _anisotropic(300)
    auto = kdrc.ConditionalMeanEmbedding().fit(tr)
    named = kdrc.ConditionalMeanEmbedding(bandwidth=AUTO_BANDWIDTH).fit(tr)
    assert AUTO_BANDWIDTH == "shared"
    assert auto.kernel_ == named.kernel_ and auto.regularization_ == named.regularization_
    assert auto.length_scales()["state"]["selection"] == "shared"
