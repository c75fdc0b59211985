"""Continuous actions (issue 13, part 1): the automatic action kernel, the support check,
action grids, the tcl-power system, and the accuracy against the exact grid DP."""

from __future__ import annotations

import json
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import kdrc
from kdrc import (
    AutoAction,
    Box,
    ConditionalMeanEmbedding,
    Delta,
    Gaussian,
    InputError,
    SafetyProblem,
    StateActionKernel,
    Transitions,
    action_grid,
    solve,
)
from kdrc.cli.app import app
from kdrc.config import parse_config
from kdrc.core.errors import ConfigError
from kdrc.embedding.actions import (
    DEFAULT_ACTION_LENGTH_FACTORS,
    SUPPORT_SCALE,
    action_support,
    choose_action_kernel,
)

S = Box([19.0], [22.0])
LEVELS5 = action_grid([0.0], [1.0], [5])


@pytest.fixture(autouse=True)
def _warnings_are_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def _power_data(m: int, seed: int = 0, actions=None) -> Transitions:
    system = kdrc.SYSTEMS["tcl-power"]()
    return kdrc.sample_transitions(
        system, m, lower=[19], upper=[22], seed=seed, actions=actions, action_names=("power",)
    )


# ------------------------------------------------------------------ the automatic choice


def test_auto_picks_delta_for_a_few_repeated_levels_and_smooth_otherwise():
    auto = AutoAction()
    A2 = np.resize([0.0, 1.0], 100)[:, None]
    assert isinstance(choose_action_kernel(auto, A2).kernel, Delta)
    assert isinstance(choose_action_kernel(auto, A2, np.array([[1.0], [0.0]])).kernel, Delta)
    # the problem's action 0.5 is not a level: smooth, at the candidate length scales
    c = choose_action_kernel(auto, A2, np.array([[0.0], [0.5]]))
    assert isinstance(c.kernel, Gaussian) and "[0.5] is not one of them" in c.rule
    sd = np.std(A2)
    got = [1.0 / np.sqrt(2.0 * k.gamma) for k in c.candidates]
    np.testing.assert_allclose(got, np.array(DEFAULT_ACTION_LENGTH_FACTORS) * sd, rtol=1e-12)
    # many values, or values not repeated: smooth
    many = np.linspace(0, 1, 21)[:, None].repeat(3, axis=0)
    assert isinstance(choose_action_kernel(auto, many).kernel, Gaussian)
    assert isinstance(choose_action_kernel(AutoAction(max_levels=21), many).kernel, Delta)
    single = np.linspace(0, 1, 10)[:, None]
    assert "not repeated" in choose_action_kernel(auto, single).rule
    assert type(choose_action_kernel(AutoAction("matern52"), single).kernel) is kdrc.Matern52


def test_default_embedding_records_its_action_kernel_and_the_loo_choice():
    tr = _power_data(600)
    cme = ConditionalMeanEmbedding(selection_subsample=300).fit(tr)
    assert isinstance(cme.action_kernel_, Gaussian) and cme.kernel_.action is cme.action_kernel_
    sel = cme.selection_
    # the chosen length scale is the argmin of the LOO scores over the candidates
    best = int(np.argmin([min(row) for row in sel.action_scores]))
    assert sel.action_candidates[best] == cme.action_kernel_
    assert cme.action_length_scale_ == pytest.approx(1.0 / np.sqrt(2 * cme.action_kernel_.gamma))
    assert cme.action_rule_.startswith("gaussian: the data's actions take 600 distinct values")
    summary = cme.action_summary()
    assert summary["kernel"] == "gaussian" and summary["length_scale"] == cme.action_length_scale_
    # discrete data: the delta, and nothing else changes (no action candidates scored)
    levels = _power_data(400, actions=[[0.0], [1.0]])
    d = ConditionalMeanEmbedding(selection_subsample=200).fit(levels)
    assert isinstance(d.action_kernel_, Delta) and d.action_length_scale_ is None
    assert d.selection_.action_candidates == () and d.order_ is not None
    # an explicit kernel is kept and said to be given
    g = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(10.0), Gaussian(5.0)), regularization=1e-3, bandwidth=None
    ).fit(tr)
    assert g.action_kernel_ == Gaussian(5.0) and g.action_rule_ == "given: gaussian"


