import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from kdrc import (
    TCL,
    ConditionalMeanEmbedding,
    CubicSpline,
    Delta,
    Gaussian,
    RKHSNorm,
    StateActionKernel,
    Transitions,
    mean_embedding,
    mmd,
    sample_transitions,
)
from kdrc.core.errors import InputError, NotFittedError, ShapeError
from kdrc.embedding.gram import _pair_gram
from kdrc.embedding.selection import loo_scores, select_regularization


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 30), st.integers(1, 30), st.integers(1, 3), st.integers(0, 10_000))
def test_mmd_nonnegative_and_zero_on_identical_samples(n, m, d, seed):
    r = np.random.default_rng(seed)
    X, Y = r.normal(size=(n, d)), r.normal(size=(m, d))
    k = Gaussian(0.5)
    assert mmd(k, X, Y) >= 0.0
    assert mmd(k, X, X) == pytest.approx(0.0, abs=1e-7)


def test_mmd_closed_form_two_points():
    # one point each: MMD^2 = 2 - 2 k(x, y)
    k = Gaussian(1.0)
    assert mmd(k, [[0.0]], [[1.0]]) == pytest.approx(np.sqrt(2 - 2 * np.exp(-1.0)))


def test_unbiased_mmd_small_for_same_law_and_large_for_different():
    r = np.random.default_rng(1)
    k = Gaussian(0.5)
    same = mmd(k, r.normal(size=(400, 1)), r.normal(size=(400, 1)), unbiased=True)
    diff = mmd(k, r.normal(size=(400, 1)), r.normal(1.0, 1.0, size=(400, 1)), unbiased=True)
    assert abs(same) < 0.1 < diff


def test_mean_embedding_is_average_of_kernel_columns():
    S, P = np.array([[0.0], [1.0]]), np.array([[0.5]])
    assert mean_embedding(Gaussian(1.0), S, P)[0] == pytest.approx(np.exp(-0.25))


def _tcl_data(m, sd=0.5, seed=0):
    return TCL(noise=stats.norm(0, sd)), sample_transitions(
        TCL(noise=stats.norm(0, sd)), m, lower=[19], upper=[22], seed=seed
    )


@pytest.mark.parametrize("combine", ["product", "sum"])
@pytest.mark.parametrize("normalize", [False, True])
def test_weights_match_a_direct_dense_solve(combine, normalize):
    """Block factorisation, query Gram reuse and expect() against numpy's dense solve."""
    _, tr = _tcl_data(300)
    action = Delta() if combine == "product" else CubicSpline()
    k = StateActionKernel(Gaussian(20.0), action, combine)
    cme = ConditionalMeanEmbedding(k, regularization=0.5, bandwidth=None, normalize=normalize)
    cme.fit(tr)
    if combine == "product":  # held internally in action order; public order unchanged
        assert cme.order_ is not None and np.all(np.diff(tr.actions[cme.order_, 0]) >= 0)
    K = k.matrix(tr.states, tr.actions, tr.states, tr.actions)
    q = np.array([[19.5], [20.7]])
    acts = np.array([[0.0], [1.0]])
    B = cme.weights(q, acts)
    for j, a in enumerate(acts):
        kq = k.matrix(tr.states, tr.actions, q, np.repeat(a[None], 2, 0))
        ref = np.linalg.solve(K + 0.5 * np.eye(tr.m), kq).T
        if normalize:
            ref = ref / ref.sum(1, keepdims=True)
        np.testing.assert_allclose(B[:, j], ref, rtol=1e-8, atol=1e-10)
    v = np.random.default_rng(0).random((tr.m, 2))
    np.testing.assert_allclose(cme.expect(v, q, acts), np.einsum("qjm,mr->qjr", B, v), atol=1e-10)
    if normalize:
        np.testing.assert_allclose(B.sum(-1), 1.0, atol=1e-12)


def test_conventions_scale_lambda_by_m():
    _, tr = _tcl_data(200)
    paper = ConditionalMeanEmbedding(regularization=0.01, convention="paper", bandwidth=None)
    unscaled = ConditionalMeanEmbedding(regularization=2.0, convention="unscaled", bandwidth=None)
    assert paper.fit(tr).lambda_eff_ == pytest.approx(2.0)
    assert unscaled.fit(tr).lambda_eff_ == pytest.approx(2.0)
    assert paper.regularization_ == pytest.approx(0.01)


