"""The calibrated set (``calibrated``): the band's worst case against an LP, its
invariants, a reduced-size coverage check on the TCL, and its bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.optimize import linprog
from typer.testing import CliRunner

import kdrc
from kdrc.ambiguity.calibrated import _thresholds, backup_level, min_transitions
from kdrc.cli.app import app
from kdrc.core.errors import InputError
from kdrc.reference.groundtruth import grid_dp
from kdrc.solvers.band import (
    band_lower,
    band_worst_case,
    cp_table,
    cp_upper,
    kish,
    monotone_cdf,
)


# --------------------------------------------------------------- the band's worst case
def lp_worst_case(w, u, n_eff, alpha):
    """inf E_Q[u] over laws Q on the sample values plus an atom at 0 (the 'outside'
    atom: the values' lower bound) with Q(u < t) <= U(t) at every distinct value t > 0,
    as a linear programme solved by HiGHS (an independent answer)."""
    w = w / w.sum()
    t = np.unique(u[u > 0])
    atoms = np.concatenate([[0.0], u])  # atom 0: outside
    below = (atoms[None, :] < t[:, None]).astype(float)  # (L, m + 1)
    F = monotone_cdf(below[:, 1:] @ w)
    U = np.maximum.accumulate(cp_upper(n_eff, F, alpha))
    res = linprog(
        atoms,
        A_ub=below,
        b_ub=U,
        A_eq=np.ones((1, atoms.size)),
        b_eq=[1.0],
        bounds=(0, None),
        method="highs",
    )
    assert res.status == 0
    return res.fun


@pytest.mark.parametrize("seed", range(6))
def test_band_worst_case_matches_an_lp(seed):
    # HiGHS solves the LP to ~1e-9; the closed form is exact (with thresholds at every
    # distinct value there is no rounding)
    rng = np.random.default_rng(seed)
    m = int(rng.integers(3, 15))
    u = rng.choice([0.0, 0.3, 0.7, 1.0], size=m) if seed % 2 else rng.uniform(size=m)
    w = rng.dirichlet(np.ones(m) * 0.7, size=3)
    n_eff = kish(w) if seed < 3 else np.full(3, 50.0)
    alpha = [0.05, 0.2, 0.5][seed % 3]
    closed = band_worst_case(w, u, n_eff, alpha)
    for i in range(3):
        assert closed[i] == pytest.approx(lp_worst_case(w[i], u, n_eff[i], alpha), abs=1e-8)


def test_cp_upper_is_the_clopper_pearson_bound():
    # integer cases against scipy's beta quantile, and the zero-success closed form
    n, s = np.array([10, 40, 40, 7]), np.array([0, 3, 39, 7])
    got = cp_upper(n, s / n, 0.1)
    want = np.where(s < n, stats.beta.ppf(0.9, s + 1, np.maximum(n - s, 1)), 1.0)
    np.testing.assert_allclose(got, want, rtol=1e-10)
    assert got[0] == pytest.approx(1 - 0.1 ** (1 / 10), rel=1e-10)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(1.0, 5000.0),
    st.floats(0.0, 1.0),
    st.floats(0.01, 0.6),
)
def test_the_table_is_conservative(n, f, alpha):
    # n rounded down and F up: never below the exact bound (to float rounding)
    table = cp_table(alpha)
    looked = table.lookup(np.array([n]), np.array([[f]]))[0, 0]
    assert looked >= cp_upper(n, f, alpha) - 1e-12
    assert looked <= cp_upper(n / table.ratio, min(1.0, f + 1.0 / table.cells), alpha) + 1e-9


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.5, 0.999), st.floats(0.5, 0.999))
def test_robust_value_is_monotone_in_the_confidence(seed, c1, c2):
    # a higher confidence, a smaller per-backup level, a wider band, a lower value;
    # and never above the nominal expectation (the set contains the weighted law)
    rng = np.random.default_rng(seed)
    m = 12
    u = rng.uniform(size=m) * (rng.uniform(size=m) > 0.2)
    w = rng.dirichlet(np.ones(m), size=2)
    lo, hi = sorted((c1, c2))
    ne = kish(w)
    v_lo = band_worst_case(w, u, ne, backup_level(lo))
    v_hi = band_worst_case(w, u, ne, backup_level(hi))
    assert np.all(v_hi <= v_lo + 1e-12)
    assert np.all(v_lo <= w @ u + 1e-12)


def test_thresholds_keep_every_value_when_few_and_the_top_always():
    u = np.array([0.0, 0.5, 0.5, 1.0])
    np.testing.assert_array_equal(_thresholds(u, 8), [0.5, 1.0])
    many = np.random.default_rng(0).uniform(size=500)
    t = _thresholds(many, 16)
    assert t.size <= 16 and t[-1] == many.max() and np.all(np.isin(t, many))


def test_rounded_thresholds_only_lower_the_bound():
    rng = np.random.default_rng(3)
    u = rng.uniform(size=200)
    w = rng.dirichlet(np.ones(200), size=4)
    ne = kish(w)
    exact = band_worst_case(w, u, ne, 0.2)
    t = _thresholds(u, 10)
    F = monotone_cdf(w @ (u[:, None] < t[None, :]).astype(float))
    rough = band_lower(t, np.maximum.accumulate(cp_upper(ne[:, None], F, 0.2), axis=1))
    assert np.all(rough <= exact + 1e-12) and np.all(rough >= exact - 0.1)


# ----------------------------------------------------------------------- in the DP
TCL_NOISE = stats.norm(0.0, 0.4)


def _tcl_problem(horizon=6):
    return kdrc.SafetyProblem(
        horizon=horizon, actions=[[0.0], [1.0]], safe_set=kdrc.Box([19.0], [22.0])
    )


def _fit(m, seed):
    data = kdrc.sample_transitions(kdrc.TCL(noise=TCL_NOISE), m, lower=[19], upper=[22], seed=seed)
    return kdrc.ConditionalMeanEmbedding(
        kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Delta())
    ).fit(data)


def test_reduced_coverage_on_the_tcl():
    # K = 4 data sets of m = 600, 6 stages, 15 points in S.  The benchmark measures
    # coverage 1.000 at m = 1000–7000 with 18 stages; at this size the band is wider
    # (n_eff ~ 40), so >= 0.9 of the (data set, point) pairs must hold with a margin;
    # the nominal value covers only 0.33 of them here, so an optimistic set fails.
    # Robust <= nominal at every point (the set contains the weighted law, up to the
    # signed weights' rounding: 1e-6).  A broken band (e.g. dropping the zero-success
    # term, or the wrong side for a level) fails the first or the last assertion.
    system = kdrc.TCL(noise=TCL_NOISE)
    problem = _tcl_problem()
    xs = np.linspace(19.05, 21.95, 15)[:, None]
    covered, ratios = [], []
    for k in range(4):
        cme = _fit(600, 50 + k)
        res = kdrc.solve(problem, cme, kdrc.Calibrated(confidence=0.95), points=xs)
        nom = kdrc.solve(problem, cme, kdrc.Nominal(), points=xs)
        truth = grid_dp(system, problem, 19.0, 22.0, cells=600, policy=res.policy_fn()).value(xs)
        robust = res.values[0, 0]
        assert np.all(robust <= nom.values[0, 0] + 1e-6)
        covered.append(robust <= truth + 0.005)
        ratios.append(robust.mean() / truth.mean())
    assert np.mean(covered) >= 0.9
    assert np.mean(ratios) > 0.3  # not vacuous (mmd sets give ~0 here)
    assert res.diagnostics["backup_level"] == pytest.approx(0.2)
    assert res.diagnostics["construction"].startswith("clopper-pearson")


@pytest.fixture(scope="module")
def small_cme():
    return _fit(300, 1)


def test_cost_values_are_upper_bounds_and_the_set_saves(small_cme, tmp_path):
    problem = kdrc.CostProblem(
        horizon=3,
        actions=[[0.0], [1.0]],
        stage_cost=kdrc.QuadraticCost((20.5,), ((1.0,),), ((0.1,),)),
        terminal_cost=kdrc.QuadraticCost((20.5,), ((5.0,),)),
    )
    xs = np.linspace(19.5, 21.5, 7)[:, None]
    res = kdrc.solve(problem, small_cme, kdrc.Calibrated(confidence=0.9), points=xs)
    nom = kdrc.solve(problem, small_cme, kdrc.Nominal(), points=xs)
    assert np.all(res.values[0, 0] >= nom.values[0, 0] - 1e-9)
    assert np.all(res.values[0, 0] > nom.values[0, 0])  # the band adds slack
    res.save(tmp_path / "r")
    back = kdrc.load_result(tmp_path / "r")
    assert back == res and isinstance(back.ambiguity, kdrc.Calibrated)
    assert back.diagnostics["confidence"] == 0.9


def test_reach_avoid_in_two_dimensions():
    system = kdrc.DoubleIntegrator()
    data = kdrc.sample_transitions(
        system,
        400,
        lower=[-1.0, -1.0],
        upper=[1.0, 1.0],
        seed=2,
        actions=np.array([[-0.5], [0.0], [0.5]]),
    )
    cme = kdrc.ConditionalMeanEmbedding().fit(data)
    problem = kdrc.ReachAvoidProblem(
        horizon=3,
        actions=[[-0.5], [0.0], [0.5]],
        safe_set=kdrc.Box([-1.0, -1.0], [1.0, 1.0]),
        target=kdrc.Box([-0.2, -0.2], [0.2, 0.2]),
    )
    xs = np.array([[0.3, 0.0], [0.0, 0.0], [-0.5, 0.2]])
    res = kdrc.solve(problem, cme, kdrc.Calibrated(), points=xs)
    nom = kdrc.solve(problem, cme, kdrc.Nominal(), points=xs)
    assert np.all(res.values[0, 0] <= nom.values[0, 0] + 1e-6)
    assert res.values[0, 0][1] == 1.0  # in the target: 1 whatever the set


@pytest.mark.filterwarnings("ignore::kdrc.core.errors.KdrcSupportWarning")  # m = 300 in 2-D
def test_the_policy_at_fixed_states_is_the_stagewise_one():
    # The exact DP of a policy asks it about the same cell centres at every stage;
    # policy_fn(states=...) computes them for all stages in one pass (one Gram and one
    # set of weights per row block).  It must be the very policy of per-stage calls:
    # the same actions (not merely close), hence the same exact value; other states
    # fall back to per-stage evaluation.
    from kdrc.reference.groundtruth import grid_dp_nd

    system = kdrc.DoubleIntegrator()
    data = kdrc.sample_transitions(system, 300, lower=[-1, -1], upper=[1, 1], seed=5)
    cme = kdrc.ConditionalMeanEmbedding().fit(data)
    problem = kdrc.SafetyProblem(
        horizon=4, actions=system.actions, safe_set=kdrc.Box([-1.0, -1.0], [1.0, 1.0])
    )
    xs = np.array([[0.3, 0.0], [0.0, 0.5], [-0.5, 0.2]])
    res = kdrc.solve(problem, cme, kdrc.Calibrated(), points=xs)
    grid = grid_dp_nd(system, problem, [-1, -1], [1, 1], cells=(12, 12))
    X = grid.points
    # small row blocks: the blocked, multi-stage pass against single-stage calls
    vals, idx = res.evaluate_stages(X, (0, 2, 3, 4), max_bytes=40 * 8 * 300)
    for s, k in enumerate((0, 2, 3, 4)):
        v1, i1 = res.evaluate(X, k)
        np.testing.assert_array_equal(idx[s], i1)
        np.testing.assert_allclose(vals[s], v1, rtol=0, atol=1e-12)
    fast, slow = res.policy_fn(states=X), res.policy_fn()
    for k in range(problem.horizon):
        np.testing.assert_array_equal(fast(k, X), slow(k, X))
    np.testing.assert_array_equal(fast(1, xs), slow(1, xs))  # other states: evaluated
    a = grid_dp_nd(system, problem, [-1, -1], [1, 1], cells=(12, 12), policy=fast)
    b = grid_dp_nd(system, problem, [-1, -1], [1, 1], cells=(12, 12), policy=slow)
    np.testing.assert_array_equal(a.values, b.values)
    with pytest.raises(InputError, match="stage"):
        res.evaluate_stages(X, (5,))


# --------------------------------------------------------------------- bad input
@pytest.mark.parametrize("c", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_confidence_outside_the_unit_interval(c):
    with pytest.raises(InputError, match="confidence"):
        kdrc.Calibrated(confidence=c)


@pytest.mark.parametrize("bad", [dict(level=0.0), dict(level=1.2), dict(levels=1)])
def test_bad_level_or_levels(bad):
    with pytest.raises(InputError, match="level"):
        kdrc.Calibrated(**bad)


def test_too_few_transitions_for_an_action(small_cme):
    # 6 transitions of action 1 pass the support check (at least 5) but cannot
    # certify anything at a per-backup level of 0.001 (at least ln(1000)/ln(2), 10)
    tr = small_cme.transitions_
    keep = np.flatnonzero(tr.actions[:, 0] == 0.0)
    keep = np.concatenate([keep, np.flatnonzero(tr.actions[:, 0] == 1.0)[:6]])
    cme = kdrc.ConditionalMeanEmbedding(small_cme.kernel_, regularization=1.0).fit(tr.subset(keep))
    need = min_transitions(0.001)
    assert need == 10
    with pytest.raises(InputError, match=rf"action \[1.0\] has 6 transition.*at least {need}"):
        kdrc.solve(_tcl_problem(2), cme, kdrc.Calibrated(level=0.001))


def _problem_file(tmp_path, ambiguity: str):
    cme = _fit(200, 3)
    kdrc.write_transitions_csv(cme.transitions_, tmp_path / "tcl.csv")
    (tmp_path / "p.toml").write_text(
        f"""
[data]
path = "tcl.csv"
state = ["x0"]
action = ["a0"]
next_state = ["x0_next"]
[problem]
type = "safety"
horizon = 3
safe_set = {{ lower = [19.0], upper = [22.0] }}
actions = [[0.0], [1.0]]
[ambiguity]
{ambiguity}
[output]
grid = {{ lower = [19.5], upper = [21.5], points = [5] }}
"""
    )
    return tmp_path / "p.toml"


def test_from_the_cli(tmp_path):
    path = _problem_file(tmp_path, 'type = "calibrated"\nconfidence = 0.9')
    out = CliRunner().invoke(app, ["solve", str(path), "--out", str(tmp_path / "o")])
    assert out.exit_code == 0, out.output
    back = kdrc.load_result(tmp_path / "o")
    assert back.ambiguity == kdrc.Calibrated(confidence=0.9)
    assert 'type = "calibrated"' in (tmp_path / "o" / "problem.toml").read_text()


@pytest.mark.parametrize(
    "table, message",
    [
        ('type = "calibrated"\nradii = [0.0]', "takes no radii"),
        ('type = "calibrated"\nconfidence = 1.0', "strictly between 0 and 1"),
    ],
)
def test_bad_problem_files(tmp_path, table, message):
    path = _problem_file(tmp_path, table)
    out = CliRunner().invoke(app, ["solve", str(path), "--out", str(tmp_path / "o")])
    assert out.exit_code != 0
    assert message in out.output and "Traceback" not in out.output


def test_validate_reports_the_share_certified(small_cme):
    # kdrc validate's check: computed <= exact value of the policy, per point, and the
    # share; without an exact solver, against the Monte Carlo lower end instead
    from dataclasses import replace

    from kdrc.validation import plan_validation

    xs = np.linspace(19.2, 21.8, 6)[:, None]
    res = kdrc.solve(_tcl_problem(3), small_cme, kdrc.Calibrated(), points=xs)
    report = plan_validation(res, kdrc.TCL(noise=TCL_NOISE), rollouts=50, cells=300).run(seed=1)
    ok = report.certified(0)
    np.testing.assert_array_equal(ok, res.values[0, 0] <= report.policy_values[0] + 1e-9)
    assert report.summary()[0]["certified"] == pytest.approx(ok.mean())
    assert report.summary()[0]["certified_by"] == "exact"
    header, rows = report.table()
    assert header[-1] == "certified" and [r[-1] for r in rows] == ok.astype(int).tolist()
    mc_only = replace(report, policy_values=None, optimal_values=None)
    np.testing.assert_array_equal(
        mc_only.certified(0), res.values[0, 0] <= report.monte_carlo[0].lower + 1e-9
    )
    assert mc_only.summary()[0]["certified_by"] == "monte-carlo"


def test_calibrate_level_by_simulation_on_the_fitted_model():
    # 2 synthetic data sets of m = 150, 3 stages, 2 candidate levels: the record is
    # consistent (coverage per candidate in [0, 1], the chosen level the largest that
    # covers, or the smallest), a wider band (smaller level) is never looser, and the
    # chosen spec solves.  What the level achieves on the true system is the benchmark's.
    from kdrc.control.calibrate import calibrate_level

    cme = _fit(150, 7)
    problem = _tcl_problem(3)
    xs = np.linspace(19.2, 21.8, 5)[:, None]
    cal = calibrate_level(
        problem, cme, 0.9, points=xs, replicates=2, candidates=(0.05, 0.5), seed=3
    )
    assert cal.candidates == (0.05, 0.5) and len(cal.coverage) == 2
    assert all(0.0 <= c <= 1.0 for c in cal.coverage)
    assert cal.ratio[0] <= cal.ratio[1] + 1e-12
    covering = [a for a, c in zip(cal.candidates, cal.coverage, strict=True) if c >= 0.9]
    assert cal.level == (max(covering) if covering else 0.05)
    assert cal.spec.level == cal.level and "simulation" in cal.spec.calibration
    res = kdrc.solve(problem, cme, cal.spec, points=xs)
    assert "simulation" in res.diagnostics["level_rule"]
    with pytest.raises(InputError, match="candidates"):
        calibrate_level(problem, cme, 0.9, candidates=(0.0,))


def test_sweep_and_validate_from_the_cli(tmp_path):
    path = _problem_file(tmp_path, 'type = "calibrated"\nconfidence = 0.9')
    runner = CliRunner()
    out = runner.invoke(
        app, ["sweep", str(path), "--out", str(tmp_path / "s"), "--regularization", "0.1,1"]
    )
    assert out.exit_code == 0, out.output
    assert (tmp_path / "s" / "sweep.csv").read_text().count("\n") == 3  # header + 2 rows
    out = runner.invoke(app, ["solve", str(path), "--out", str(tmp_path / "o")])
    assert out.exit_code == 0, out.output
    out = runner.invoke(
        app,
        ["validate", str(tmp_path / "o"), "--system", "tcl", "--rollouts", "30", "--cells", "300"],
    )
    assert out.exit_code == 0, out.output
    header = (tmp_path / "o" / "validation.csv").read_text().splitlines()[0]
    assert header.endswith(",certified")


@pytest.mark.parametrize(
    "cme",
    [
        # the paper's settings: a sum kernel, weights not normalised (they sum to < 1:
        # the missing mass goes to the lower bound, so the value stays below nominal)
        lambda: kdrc.ConditionalMeanEmbedding(
            kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.CubicSpline(), combine="sum"),
            regularization=200.0,
            bandwidth="fixed",
            normalize=False,
        ),
        lambda: kdrc.ConditionalMeanEmbedding(approximation=kdrc.Nystrom(rank=100)),
        lambda: kdrc.ConditionalMeanEmbedding(factorization="dense"),
    ],
    ids=["paper-sum-unnormalised", "nystrom", "dense"],
)
def test_never_above_nominal_on_every_embedding_path(cme):
    data = kdrc.sample_transitions(kdrc.TCL(), 300, lower=[19], upper=[22], seed=3)
    fitted = cme().fit(data)
    xs = np.linspace(19.2, 21.8, 5)[:, None]
    problem = _tcl_problem(4)
    res = kdrc.solve(problem, fitted, kdrc.Calibrated(), points=xs)
    nom = kdrc.solve(problem, fitted, kdrc.Nominal(), points=xs)
    assert np.all(res.values[0, 0] <= nom.values[0, 0] + 1e-6)
    assert res.values[0, 0].max() > 0.05  # and not vacuous


# ------------------------------------------------- explicit weights vs the per-stage solve
_PATHS = [
    lambda: kdrc.ConditionalMeanEmbedding(),
    lambda: kdrc.ConditionalMeanEmbedding(factorization="dense"),
    lambda: kdrc.ConditionalMeanEmbedding(approximation=kdrc.Nystrom(rank=100)),
    lambda: kdrc.ConditionalMeanEmbedding(
        kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Gaussian(4.0))
    ),
    lambda: kdrc.ConditionalMeanEmbedding(regularization=1e-2, normalize=False),
]
_PATH_IDS = ["default", "dense", "nystrom", "gaussian-actions", "unnormalised"]


@pytest.mark.parametrize("cme", _PATHS, ids=_PATH_IDS)
def test_weight_blocks_reproduce_expect(cme):
    # The explicit weights are the embedding's own: B^T f[idx] equals expect(f) (one
    # solve with the same factor each way; only the summation order differs, 1e-9).
    data = kdrc.sample_transitions(kdrc.TCL(), 250, lower=[19], upper=[22], seed=4)
    fitted = cme().fit(data)
    xs = np.linspace(19.0, 22.0, 9)[:, None]
    acts = np.array([[0.0], [1.0], [0.5]])
    gram = fitted.query_gram(xs)
    f = np.random.default_rng(0).normal(size=(250, 3))
    want = fitted.expect(f, gram=gram, actions=acts)
    blocks = fitted.weight_blocks(acts, gram=gram, block=4)
    for j, (idx, B) in enumerate(blocks):
        np.testing.assert_allclose(B.T @ f[idx], want[:, j], atol=1e-9)
    assert sum(B.nbytes for _, B in blocks) <= fitted.weight_bytes(9, 3)


@pytest.mark.parametrize("cme", _PATHS, ids=_PATH_IDS)
def test_explicit_weights_and_the_per_stage_solve_agree(cme, monkeypatch):
    # Two ways to the same CDF at the same thresholds: explicit weights summed by bins
    # (O(n m) a stage) and one expect() of the indicator columns (O(n m L)).  In float64
    # they differ by rounding (1e-12) only, which could move F̂ across one cell of the CP
    # table's 1/2048 grid at worst (hence 1e-3; in practice they are equal).  In float32
    # (the default) the CDF is raised by a bound on its rounding, so one backup is at or
    # below the float64 one, and within 1e-3 of it (one cell).
    from kdrc.ambiguity.calibrated import _BoundCalibrated

    data = kdrc.sample_transitions(kdrc.TCL(), 300, lower=[19], upper=[22], seed=3)
    fitted = cme().fit(data)
    xs = np.linspace(19.2, 21.8, 6)[:, None]
    problem = _tcl_problem(4)
    for amb in (kdrc.Calibrated(levels=8), kdrc.Calibrated(levels=512)):
        with monkeypatch.context() as mp:
            mp.setattr(_BoundCalibrated, "weight_dtype", np.float64)
            explicit = kdrc.solve(problem, fitted, amb, points=xs)
            mp.setattr(_BoundCalibrated, "max_weight_bytes", 0)
            solved = kdrc.solve(problem, fitted, amb, points=xs)
        np.testing.assert_allclose(explicit.values, solved.values, atol=1e-3)
        np.testing.assert_allclose(explicit.sample_values, solved.sample_values, atol=1e-3)
        assert np.mean(np.abs(explicit.sample_values - solved.sample_values) < 1e-9) > 0.99
        assert explicit.diagnostics["n_eff"]["median"] == pytest.approx(
            solved.diagnostics["n_eff"]["median"], rel=1e-9
        )
        single = kdrc.solve(problem, fitted, amb, points=xs)  # the default: float32
        np.testing.assert_allclose(single.sample_values, explicit.sample_values, atol=1e-2)
    # one backup from the same values: float32 at or below float64, by at most a cell
    A = problem.action_array
    gram = fitted.query_gram(np.vstack([data.next_states, xs]))
    v = np.clip(1.0 - ((data.next_states[:, :1] - 20.5) / 1.6) ** 2, 0.0, 1.0)
    one = {}
    for dt in (np.float64, np.float32):
        with monkeypatch.context() as mp:
            mp.setattr(_BoundCalibrated, "weight_dtype", dt)
            one[dt] = kdrc.Calibrated().bind(fitted, A).worst_case(v, gram, A, "inf").values
    assert np.all(one[np.float32] <= one[np.float64] + 1e-12)
    assert np.all(one[np.float32] >= one[np.float64] - 1e-3)


def test_binned_cdf_is_the_indicator_product():
    # Independent of the embedding: random signed weights, values with ties and zeros.
    from kdrc.ambiguity.calibrated import binned_cdf

    rng = np.random.default_rng(5)
    u = rng.choice([0.0, 0.1, 0.3, 0.3, 0.7, 1.0], size=40) + 0.0
    t = np.array([0.1, 0.3, 0.5, 1.0])
    idx = [np.arange(0, 25), np.arange(25, 40), np.empty(0, dtype=np.int64)]
    B = [rng.normal(size=(i.size, 7)) for i in idx]
    blocks = list(zip(idx, B, strict=True))
    E = binned_cdf(blocks, u, t, 7)
    below = np.zeros((3, 5), dtype=np.int64)
    sub = binned_cdf(blocks, u, t, 7, chunk=3, below=below)  # bins split in sums of <= 3
    single = binned_cdf([(i, b.astype(np.float32)) for i, b in blocks], u, t, 7, chunk=3)
    for j, (i, b) in enumerate(blocks):
        cols = np.hstack([(u[i, None] < t[None, :]).astype(float), np.ones((i.size, 1))])
        np.testing.assert_allclose(E[:, j, :], b.T @ cols, atol=1e-12)
        np.testing.assert_allclose(sub[:, j, :], b.T @ cols, atol=1e-12)
        # float32 within the bound the set adds: (chunk + 1) u Σ|β| per sum
        bound = 4 * 2.0**-24 * np.abs(b).sum(axis=0)
        assert np.all(np.abs(single[:, j, :] - b.T @ cols) <= bound[:, None] + 1e-12)
        np.testing.assert_array_equal(below[j], cols.sum(axis=0))


def test_more_levels_never_lower_the_value_with_nonnegative_weights():
    # Thresholds at every distinct value give the set's exact worst case; fewer
    # (quantiles) round down.  With nonnegative weights the finer set is a subset, so
    # its worst case is >= (the table is the same at all three).  The quantile grids are
    # nested here: 8 levels sit at steps of 1/7 = 9/63 of the 64 levels, and 300 is all.
    rng = np.random.default_rng(8)
    u = rng.uniform(size=300)
    w = rng.dirichlet(np.ones(300), size=5)
    ne = kish(w)
    vals = []
    for L in (8, 64, 300):
        t = _thresholds(u, L)
        F = monotone_cdf(w @ (u[:, None] < t[None, :]).astype(float))
        vals.append(band_lower(t, cp_table(0.2).lookup(ne, F)))
    assert np.all(vals[0] <= vals[1] + 1e-12) and np.all(vals[1] <= vals[2] + 1e-12)
    np.testing.assert_allclose(vals[2], band_worst_case(w, u, ne, 0.2), atol=2e-3)


def test_the_resource_estimate_counts_the_kept_weights(small_cme):
    # What the DP's memory estimate adds for the set is what it keeps (float32, n × m).
    from kdrc.ambiguity.base import per_gram, stage_bytes
    from kdrc.core import resources

    A = np.array([[0.0], [1.0]])
    xs = np.linspace(19.2, 21.8, 5)[:, None]
    gram = small_cme.query_gram(np.vstack([small_cme.transitions_.next_states, xs]))
    bound = kdrc.Calibrated().bind(small_cme, A)
    v = np.linspace(0.0, 1.0, small_cme.m)[:, None]
    bound.worst_case(v, gram, A, "inf")
    kept = per_gram(bound, gram)[("weights", A.tobytes(), None)]  # every row needed
    held = sum(B.nbytes for _, part in kept for _, B in part)  # per block of queries
    m, n = small_cme.m, gram.shape[0]
    assert held == stage_bytes(kdrc.Calibrated(), m=m, queries=n, actions=2, blocked=True)
    assert stage_bytes(kdrc.Nominal(), m=m, queries=n, actions=2, blocked=True) == 0
    base = resources.dp_need(m, 5, 18, 2, 1)
    assert resources.dp_need(m, 5, 18, 2, 1, worst_case_bytes=held).bytes == base.bytes + held


def test_rows_outside_the_safe_set_are_skipped_without_changing_the_kept_values(
    small_cme, monkeypatch
):
    # The set answers only the queries whose values the DP keeps (inside S): the values
    # there are the same as when every row is solved (they never read the skipped rows'
    # worst cases), and the weights built are those rows' only.
    from kdrc.ambiguity.base import per_gram
    from kdrc.ambiguity.calibrated import _BoundCalibrated

    problem = _tcl_problem(5)
    xs = np.linspace(18.8, 22.2, 9)[:, None]
    skipped = kdrc.solve(problem, small_cme, kdrc.Calibrated(), points=xs)
    monkeypatch.setattr(_BoundCalibrated, "skips_rows", False)
    full = kdrc.solve(problem, small_cme, kdrc.Calibrated(), points=xs)
    np.testing.assert_array_equal(skipped.sample_values, full.sample_values)
    np.testing.assert_array_equal(skipped.values, full.values)
    inside = problem.safe_set.contains(xs)
    np.testing.assert_array_equal(skipped.policy_index[..., inside], full.policy_index[..., inside])
    # the bound keeps weights for the needed rows only
    A = problem.action_array
    nxt = small_cme.transitions_.next_states
    gram = small_cme.query_gram(nxt)
    bound = kdrc.Calibrated().bind(small_cme, A)
    need = problem.safe_set.contains(nxt)
    assert 0 < need.sum() < need.size
    bound.worst_case(np.ones((nxt.shape[0], 1)) * 0.5, gram, A, "inf", needed=need)
    store = per_gram(bound, gram)
    kept = store[("weights", A.tobytes(), np.flatnonzero(need).tobytes())]
    assert sum(B.shape[1] for _, part in kept for _, B in part[:1]) == need.sum()


def test_the_tie_break_from_the_explicit_weights_is_the_nominal_recursion(small_cme, monkeypatch):
    # With its explicit weights kept, the set computes the tie-break's nominal Q-values in
    # its own pass over them (float32) instead of the DP's separate nominal backup; the
    # nominal recursion it carries (tiebreak_values) is then the nominal DP's values at
    # every row that continues, to float32 rounding (1e-5 over the stages), and the
    # decisions inside S are those of the DP's own backup.  Without kept weights (the
    # per-stage solve) the DP's backup runs and the recursion is the nominal one exactly.
    from kdrc.ambiguity.calibrated import _BoundCalibrated

    problem = _tcl_problem(6)
    xs = np.linspace(18.8, 22.2, 9)[:, None]
    nominal = kdrc.solve(problem, small_cme, kdrc.Nominal(), points=xs)
    own = kdrc.solve(problem, small_cme, kdrc.Calibrated(), points=xs)
    inside = problem.safe_set.contains(small_cme.transitions_.next_states)
    diff = np.abs(own.tiebreak_values - nominal.sample_values[..., 0])[:, inside]
    assert diff.max() < 1e-5  # float32 weights: to rounding, not bitwise
    np.testing.assert_array_equal(own.tiebreak_values[:, ~inside], 0.0)
    monkeypatch.setattr(_BoundCalibrated, "gives_nominal", False)
    separate = kdrc.solve(problem, small_cme, kdrc.Calibrated(), points=xs)
    np.testing.assert_allclose(separate.tiebreak_values, nominal.sample_values[..., 0], atol=1e-12)
    np.testing.assert_array_equal(own.sample_values, separate.sample_values)
    in_s = problem.safe_set.contains(xs)
    np.testing.assert_array_equal(own.policy_index[..., in_s], separate.policy_index[..., in_s])
    monkeypatch.setattr(_BoundCalibrated, "max_weight_bytes", 0)
    monkeypatch.setattr(_BoundCalibrated, "gives_nominal", True)
    solved = kdrc.solve(problem, small_cme, kdrc.Calibrated(), points=xs)
    np.testing.assert_allclose(solved.tiebreak_values, nominal.sample_values[..., 0], atol=1e-12)


def test_a_nominal_tie_break_needs_the_embedding_when_the_set_cannot_give_it(small_cme):
    from kdrc.control.backup import bellman_step

    problem = _tcl_problem(2)
    xs = np.linspace(19.0, 22.0, 4)[:, None]
    gram = small_cme.query_gram(xs)
    v = np.full((small_cme.transitions_.m, 1), 0.5)
    bound = kdrc.MMDBall((0.1,)).bind(small_cme, problem.action_array)
    with pytest.raises(InputError, match="needs the embedding"):
        bellman_step(
            problem, bound, v, gram, problem.action_array, problem.terms(xs), nominal_next=v[:, 0]
        )
    step = bellman_step(
        problem,
        bound,
        v,
        gram,
        problem.action_array,
        problem.terms(xs),
        nominal_next=v[:, 0],
        cme=small_cme,
    )
    assert step.nominal.shape == (4,)