def test_auto_is_only_an_action_kernel():
    tr = _power_data(50)
    with pytest.raises(InputError, match=r"'auto'.* is an action kernel"):
        ConditionalMeanEmbedding(StateActionKernel(AutoAction(), Delta())).fit(tr)
    with pytest.raises(InputError, match="has no Gram matrix"):
        AutoAction().matrix(np.zeros((2, 1)), np.zeros((2, 1)))
    with pytest.raises(InputError, match="smooth must be one of"):
        AutoAction("cubic")
    with pytest.raises(InputError, match="max_levels must be an integer >= 1"):
        AutoAction(max_levels=0)


def test_fitted_state_restores_the_action_kernel_and_values():
    tr = _power_data(300)
    cme = ConditionalMeanEmbedding(selection_subsample=150).fit(tr)
    back = ConditionalMeanEmbedding.from_fitted_state(tr, cme.fitted_state())
    assert back.action_summary() == cme.action_summary()
    assert back.selection_.action_kernel == cme.selection_.action_kernel
    problem = SafetyProblem(3, [[0.2], [0.8]], safe_set=S)
    np.testing.assert_array_equal(
        solve(problem, back, points=[[20.0]]).values, solve(problem, cme, points=[[20.0]]).values
    )


# ------------------------------------------------------------------------ support check


def test_effective_count_and_density_by_hand():
    """An independent computation of n_eff, the local density and the thresholds."""
    rng = np.random.default_rng(3)
    A = rng.uniform(0.0, 1.0, (400, 1))
    ell = 0.3
    kernel = StateActionKernel(Gaussian(1.0), Gaussian.from_length_scale(ell))
    Q = np.array([[0.5], [1.0], [1.2]])
    sup = action_support(kernel, A, Q)

    def ksum(P, h):
        return np.exp(-((P - A.T) ** 2) / (2 * h * h)).sum(axis=1)

    np.testing.assert_allclose(sup.effective_count, ksum(Q, ell), rtol=1e-12)
    h = min(ell, SUPPORT_SCALE * A.std())
    typical = np.median(ksum(A, h))  # all 400 (<= 500)
    np.testing.assert_allclose(sup.density, ksum(Q, h) / typical, rtol=1e-12)
    assert sup.min_count == 5.0 and sup.min_density == 0.1
    # 0.5 inside, 1.0 at the edge (about half the density), 1.2 outside
    assert sup.failing() == [2] and 0.3 < sup.density[1] < 0.7
    # two dimensions: the cap is 0.1^(1/2) std, the density's floor 0.05
    A2 = rng.uniform(0.0, 1.0, (300, 2))
    k2 = StateActionKernel(Gaussian(1.0), Gaussian.from_length_scale((1.0, 1.0)))
    s2 = action_support(k2, A2, np.array([[0.5, 0.5]]))
    np.testing.assert_allclose(s2.length_scale, np.sqrt(0.1) * A2.std(axis=0), rtol=1e-12)
    assert s2.min_density == 0.05
    # a delta: the exact count, no density
    D = np.round(A * 2) / 2
    d = action_support(StateActionKernel(Gaussian(1.0), Delta()), D, Q)
    assert d.effective_count == tuple(np.sum(D == Q.T, axis=0).astype(float))
    assert d.density == () and d.typical is None and d.failing() == [2]