def test_paper_convention_collapses_weights_as_notes_say():
    """Theorem 2's (K + mλI) with λ = 200 makes the weights sum to almost nothing."""
    _, tr = _tcl_data(1000)
    k = StateActionKernel(Gaussian(100.0), CubicSpline(), "sum")
    cme = ConditionalMeanEmbedding(k, 200.0, "paper", bandwidth=None, normalize=False).fit(tr)
    s = cme.weights([[20.5]], [[0.0]]).sum()
    assert 0 < s < 0.01


def test_conditional_cdf_matches_truth():
    """E[1{x+ <= z} | x, a] = Phi((z - f(x, a)) / sd) for the TCL with normal noise."""
    system, tr = _tcl_data(4000, sd=0.5, seed=3)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)
    q = np.linspace(19.3, 21.7, 9)[:, None]
    acts = np.array([[0.0], [1.0]])
    for z in (19.5, 20.5, 21.5):
        est = cme.expect((tr.next_states[:, 0] <= z).astype(float), q, acts)
        for j in range(2):
            truth = stats.norm.cdf((z - system.mean_next(q, acts[j])[:, 0]) / 0.5)
            # ~2000 samples per action and a selected window of sd ~0.28 °C (~400 samples):
            # sampling sd of a CDF estimate ~ 0.5 / sqrt(400) = 0.025, plus a smoothing bias
            # up to ~0.04 near the edges of the data (the CDF's slope is up to 0.8 / °C there).
            # 0.08 is sampling at ~2 sd plus that bias; the mean error must be far smaller.
            err = np.abs(est[:, j] - truth)
            assert err.max() < 0.08 and err.mean() < 0.03


def test_loo_closed_form_equals_brute_force():
    r = np.random.default_rng(4)
    X = r.uniform(0, 1, (40, 1))
    K = Gaussian(10.0).matrix(X, X)
    G = r.normal(size=(40, 3))
    lam = 0.3
    closed = loo_scores(K, G, np.array([lam]))[:, 0]
    brute = np.empty(40)
    for i in range(40):
        keep = np.arange(40) != i
        coef = np.linalg.solve(K[np.ix_(keep, keep)] + lam * np.eye(39), G[keep])
        brute[i] = np.sum((G[i] - K[i, keep] @ coef) ** 2)
    np.testing.assert_allclose(closed, brute, rtol=1e-8)


def test_auto_regularisation_is_recorded_and_interior():
    _, tr = _tcl_data(1500)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)
    sel = cme.selection_
    assert sel is not None and sel.state_kernel is not None
    assert sel.lambdas_paper[0] < sel.lambda_paper < sel.lambdas_paper[-1]
    assert cme.regularization_ == pytest.approx(sel.lambda_paper * tr.m)
    assert cme.output_kernel_ == Gaussian(100.0)  # the ambiguity metric is unchanged
    s = np.asarray(sel.scores)
    assert s.min() == pytest.approx(s[sel.candidates.index(sel.state_kernel)].min())


def test_selection_is_reproducible_by_seed():
    _, tr = _tcl_data(1500)
    k = StateActionKernel(Gaussian(100.0), Delta())
    a = select_regularization(tr, k, subsample=500, seed=7)
    b = select_regularization(tr, k, subsample=500, seed=7)
    assert a == b


def test_cholesky_jitter_retry_on_singular_gram():
    x = np.repeat(np.linspace(0, 1, 10), 3)[:, None]  # triplicated rows: K is singular
    tr = Transitions(x, np.zeros_like(x), x)
    cme = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(1e-6), Delta()), 1e-300, bandwidth=None
    ).fit(tr)
    assert cme.jitter_ > 0


def test_rkhs_norm_of_a_kernel_expansion():
    r = np.random.default_rng(5)
    P = r.uniform(0, 1, (60, 1))
    k = Gaussian(5.0)
    c = np.zeros(60)
    c[[3, 17, 41]] = [1.0, -2.0, 0.5]
    f = k.matrix(P, P) @ c
    exact = np.sqrt(c @ k.matrix(P, P) @ c)
    est = RKHSNorm(k, P, 1e-9).fit().norm(f)
    assert est == pytest.approx(exact, rel=1e-3)
    assert RKHSNorm(k, P, 1e-3).fit().norm(np.zeros(60)) == 0.0


