"""The ambiguity sets inside the DP: orderings that must hold, and bad input."""

import json

import numpy as np
import pytest
from scipy import stats

import kdrc
from kdrc import (
    TCL,
    Box,
    ConditionalMeanEmbedding,
    Delta,
    Gaussian,
    MMDBall,
    Nominal,
    SafetyProblem,
    StateActionKernel,
    sample_transitions,
    solve,
)
from kdrc.ambiguity import AMBIGUITY_SETS, MMDSupport, Moment
from kdrc.core.errors import InputError, ShapeError

GRID = np.linspace(19.0, 22.0, 7)[:, None]
PROBLEM = SafetyProblem(horizon=2, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
# the exact support solver costs milliseconds per query: keep the instance small
RADII = (0.0, 0.1)


@pytest.fixture(scope="module")
def cme():
    tr = sample_transitions(TCL(noise=stats.norm(0, 0.4)), 120, lower=[19], upper=[22], seed=2)
    return ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)


@pytest.fixture(scope="module")
def support_result(cme):
    return solve(PROBLEM, cme, MMDSupport(RADII, tol=1e-5), points=GRID)


def test_registered_by_name():
    assert AMBIGUITY_SETS["mmd-support"] is MMDSupport and AMBIGUITY_SETS["moment"] is Moment


def test_support_ball_is_never_below_the_rkhs_ball_relaxation(cme, support_result):
    """A set of genuine distributions inside the RKHS ball: its infimum is larger."""
    ball = solve(PROBLEM, cme, MMDBall(RADII), points=GRID)
    assert np.all(support_result.values[1:] >= ball.values[1:] - 1e-6)
    assert np.all((support_result.values >= 0) & (support_result.values <= 1))


def test_support_values_nonincreasing_in_radius(support_result):
    assert np.all(np.diff(support_result.values[:, 0], axis=0) <= 1e-6)


def test_support_certificates_are_reported(support_result):
    diag = support_result.diagnostics
    assert diag["solved"] > 0 and 0 <= diag["max_gap"] < 1e-3


def test_custom_support_equal_to_the_next_states_is_close_and_conservative(cme, support_result):
    """A user grid represents the centre ψ̂ on the grid by least squares and enlarges the
    ball by the residual, so its values are lower (conservative) and close."""
    grid_support = MMDSupport(RADII, support=cme.transitions_.next_states, tol=1e-5)
    res = solve(PROBLEM, cme, grid_support, points=GRID)
    assert res.support_values is not None
    assert np.all(res.values <= support_result.values + 1e-4)
    np.testing.assert_allclose(res.values, support_result.values, atol=0.03)


def test_support_grid_of_wrong_dimension(cme):
    with pytest.raises(ShapeError, match="support grid has dimension 2"):
        solve(PROBLEM, cme, MMDSupport((0.1,), support=np.zeros((5, 2))), points=GRID)


def test_moment_set_orderings(cme):
    nominal = solve(PROBLEM, cme, Nominal(), points=GRID).values[0, 0]
    small = solve(PROBLEM, cme, Moment(0.05, 1.2), points=GRID).values[0, 0]
    large = solve(PROBLEM, cme, Moment(0.2, 2.0), points=GRID).values[0, 0]
    assert np.all((large >= 0) & (large <= 1))
    assert np.all(large <= small + 1e-9)  # a larger set has a smaller infimum
    assert np.mean(small) <= np.mean(nominal) + 1e-9


def test_moment_from_a_known_system(cme):
    res = solve(PROBLEM, cme, Moment(0.1, 1.5, source="system", system="tcl"), points=GRID)
    assert np.all((res.values >= 0) & (res.values <= 1))


def test_moment_bad_input():
    with pytest.raises(InputError, match="b must be >= 0"):
        Moment(b=-0.1)
    with pytest.raises(InputError, match="c must be >= 1"):
        Moment(c=0.9)
    with pytest.raises(InputError, match="known additive noise law"):
        Moment(source="system")
    with pytest.raises(InputError, match="unknown system"):
        Moment(source="system", system="pendulum")