@pytest.mark.parametrize("action, ok", [(0.0, True), (1.0, True), (1.1, False), (-0.3, False)])
def test_solve_refuses_an_action_outside_the_data_naming_count_threshold_and_fix(action, ok):
    tr = _power_data(800)
    cme = ConditionalMeanEmbedding(selection_subsample=200).fit(tr)
    problem = SafetyProblem(2, [[0.5], [action]], safe_set=S)
    if ok:
        r = solve(problem, cme, points=[[20.0]])
        sup = r.metadata["action_kernel"]["support"]
        assert sup["checked"] and min(sup["effective_count"]) >= sup["min_count"]
        assert min(sup["density"]) >= sup["min_density"] == 0.1
        return
    with pytest.raises(InputError) as info:
        solve(problem, cme, points=[[20.0]])
    msg = str(info.value)
    assert msg.startswith(f"problem action [{action}] is outside the data's support: ")
    assert "effective count" in msg and "as dense as at a typical data action" in msg
    assert "choose problem actions among the data's actions" in msg and "\n" not in msg


def test_data_at_0_and_2_say_nothing_about_1_whatever_the_kernel():
    """Data actions {0, 2}, problem actions {0, 1}: refused with the automatic kernel,
    told the problem's actions (a Gaussian; the LOO picks its widest length scale on
    this linear system) or not (a delta), and with explicit delta or Gaussian kernels."""
    tr = _power_data(400)
    A = np.where(np.arange(400) % 2 == 0, 0.0, 2.0)[:, None]
    tr = Transitions(tr.states, A, tr.states + 0.1 * (1 - A))
    problem = SafetyProblem(2, [[0.0], [1.0]], safe_set=S)
    kinds = []
    for cme in (
        ConditionalMeanEmbedding(selection_subsample=200).fit(tr, actions=problem.actions),
        ConditionalMeanEmbedding(selection_subsample=200).fit(tr),
        ConditionalMeanEmbedding(StateActionKernel(Gaussian(50.0), Gaussian(0.1))).fit(tr),
    ):
        kinds.append(cme.action_summary()["kernel"])
        with pytest.raises(InputError, match=r"problem action \[1\.0\] is outside the data's"):
            solve(problem, cme)
    assert kinds == ["gaussian", "delta", "gaussian"]


def test_close_levels_interpolate_with_the_problem_s_actions():
    """11 levels 0, 0.1, ..., 1 and the problem's 0.25: a smooth kernel whose support
    count at 0.25 is high (the levels are 0.05 away); the value is finite, in [0, 1]."""
    levels = [[v] for v in np.linspace(0, 1, 11)]
    tr = _power_data(1100, actions=levels)
    problem = SafetyProblem(4, [[0.0], [0.25], [1.0]], safe_set=S)
    cme = ConditionalMeanEmbedding(selection_subsample=300).fit(tr, actions=problem.actions)
    assert cme.action_summary()["kernel"] == "gaussian"
    r = solve(problem, cme, points=[[20.0], [21.0]])
    assert np.all((r.values >= 0) & (r.values <= 1))


def test_two_dimensional_actions():
    """A 2-D action (two heaters): smooth kernel with one length scale per dimension, an
    action grid solves, a corner far outside the data is refused."""
    rng = np.random.default_rng(1)
    m = 700
    X = rng.uniform(19, 22, (m, 1))
    A = rng.uniform(0, 1, (m, 2)) * [1.0, 2.0]
    Xn = 0.98 * X + 0.02 * (32 - 9.8 * A[:, :1] - 4.9 * A[:, 1:]) + rng.normal(0, 0.1, (m, 1))
    tr = Transitions(X, A, Xn)
    cme = ConditionalMeanEmbedding(selection_subsample=300).fit(tr)
    ls = cme.action_length_scale_
    assert isinstance(ls, tuple) and len(ls) == 2 and ls[1] > ls[0]  # scales with the std
    grid = action_grid([0.0, 0.0], [1.0, 2.0], [3, 2])
    r = solve(SafetyProblem(3, grid, safe_set=S), cme, points=[[20.0]])
    assert (
        r.values.shape == (1, 4, 1)
        and len(r.metadata["action_kernel"]["support"]["effective_count"]) == 6
    )
    with pytest.raises(InputError, match=r"problem action \[1\.5, 2\.0\] is outside"):
        solve(SafetyProblem(3, [[0.5, 1.0], [1.5, 2.0]], safe_set=S), cme)