def test_bad_input_is_rejected_with_specific_errors():
    _, tr = _tcl_data(50)
    with pytest.raises(InputError, match="non-finite"):
        Transitions([[1.0], [np.nan]], [[0.0], [1.0]], [[1.0], [2.0]])
    with pytest.raises(InputError, match="non-finite"):
        Transitions([[1.0], [np.inf]], [[0.0], [1.0]], [[1.0], [2.0]])
    with pytest.raises(ShapeError, match="mismatched numbers of rows"):
        Transitions([[1.0], [2.0]], [[0.0]], [[1.0], [2.0]])
    with pytest.raises(ShapeError, match="state kernel has dimension 2"):
        ConditionalMeanEmbedding(StateActionKernel(Gaussian((1.0, 1.0)), Delta())).fit(tr)
    for lam in (0.0, -1.0):
        with pytest.raises(InputError, match="λ"):
            ConditionalMeanEmbedding(regularization=lam).fit(tr)
    with pytest.raises(InputError, match="convention"):
        ConditionalMeanEmbedding(convention="scaled").fit(tr)
    with pytest.raises(NotFittedError):
        ConditionalMeanEmbedding().expect(np.ones(50), [[20.0]], [[0.0]])
    cme = ConditionalMeanEmbedding(regularization=1.0, bandwidth=None).fit(tr)
    with pytest.raises(InputError, match="empty action set"):
        cme.expect(np.ones(50), [[20.0]], np.empty((0, 1)))
    with pytest.raises(ShapeError, match="values has 3 rows"):
        cme.expect(np.ones(3), [[20.0]], [[0.0]])


def test_pair_gram_blocks_match_direct():
    _, tr = _tcl_data(120)
    k = StateActionKernel(Gaussian(3.0), CubicSpline(), "sum")
    direct = k.matrix(tr.states, tr.actions, tr.states, tr.actions)
    np.testing.assert_allclose(_pair_gram(k, tr.states, tr.actions, max_bytes=8 * 120 * 7), direct)