def test_saved_results_with_the_new_sets_load_equal(cme, tmp_path):
    for amb in (MMDSupport((0.05,), tol=1e-4), Moment(0.1, 1.5), MMDBall("auto", replicates=5)):
        res = solve(PROBLEM, cme, amb, points=GRID)
        out = tmp_path / amb.name
        res.save(out)
        back = kdrc.load_result(out)
        assert back == res
        np.testing.assert_allclose(back.value(GRID, 0), res.value(GRID, 0), atol=1e-9)


def test_path_and_exact_support_solvers_agree_in_the_dp(cme, support_result):
    """Both are certified lower bounds within tol of the same optimum at every step, so over
    2 stages they agree to a few tol; the exact one solves every needed row."""
    exact = solve(PROBLEM, cme, MMDSupport(RADII, tol=1e-5, solver="exact"), points=GRID)
    np.testing.assert_allclose(support_result.values, exact.values, atol=5e-5)
    assert support_result.diagnostics["exact_solves"] > 0


def test_support_reports_both_bounds_of_each_step_when_asked(cme, tmp_path):
    res = solve(PROBLEM, cme, MMDSupport(RADII, tol=1e-4, report_bounds=True), points=GRID)
    bb = res.bounds
    upper = bb.step
    assert bb.side == "upper" and upper.shape == res.values.shape
    gap = upper - res.values
    assert np.all(gap >= -1e-12)  # the primal side of each step is above its value
    assert np.all(gap <= 1e-4 + 1e-9)  # ... by at most tol (range of the values <= 1)
    assert np.all(gap[:, -1] == 0)  # terminal stage: no worst case
    res.save(tmp_path / "r")
    back = kdrc.load_result(tmp_path / "r")
    assert back.bounds == bb  # typed record, saved in result.npz
    meta = json.loads((tmp_path / "r" / "metadata.json").read_text())
    np.testing.assert_allclose(np.asarray(meta["bellman_bounds"]["values"]), upper)
    plain = solve(PROBLEM, cme, MMDSupport(RADII, tol=1e-4), points=GRID)
    assert plain.bounds is None