# ------------------------------------------------------------------------- action grids


def test_action_grid_values_and_order():
    assert action_grid([0.0], [1.0], 5) == LEVELS5 == ((0.0,), (0.25,), (0.5,), (0.75,), (1.0,))
    g = np.array(action_grid([0, -1], [1, 1], [2, 3]))
    np.testing.assert_array_equal(g, [[0, -1], [0, 0], [0, 1], [1, -1], [1, 0], [1, 1]])
    assert action_grid([0.5], [0.5], [1]) == ((0.5,),)


@pytest.mark.parametrize(
    "lower, upper, points, match",
    [
        ([1.0], [0.0], [3], r"lower\[0\] = 1 must be < upper\[0\] = 0"),
        ([0.0], [0.0], [3], r"equal bounds need points = 1"),
        ([0.0], [1.0], [0], r"points\[0\] must be an integer >= 1, got 0"),
        ([0.0], [1.0], [2.5], r"points\[0\] must be an integer >= 1, got 2\.5"),
        ([0.0], [1.0], [True], r"points\[0\] must be an integer"),
        ([0.0, 0.0], [1.0], [3], r"lower has 2 entries, upper 1"),
        ([0.0, 0.0], [1.0, 1.0], [3, 3, 3], r"points has 3 entries, lower and upper 2"),
        ([0.0], [float("inf")], [3], r"upper\[0\] must be finite"),
        ([], [], [3], r"lower must be a non-empty list"),
        ([0.0] * 2, [1.0] * 2, [1000, 1000], r"1000 × 1000 = 1000000 actions; at most"),
    ],
)
def test_action_grid_refuses_bad_boxes(lower, upper, points, match):
    with pytest.raises(InputError, match=match):
        action_grid(lower, upper, points)


PROBLEM = """\
[data]
path = "d.csv"
state = ["temp"]
action = {action}

[problem]
type = "safety"
horizon = 3
safe_set = {{ lower = [19.0], upper = [22.0] }}
actions = {actions}
"""


def _config(actions: str, action: str = '["power"]', extra: str = ""):
    text = PROBLEM.format(actions=actions, action=action) + extra
    return parse_config(tomllib.loads(text), source="p.toml")


def test_problem_file_action_grid():
    cfg = _config("{ lower = [0.0], upper = [1.0], points = [5] }")
    assert cfg.problem.actions == LEVELS5
    assert cfg.build_problem().actions == LEVELS5
    two = _config("{ lower = [0, 0], upper = [1, 2], points = 2 }", '["u", "v"]')
    assert two.problem.actions == action_grid([0, 0], [1, 2], [2, 2])
    auto = _config("[[0.0]]", extra='[kernel]\naction = { type = "auto", smooth = "matern32" }\n')
    assert auto.build_kernel(_power_data(20)).action == AutoAction("matern32")


@pytest.mark.parametrize(
    "actions, action, match",
    [
        (
            "{ lower = [1.0], upper = [0.0], points = [5] }",
            '["power"]',
            r"problem\.actions.*lower\[0\] = 1 must be < upper",
        ),
        (
            "{ lower = [0.0], upper = [1.0], points = [0] }",
            '["power"]',
            r"points\[0\] must be an integer >= 1",
        ),
        (
            "{ lower = [0.0], upper = [1.0], points = [1.5] }",
            '["power"]',
            r"points\[0\] must be an integer",
        ),
        ("{ lower = [0.0], upper = [1.0] }", '["power"]', r"problem\.actions\.points.*missing"),
        (
            "{ lower = [0.0], upper = [1.0], points = 3, step = 1 }",
            '["power"]',
            r"unknown key 'problem\.actions\.step'",
        ),
        (
            "{ lower = [0.0, 0.0], upper = [1.0, 1.0], points = 3 }",
            '["power"]',
            r"problem\.actions\[0\].*has length 2, but data\.action names 1",
        ),
        (
            "{ lower = [0.0], upper = [1.0, 2.0], points = 3 }",
            '["power"]',
            r"lower has 1 entries, upper 2",
        ),
        ('"grid"', '["power"]', r"expected a non-empty list of actions .* or a grid"),
    ],
)
def test_problem_file_action_grid_errors_name_the_key(actions, action, match):
    with pytest.raises(ConfigError, match=match) as info:
        _config(actions, action)
    assert "\n" not in str(info.value)


