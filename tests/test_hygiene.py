"""Numeric hygiene at the data's boundary (issue 15, part 2).

Extreme values, constant columns and actions the data never took are refused
where the data and the problem enter, with one line that names the input; no
numpy warning reaches the terminal.  Every test here runs with warnings turned
into errors, so a RuntimeWarning anywhere in a solve fails it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from kdrc import (
    Box,
    ConditionalMeanEmbedding,
    DataError,
    Delta,
    Gaussian,
    InputError,
    SafetyProblem,
    StateActionKernel,
    Transitions,
    solve,
)
from kdrc.cli.app import app
from kdrc.io.tables import read_transitions

COLS = (["temp"], ["on"], ["temp_next"])
M = 40

PROBLEM = """\
[data]
path = "{data}"
state = ["temp"]
action = ["on"]
next_state = ["temp_next"]

[problem]
type = "safety"
horizon = 3
safe_set = {{ lower = [19.0], upper = [22.0] }}
actions = {actions}

[output]
grid = {{ lower = [18.0], upper = [23.0], points = [7] }}
"""


@pytest.fixture(autouse=True)
def _warnings_are_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def _columns(actions=(0.0, 1.0)):
    """TCL-like data: temperatures in [19, 22], the actions cycled, a small drift."""
    rng = np.random.default_rng(0)
    x = rng.uniform(19.0, 22.0, M)
    a = np.resize(np.asarray(actions, dtype=float), M)
    xn = x + 0.1 * (a - 0.5) + 0.05 * rng.standard_normal(M)
    return x, a, xn


def _csv(path: Path, x, a, xn) -> Path:
    rows = "".join(
        f"{float(u)!r},{float(v)!r},{float(w)!r}\n" for u, v, w in zip(x, a, xn, strict=True)
    )
    path.write_text("temp,on,temp_next\n" + rows)
    return path


def _cli_solve(tmp_path: Path, data: Path, actions: str = "[[0.0], [1.0]]"):
    problem = tmp_path / "problem.toml"
    problem.write_text(PROBLEM.format(data=data.name, actions=actions))
    return CliRunner().invoke(
        app, ["solve", str(problem), "--out", str(tmp_path / "out"), "--quiet"]
    )


def _assert_one_line_error(res, *fragments: str) -> str:
    assert res.exit_code == 1, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in res.output and "Warning" not in res.output, res.output
    for f in fragments:
        assert f in err, (f, err)
    return err


def _edit(which: str, row: int, value: float):
    def make():
        cols = list(_columns())
        cols[which] = cols[which].copy()
        cols[which][row] = value
        return cols

    return make


# ----------------------------------------------------------------- the CLI, each extreme


EXTREMES = {
    # name: (columns, fragments of the one error line)
    "state 1e308": (_edit(0, 5, 1e308), ["line 7", "column 'temp'", "1e+308", "1e+150"]),
    "state -1e160": (_edit(0, 0, -1e160), ["line 2", "column 'temp'", "-1e+160"]),
    "next state 1e308": (_edit(2, 9, 1e308), ["line 11", "column 'temp_next'", "1e+308"]),
    "action 1e308": (_edit(1, 3, 1e308), ["line 5", "column 'on'", "1e+308"]),
    "huge range": (
        lambda: (np.where(np.arange(M) % 2, 1e155, -1e155), *_columns()[1:]),
        ["line 2", "column 'temp'", "-1e+155"],
    ),
    "tiny spread 1e-308": (
        lambda: (lambda x, a, xn: (x * 1e-308, a, xn * 1e-308))(*_columns()),
        ["state column 'temp'", "varies only by", "rescale"],
    ),
    "constant states": (
        lambda: (np.full(M, 20.0), *_columns()[1:]),
        ["state column 'temp' is constant", "every state is 20.0", "drop"],
    ),
    "constant next states": (
        lambda: (*_columns()[:2], np.full(M, 20.0)),
        ["next-state column 'temp_next' is constant", "20.0"],
    ),
}


@pytest.mark.parametrize("case", list(EXTREMES))
def test_cli_refuses_extreme_data_in_one_line_naming_the_input(tmp_path, case):
    make, fragments = EXTREMES[case]
    data = _csv(tmp_path / "d.csv", *make())
    err = _assert_one_line_error(_cli_solve(tmp_path, data), *fragments)
    assert "d.csv" in err
    assert not (tmp_path / "out").exists()


def test_cli_1e308_from_a_real_terminal_prints_no_numpy_warning(tmp_path):
    """The issue's measurement, as a user runs it: a subprocess with warnings shown."""
    _csv(tmp_path / "d.csv", *_edit(0, 5, 1e308)())
    (tmp_path / "problem.toml").write_text(PROBLEM.format(data="d.csv", actions="[[0.0], [1.0]]"))
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(
        [sys.executable, "-W", "default", "-m", "kdrc", "solve", "problem.toml", "--out", "o"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Warning" not in proc.stderr and "Traceback" not in proc.stderr
    assert "line 7, column 'temp'" in lines[0] and "1e+308" in lines[0]


def test_cli_refuses_an_action_the_data_never_took(tmp_path):
    x, a, xn = _columns(actions=(0.0, 2.0))
    data = _csv(tmp_path / "d.csv", x, a, xn)
    # the automatic action kernel is told the problem's actions: 1 is not a data level,
    # so a smooth kernel, whose support count at 1 (half-way between 0 and 2) is 0
    _assert_one_line_error(
        _cli_solve(tmp_path, data),
        "problem action [1.0] is outside the data's support: effective count ",
        "no value is computed from no data",
    )
    # the explicit delta kernel: no transition took 1
    problem = tmp_path / "problem.toml"
    problem.write_text(
        PROBLEM.format(data=data.name, actions="[[0.0], [1.0]]")
        + '\n[kernel]\naction = { type = "delta" }\n'
    )
    res = CliRunner().invoke(app, ["solve", str(problem), "--out", str(tmp_path / "o2"), "-q"])
    _assert_one_line_error(
        res,
        "problem action [1.0] is outside the data's support: effective count 0 < 5",
        "the data's actions are [[0.0], [2.0]]",
    )
    # the same data with the actions they hold solve
    res = _cli_solve(tmp_path, data, actions="[[0.0], [2.0]]")
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("lo, hi", [("1e200", "1e201"), ("-1e308", "1e308")])
def test_cli_output_grid_beyond_the_limit_is_refused(tmp_path, lo, hi):
    # refused by the problem file's schema, before np.linspace could overflow
    _csv(tmp_path / "d.csv", *_columns())
    problem = tmp_path / "problem.toml"
    problem.write_text(
        PROBLEM.format(data="d.csv", actions="[[0.0], [1.0]]").replace(
            "lower = [18.0], upper = [23.0]", f"lower = [{lo}], upper = [{hi}]"
        )
    )
    res = CliRunner().invoke(app, ["solve", str(problem), "--out", str(tmp_path / "o"), "--quiet"])
    _assert_one_line_error(res, "output.grid: lower[0]", "too large in magnitude")


def test_cli_duplicate_transitions_solve_quietly(tmp_path):
    """Exact duplicates are repeated samples: kept, no warning, no refusal."""
    x, a, xn = _columns()
    data = _csv(tmp_path / "d.csv", np.tile(x[:10], 4), np.tile(a[:10], 4), np.tile(xn[:10], 4))
    res = _cli_solve(tmp_path, data)
    assert res.exit_code == 0, res.output
    assert res.stderr == "" and "Warning" not in res.output


# ------------------------------------------------------------------------- the library


def test_transitions_refuse_magnitudes_naming_array_column_and_row():
    x, a, xn = (c[:, None] for c in _columns())
    big = xn.copy()
    big[4, 0] = -3e200
    with pytest.raises(InputError, match=r"next_states column 'temp', row 4 .*-3e\+200"):
        Transitions(x, a, big, ("temp",), ("on",))
    with pytest.raises(InputError, match=r"actions column 'a0', row 0 .*1e\+151"):
        Transitions(x, np.full_like(a, 1e151), xn)
    # at the limit is fine, and a subset with a constant column is not refused here
    Transitions(np.full_like(x, 1e150), a, xn)
    assert Transitions(x, a, xn).subset(np.array([0, 0])).m == 2


def test_read_transitions_npz_names_array_and_row(tmp_path):
    x, a, xn = _columns()
    x[7] = 1e308
    np.savez(tmp_path / "d.npz", temp=x, on=a, temp_next=xn)
    with pytest.raises(DataError, match=r"d\.npz: array 'temp', row 7, column 0: value 1e\+308"):
        read_transitions(tmp_path / "d.npz", *COLS)
    S = np.column_stack([_columns()[0], np.full(M, 3.0)])
    np.savez(tmp_path / "s.npz", x=S, a=a, xn=S + 0.5)
    with pytest.raises(DataError, match=r"state column 'x\[1\]' is constant: every state is 3\.0"):
        read_transitions(tmp_path / "s.npz", ["x"], ["a"], ["xn"])


def _fit(x, a, xn, kernel=None):
    tr = Transitions(x[:, None], a[:, None], xn[:, None], ("temp",), ("on",))
    return ConditionalMeanEmbedding(kernel=kernel, regularization=1e-3).fit(tr)


PROBLEM_01 = SafetyProblem(horizon=3, actions=((0.0,), (1.0,)), safe_set=Box([19.0], [22.0]))


def test_solve_refuses_a_problem_action_the_data_never_took():
    cme = _fit(*_columns(actions=(0.0, 2.0)))
    assert cme.action_summary()["kernel"] == "delta"  # two repeated levels, no hint
    with pytest.raises(InputError) as info:
        solve(PROBLEM_01, cme)
    msg = str(info.value)
    assert msg.startswith(
        "problem action [1.0] is outside the data's support: effective count 0 < 5 "
        "(the delta action kernel counts the transitions that took exactly this action; "
        "the data's actions are [[0.0], [2.0]]); no value is computed from no data: "
    ), msg
    # one action only in the data, two in the problem: the zero-variance action case
    with pytest.raises(InputError, match=r"\[1\.0\] is outside .* \[\[0\.0\]\]\)"):
        solve(PROBLEM_01, _fit(*_columns(actions=(0.0,))))


def test_many_missing_actions_are_counted_and_the_data_actions_truncated():
    cme = _fit(*_columns(actions=tuple(float(v) for v in range(12))), kernel=_DELTA)
    problem = SafetyProblem(horizon=2, actions=((0.5,), (1.0,), (7.5,)), safe_set=Box([19], [22]))
    with pytest.raises(InputError) as info:
        solve(problem, cme)
    msg = str(info.value)
    assert msg.startswith("problem action [0.5] is outside the data's support: effective count 0")
    # 1.0 is a data level, but only 3 of the 40 transitions took it (< 5); 7.5 none
    assert "[9.0], ...] (12)) (and 2 more problem action(s))" in msg


_DELTA = StateActionKernel(Gaussian(50.0), Delta())


@pytest.mark.parametrize("action", [Gaussian(1.0), Delta()])
def test_the_support_check_covers_smooth_and_delta_kernels(action):
    # data at {0, 2}, problem {0, 1}: the smooth kernel's count at 1 is taken at a length
    # scale of at most 0.1 std (here 0.1), so it is e^-50 per transition, not the wide
    # kernel's e^-0.5
    kernel = StateActionKernel(Gaussian(50.0), action)
    with pytest.raises(InputError, match=r"problem action \[1\.0\] is outside the data's"):
        solve(PROBLEM_01, _fit(*_columns(actions=(0.0, 2.0)), kernel=kernel))


def test_the_sum_kernel_is_not_checked():
    # the state kernel weighs every transition in k_X + k_A
    kernel = StateActionKernel(Gaussian(50.0), Delta(), combine="sum")
    result = solve(PROBLEM_01, _fit(*_columns(actions=(0.0, 2.0)), kernel=kernel))
    assert np.all(np.isfinite(result.values))
    assert result.metadata["action_kernel"]["support"]["checked"] is False


def test_solve_refuses_problem_actions_and_points_beyond_the_limit():
    cme = _fit(*_columns())
    big = SafetyProblem(horizon=2, actions=((0.0,), (1e200,)), safe_set=Box([19], [22]))
    with pytest.raises(InputError, match=r"problem actions column 'on', row 1 .*1e\+200"):
        solve(big, cme)
    with pytest.raises(InputError, match=r"output points column 'temp', row 1 .*-2e\+151"):
        solve(PROBLEM_01, cme, points=[[20.0], [-2e151]])