@pytest.mark.parametrize("kind", ["safety", "cost"])
def test_support_value_bounds_bracket_the_exact_robust_value(cme, kind):
    """The DP-level bracket: values <= exact robust value <= value_bounds (safety; the
    reverse for cost), against the per-query solver at tol 1e-8 (whose own values are
    within 4e-8 of the exact value over 4 stages). At tol 1e-3 the bracket is not
    trivially tight, and it widens backwards by at most one step's gap per stage."""
    from kdrc.core.problems import CostProblem

    if kind == "safety":
        problem = SafetyProblem(horizon=4, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
    else:
        problem = CostProblem(
            horizon=4,
            actions=[[0.0], [1.0]],
            stage_cost=lambda x, a: (x[:, 0] - 20.5) ** 2 + 0.1 * a[:, 0],
        )
    radii = (0.1,)
    res = solve(problem, cme, MMDSupport(radii, tol=1e-3, report_bounds=True), points=GRID)
    ref = solve(problem, cme, MMDSupport(radii, tol=1e-8, solver="exact"), points=GRID)
    other = res.bounds.value
    sup_gap = res.bounds.sup_gap
    assert other.shape == res.values.shape and sup_gap.shape == (1, 5)
    scale = 1.0 if kind == "safety" else float(np.abs(ref.values).max())
    slack = 1e-7 * scale
    if kind == "safety":
        assert res.bounds.side == "upper"
        assert np.all(res.values <= ref.values + slack)
        assert np.all(ref.values <= other + slack)
    else:
        assert res.bounds.side == "lower"
        assert np.all(res.values >= ref.values - slack)
        assert np.all(ref.values >= other - slack)
    width = np.abs(other - res.values)
    assert width.max() > 0  # a real bracket at this tolerance
    assert np.all(np.diff(sup_gap[0]) <= 1e-12)  # sup_gap grows backwards in time
    assert sup_gap[0, -1] == 0.0
    # each step adds at most tol x the range of that step's values (as a bound)
    # (plus as much again where a tie within that gap went to the nominal best action)
    assert sup_gap[0, 0] <= 2 * 4 * 1e-3 * float(np.ptp(res.sample_values)) + 1e-12


def test_support_solver_name_and_report_flag_are_checked():
    with pytest.raises(InputError, match="solver must be 'path' or 'exact'"):
        MMDSupport(RADII, solver="fast")
    with pytest.raises(InputError, match="report_bounds must be true or false"):
        MMDSupport(RADII, report_bounds="yes")


def test_support_paths_in_worker_processes_give_the_in_process_values(cme, monkeypatch):
    """Each action's path in its own process: the same calls on the same arrays, so the same
    values (only BLAS threading could change round-off, and these arrays are small)."""
    import kdrc.ambiguity.mmd_support as amb

    problem = SafetyProblem(horizon=3, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
    serial = solve(problem, cme, MMDSupport(RADII, tol=1e-5, workers=1), points=GRID)
    monkeypatch.setattr(amb, "PARALLEL_MIN_SIZE", 1)  # "auto" takes processes even here
    monkeypatch.setattr(amb, "usable_cpus", lambda: 2)
    monkeypatch.setattr(amb, "blas_threads", lambda: 2)
    started = []
    real = amb.PathWorkers

    def counted(n, *a, **kw):
        started.append(n)
        return real(n, *a, **kw)

    monkeypatch.setattr(amb, "PathWorkers", counted)
    par = solve(problem, cme, MMDSupport(RADII, tol=1e-5), points=GRID)
    assert started == [2]
    np.testing.assert_allclose(par.values, serial.values, rtol=0, atol=1e-12)
    assert par.diagnostics == serial.diagnostics
    assert par.bound._processes == {}  # stopped when the solve ended
    x = GRID[:3] + 0.01
    for a, b in zip(par.evaluate(x), serial.evaluate(x), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert started == [2, 2] and par.bound._processes == {}


def test_support_workers_auto_stays_in_process_for_small_paths(cme, monkeypatch):
    from threadpoolctl import threadpool_limits

    import kdrc.ambiguity.mmd_support as amb

    bound = MMDSupport(RADII).bind(cme)
    assert bound._pool(2, cme.m) is None  # 120 × 120 entries: not worth a process
    assert MMDSupport(RADII, workers=4).bind(cme)._pool(1, cme.m) is None  # one action
    monkeypatch.setattr(amb, "PARALLEL_MIN_SIZE", 1)
    monkeypatch.setattr(amb, "usable_cpus", lambda: 2)
    with threadpool_limits(1):  # a budget of one BLAS thread (e.g. a dask task): no processes
        assert bound._pool(2, cme.m) is None
    monkeypatch.setattr(amb, "blas_threads", lambda: 2)
    pool = bound._pool(2, cme.m)
    assert pool is not None and pool.n == 2 and pool.alive
    bound.release()
    assert not pool.alive and bound._processes == {}


def test_support_workers_that_cannot_start(cme, monkeypatch):
    """'auto' falls back to this process (one warning); an explicit count is an error."""
    import kdrc.ambiguity.mmd_support as amb
    import kdrc.solvers.path_workers as pw
    from kdrc.core.errors import NumericalError

    monkeypatch.setattr(amb, "PARALLEL_MIN_SIZE", 1)
    monkeypatch.setattr(amb, "usable_cpus", lambda: 2)
    monkeypatch.setattr(amb, "blas_threads", lambda: 2)
    monkeypatch.setattr(pw.sys, "executable", "/nonexistent/python")
    problem = SafetyProblem(horizon=2, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
    with pytest.warns(RuntimeWarning, match="could not start the path worker processes"):
        res = solve(problem, cme, MMDSupport(RADII, tol=1e-5), points=GRID)
    monkeypatch.undo()
    ref = solve(problem, cme, MMDSupport(RADII, tol=1e-5, workers=1), points=GRID)
    np.testing.assert_allclose(res.values, ref.values, rtol=0, atol=1e-12)
    monkeypatch.setattr(pw.sys, "executable", "/nonexistent/python")
    with pytest.raises(NumericalError, match="could not start the path worker processes"):
        solve(problem, cme, MMDSupport(RADII, tol=1e-5, workers=2), points=GRID)


@pytest.mark.parametrize("workers", [0, -2, 1.5, True, "many"])
def test_support_workers_are_checked(workers):
    with pytest.raises(InputError, match="workers must be 'auto' or an integer >= 1"):
        MMDSupport(RADII, workers=workers)