def test_auto_state_kernel_is_refused_by_the_problem_file():
    cfg = _config("[[0.0]]", extra='[kernel]\nstate = { type = "auto" }\n')
    with pytest.raises(ConfigError, match=r"kernel\.state: 'auto' is an action kernel"):
        cfg.build_kernel(_power_data(20))


# ------------------------------------------------------------------------ the system


def test_power_tcl_is_a_validated_continuous_system():
    system = kdrc.SYSTEMS["tcl-power"]()
    assert isinstance(system, kdrc.PowerTCL) and system.actions == LEVELS5
    tr = kdrc.sample_transitions(system, 500, lower=[19], upper=[22], seed=4)
    assert len(np.unique(tr.actions)) == 500 and 0 <= tr.actions.min() < tr.actions.max() <= 1
    # the TCL's drift with the power fraction
    tcl = kdrc.TCL()
    np.testing.assert_allclose(
        system.mean_next(tr.states, tr.actions), tcl.mean_next(tr.states, tr.actions)
    )
    with pytest.raises(InputError, match=r"tcl-power: action row 1 is \[1\.5\]"):
        system.step([[20.0], [20.0]], [[0.5], [1.5]], 0)
    with pytest.raises(InputError, match=r"actions must lie in \[0, 1\]"):
        kdrc.SYSTEMS["tcl-power"](actions=((0.0,), (2.0,)))
    # a finite set on request, and an explicit box
    assert len(np.unique(_power_data(50, actions=[[0.0], [1.0]]).actions)) == 2
    with pytest.raises(InputError, match="not both"):
        kdrc.sample_transitions(
            system, 5, lower=[19], upper=[22], actions=[[0]], action_box=([0], [1])
        )
    with pytest.raises(InputError, match="finite lower < upper"):
        kdrc.sample_transitions(system, 5, lower=[19], upper=[22], action_box=([1], [0]))


# ------------------------------------------------------------------------ accuracy


def test_defaults_match_the_exact_grid_dp_with_continuous_power():
    """The defaults on continuous power data against the grid DP of the exact model.

    Reduced size (m = 1500, LOO subsample 500; the issue's target, m = 7000, is
    measured by benchmarks/continuous_actions.py).  The tolerance is the issue's 0.03:
    at this size the MAE over S measured 0.009–0.020 on data seeds 0–7 (seed 0: 0.018);
    a zero value function (the old silent failure) is off by about 0.9.
    """
    system = kdrc.SYSTEMS["tcl-power"]()
    problem = SafetyProblem(horizon=18, actions=LEVELS5, safe_set=S)
    grid = np.linspace(18.0, 23.0, 35)[:, None]
    inside = S.contains(grid)
    truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=1000).value(grid)
    tr = kdrc.sample_transitions(system, 1500, lower=[19], upper=[22], seed=0)
    cme = ConditionalMeanEmbedding(selection_subsample=500).fit(tr, actions=problem.actions)
    v = solve(problem, cme, points=grid).values[0, 0]
    assert cme.action_summary()["kernel"] == "gaussian"
    assert np.mean(np.abs(v - truth)[inside]) <= 0.03


# ------------------------------------------------------------------------- the CLI