def test_rank_revealing_exact_path_matches_dense_cholesky():
    """The default factorisation is exact to its stated relative tolerance (1e-8)."""
    from kdrc import MMDBall, SafetyProblem, solve
    from kdrc.core.problems import Box

    _, tr = _tcl_data(1500)
    k = StateActionKernel(Gaussian(100.0), CubicSpline(), "sum")
    fast = ConditionalMeanEmbedding(k, 1.0, bandwidth=None).fit(tr)
    dense = ConditionalMeanEmbedding(k, 1.0, bandwidth=None, factorization="dense").fit(tr)
    assert fast.rank_ is not None and fast.rank_ < tr.m // 4 and dense.rank_ is None
    q = np.linspace(19, 22, 7)[:, None]
    v = np.random.default_rng(0).random((tr.m, 3))
    e_fast, e_dense = fast.expect(v, q, [[0.0], [1.0]]), dense.expect(v, q, [[0.0], [1.0]])
    np.testing.assert_allclose(e_fast, e_dense, rtol=1e-6, atol=1e-7)
    problem = SafetyProblem(horizon=5, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
    a = solve(problem, fast, MMDBall((0.0, 0.01)), points=q).values
    b = solve(problem, dense, MMDBall((0.0, 0.01)), points=q).values
    np.testing.assert_allclose(a, b, atol=1e-6)


# ------------------------------------------------------------ estimator contract


def test_init_only_stores_and_fit_validates():
    from kdrc import check_is_fitted

    cme = ConditionalMeanEmbedding(regularization=-1.0, convention="scaled")  # not checked yet
    assert set(vars(cme)) == set(cme.get_params())
    with pytest.raises(NotFittedError, match="ConditionalMeanEmbedding is not fitted"):
        check_is_fitted(cme)
    _, tr = _tcl_data(60)
    with pytest.raises(InputError, match="convention"):
        cme.fit(tr)
    assert set(vars(cme)) == set(cme.get_params())  # a failed fit leaves it unfitted
    for bad, match in [
        (dict(kernel=Gaussian(1.0)), "StateActionKernel"),
        (dict(normalize="yes"), "normalize"),
        (dict(selection_subsample=0), "selection_subsample"),
        (dict(seed=1.5), "seed"),
        (dict(approximation="nystrom"), "approximation"),
    ]:
        with pytest.raises(InputError, match=match):
            ConditionalMeanEmbedding(**bad).fit(tr)
    fitted = ConditionalMeanEmbedding(regularization=0.5, bandwidth=None)
    assert fitted.fit(tr) is fitted
    check_is_fitted(fitted)
    fitted_attrs = {k for k in vars(fitted) if not k.startswith("_")} - set(fitted.get_params())
    assert fitted_attrs and all(k.endswith("_") for k in fitted_attrs)
    with pytest.raises(InputError, match="estimator instance"):
        check_is_fitted(ConditionalMeanEmbedding)


def test_get_params_set_params_round_trip():
    from kdrc import Nystrom

    k = StateActionKernel(Gaussian(20.0), CubicSpline(), "sum")
    cme = ConditionalMeanEmbedding(k, regularization=0.3, approximation=Nystrom(rank=20))
    params = cme.get_params()
    assert params == cme.get_params(deep=False)  # no parameter is an estimator
    assert list(params) == [
        "kernel",
        "regularization",
        "convention",
        "bandwidth",
        "normalize",
        "selection_subsample",
        "seed",
        "approximation",
        "factorization",
        "output_kernel",
    ]
    assert params["kernel"] is k and params["regularization"] == 0.3
    other = ConditionalMeanEmbedding()
    assert other.set_params(**params) is other
    assert other.get_params() == params
    assert other.set_params() is other
    other.set_params(regularization=2.0, convention="paper")
    assert (other.regularization, other.convention) == (2.0, "paper")
    assert cme.regularization == 0.3  # the original is untouched


def test_set_params_with_a_bad_name_fails():
    cme = ConditionalMeanEmbedding()
    with pytest.raises(InputError, match=r"no parameter 'gamma'; valid parameters: kernel, regul"):
        cme.set_params(regularization=1.0, gamma=3.0)
    with pytest.raises(InputError, match="'kernel' is not an estimator"):
        cme.set_params(kernel__state=Gaussian(1.0))


def test_clone_is_unfitted_with_equal_params_and_refits_identically():
    from kdrc import check_is_fitted, clone

    _, tr = _tcl_data(300)
    k = StateActionKernel(Gaussian(20.0), Delta())
    cme = ConditionalMeanEmbedding(k, regularization="auto", bandwidth="auto").fit(tr)
    c = clone(cme)
    assert type(c) is ConditionalMeanEmbedding and c is not cme
    assert c.get_params() == cme.get_params()
    assert c.kernel is k  # a frozen kernel spec is shared, not copied
    with pytest.raises(NotFittedError):
        check_is_fitted(c)
    assert set(vars(c)) == set(c.get_params())
    c.fit(tr)
    q, acts = np.array([[19.5], [20.7], [21.9]]), np.array([[0.0], [1.0]])
    v = np.random.default_rng(0).random((tr.m, 2))
    assert np.array_equal(c.expect(v, q, acts), cme.expect(v, q, acts))
    assert np.array_equal(c.weights(q, acts), cme.weights(q, acts))
    assert c.kernel_ == cme.kernel_ and c.lambda_eff_ == cme.lambda_eff_
    with pytest.raises(InputError, match="clone expects an estimator"):
        clone(k)


def test_sklearn_clone_works_on_the_embedding():
    base = pytest.importorskip("sklearn.base")
    from kdrc import check_is_fitted

    _, tr = _tcl_data(120)
    cme = ConditionalMeanEmbedding(regularization=0.5, bandwidth=None).fit(tr)
    c = base.clone(cme)
    assert type(c) is ConditionalMeanEmbedding and c.get_params() == cme.get_params()
    with pytest.raises(NotFittedError):
        check_is_fitted(c)
    c.fit(tr)
    q, acts = np.array([[20.0]]), np.array([[0.0], [1.0]])
    assert np.array_equal(
        c.expect(tr.next_states[:, 0], q, acts), cme.expect(tr.next_states[:, 0], q, acts)
    )


# ------------------------------------------------------------------ fitted state


def _through_json(state: dict) -> dict:
    """What a file gives back: the arrays as arrays, everything else through JSON."""
    import json

    arrays = {k: v for k, v in state.items() if isinstance(v, np.ndarray)}
    rest = json.loads(json.dumps({k: v for k, v in state.items() if k not in arrays}))
    return {**rest, **arrays}


@pytest.mark.parametrize(
    "params",
    [
        dict(),  # selection of λ and γ; low-rank blocks per action
        dict(regularization=0.5, bandwidth=None, factorization="dense"),
        dict(kernel=StateActionKernel(Gaussian(50.0), CubicSpline(), "sum"), regularization=1.0),
        dict(regularization=0.2, normalize=False),
        dict(approximation="nystrom"),
        dict(approximation="random-fourier"),
    ],
    ids=["auto", "dense", "sum", "unnormalized", "nystrom", "rff"],
)
def test_fitted_state_restores_the_same_embedding_without_fitting(params, monkeypatch):
    from kdrc import Nystrom, RandomFourier

    approx = {"nystrom": Nystrom(rank=25), "random-fourier": RandomFourier(features=30)}
    if "approximation" in params:
        params = dict(params, approximation=approx[params["approximation"]])
    _, tr = _tcl_data(300)
    cme = ConditionalMeanEmbedding(**params).fit(tr)
    state = _through_json(cme.fitted_state())
    import kdrc.embedding.cme as cme_module

    def forbidden(*a, **k):
        raise AssertionError("restoring must not select or factorise")

    for name in ("select_regularization", "factorize_kernel"):
        monkeypatch.setattr(cme_module, name, forbidden)
    monkeypatch.setattr(cme_module.FeatureCME, "fit", forbidden)
    back = ConditionalMeanEmbedding.from_fitted_state(tr, state)
    assert back.get_params() == cme.get_params()
    for name in ("kernel_", "output_kernel_", "lambda_eff_", "regularization_", "rank_"):
        assert getattr(back, name) == getattr(cme, name), name
    assert back.selection_ == cme.selection_ and back.jitter_ == cme.jitter_
    q, acts = np.linspace(19.0, 22.0, 6)[:, None], np.array([[0.0], [1.0]])
    v = np.random.default_rng(2).random((tr.m, 3))
    assert np.array_equal(back.expect(v, q, acts), cme.expect(v, q, acts))
    assert np.array_equal(back.weights(q, acts), cme.weights(q, acts))


def test_fitted_state_stores_dense_factors_only_when_asked():
    _, tr = _tcl_data(200)
    cme = ConditionalMeanEmbedding(regularization=0.5, bandwidth=None, factorization="dense")
    cme.fit(tr)
    lean, full = cme.fitted_state(), cme.fitted_state(dense_factors=True)
    assert not any(k.endswith(".factor") for k in lean)
    factors = [k for k in full if k.endswith(".factor")]
    assert len(factors) == 2  # one dense block per action
    q, acts = np.array([[20.0], [21.0]]), np.array([[0.0], [1.0]])
    v = np.random.default_rng(0).random(tr.m)
    for saved in (lean, full):
        back = ConditionalMeanEmbedding.from_fitted_state(tr, _through_json(saved))
        assert np.array_equal(back.expect(v, q, acts), cme.expect(v, q, acts))


def test_fitted_state_bad_input():
    _, tr = _tcl_data(100)
    _, other = _tcl_data(100, seed=1)
    with pytest.raises(NotFittedError):
        ConditionalMeanEmbedding().fitted_state()
    state = ConditionalMeanEmbedding(regularization=0.5, bandwidth=None).fit(tr).fitted_state()
    with pytest.raises(ShapeError, match="belongs to other transitions"):
        ConditionalMeanEmbedding.from_fitted_state(other, state)
    with pytest.raises(InputError, match="version"):
        ConditionalMeanEmbedding.from_fitted_state(tr, {**state, "state_version": 99})
    with pytest.raises(InputError, match="lacks 'kernel_'"):
        ConditionalMeanEmbedding.from_fitted_state(
            tr, {k: v for k, v in state.items() if k != "kernel_"}
        )
    with pytest.raises(InputError, match="Transitions"):
        ConditionalMeanEmbedding.from_fitted_state(tr.states, state)
    with pytest.raises(InputError, match="1 factor"):
        ConditionalMeanEmbedding.from_fitted_state(tr, {**state, "blocks": state["blocks"][:1]})
    _, tr = _tcl_data(300)
    lowrank = ConditionalMeanEmbedding(StateActionKernel(Gaussian(1.0)), 0.5, bandwidth=None)
    state = lowrank.fit(tr).fitted_state()
    assert lowrank.rank_ is not None
    with pytest.raises(ShapeError, match="block 0's factor has shape"):
        ConditionalMeanEmbedding.from_fitted_state(tr, {**state, "block0.F": np.zeros((3, 2))})