def _write_csv(path: Path, tr: Transitions) -> None:
    rows = np.column_stack([tr.states, tr.actions, tr.next_states])
    path.write_text(
        "temp,power,temp_next\n" + "".join(",".join(repr(float(v)) for v in r) + "\n" for r in rows)
    )


def test_cli_solves_a_csv_with_a_continuous_action_column(tmp_path):
    _write_csv(tmp_path / "d.csv", _power_data(400, seed=2))
    (tmp_path / "p.toml").write_text(
        PROBLEM.format(actions="{ lower = [0.0], upper = [1.0], points = [3] }", action='"power"')
        + "[embedding]\nselection_subsample = 200\n"
    )
    res = CliRunner().invoke(
        app, ["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "o"), "-q"]
    )
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "o" / "metadata.json").read_text())
    ak = meta["action_kernel"]
    assert ak["kernel"] == "gaussian" and ak["length_scale"] > 0 and ak["support"]["checked"]
    result = kdrc.load_result(tmp_path / "o")
    assert np.ptp(result.values) > 0.5  # not the all-zero answer
    resolved = (tmp_path / "o" / "problem.toml").read_text()
    assert '[kernel.action]\ntype = "gaussian"' in resolved


def test_cli_action_outside_the_support_is_one_line_and_exit_1(tmp_path):
    _write_csv(tmp_path / "d.csv", _power_data(300, seed=2))
    (tmp_path / "p.toml").write_text(
        PROBLEM.format(actions="[[0.0], [1.5]]", action='"power"')
        + "[embedding]\nselection_subsample = 200\n"
    )
    res = CliRunner().invoke(
        app, ["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "o"), "-q"]
    )
    assert res.exit_code == 1, res.output
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in res.output, res.output
    assert (
        err.startswith("kdrc: error: ")
        and "problem action [1.5] is outside the data's support" in err
    )
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------- properties


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    st.lists(
        st.tuples(
            st.floats(-100, 100), st.floats(0.01, 50), st.integers(1, 4)
        ),  # lower, width, points
        min_size=1,
        max_size=3,
    )
)
def test_action_grid_is_the_tensor_grid_of_the_box(dims):
    lower = [lo for lo, _, _ in dims]
    upper = [lo + w for lo, w, _ in dims]
    points = [k for _, _, k in dims]
    g = np.array(action_grid(lower, upper, points))
    assert g.shape == (int(np.prod(points)), len(dims))
    assert len({tuple(r) for r in g.tolist()}) == g.shape[0]
    for d, (lo, hi, k) in enumerate(zip(lower, upper, points, strict=True)):
        assert np.all(g[:, d] >= lo) and np.all(g[:, d] <= hi)
        assert g[:, d].min() == lo and (k == 1 or g[:, d].max() == hi)
        assert len(np.unique(g[:, d])) == k


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.integers(0, 10_000), st.floats(0.05, 10.0), st.floats(-5.0, 5.0))
def test_support_accepts_the_interior_and_refuses_beyond_the_data(seed, width, shift):
    """Dense 1-D data (m = 400, uniform on [shift, shift + width]): actions in the middle
    80 % pass and one 0.5 std beyond either end fails, for a kernel as wide as the data
    or ten times wider (the capped density decides).  A kernel of 0.01 std holds about 3
    transitions (400 × 0.01 × 0.29 × 2.5), near the floor of 5, so only its refusal
    beyond the data is asserted."""
    rng = np.random.default_rng(seed)
    A = shift + width * rng.uniform(0, 1, (400, 1))
    sd = float(A.std())
    inside = shift + width * np.linspace(0.1, 0.9, 9)[:, None]
    outside = np.array([[A.min() - 0.5 * sd], [A.max() + 0.5 * sd]])
    for ell, inside_ok in ((0.01 * sd, False), (sd, True), (10 * sd, True)):
        kernel = StateActionKernel(Gaussian(1.0), Gaussian.from_length_scale(ell))
        if inside_ok:
            assert action_support(kernel, A, inside).failing() == []
        assert action_support(kernel, A, outside).failing() == [0, 1]
