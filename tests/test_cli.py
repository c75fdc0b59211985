"""End-to-end tests of the ``kdrc`` command: simulate, solve, validate, reproduce, bad input."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli_issue_problem_file import EXAMPLE
from conftest import assert_fails
from kdrc import InputError, load_result, read_transitions
from kdrc.cli.app import app
from kdrc.reference.systems import SYSTEMS

# The problem file of the issue, verbatim.


runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A folder with 300 simulated TCL transitions and the issue's problem file."""
    d = tmp_path_factory.mktemp("cli")
    res = run("simulate", "tcl", "--samples", 300, "--seed", 1, "--out", d / "tcl.csv")
    assert res.exit_code == 0, res.output
    (d / "problem.toml").write_text(EXAMPLE)
    return d


@pytest.fixture(scope="module")
def solved(work):
    out = work / "result"
    res = run("solve", work / "problem.toml", "--out", out)
    assert res.exit_code == 0, res.output
    return out, res


def _problem(work, name: str, edit=None, text: str | None = None):
    """Write a variant of the example problem file next to the data."""
    doc = text if text is not None else EXAMPLE
    if edit is not None:
        doc = edit(doc)
    p = work / name
    p.write_text(doc)
    return p


# ------------------------------------------------------------------- simulate


def test_simulate_writes_a_seeded_csv(work, tmp_path):
    tr = read_transitions(work / "tcl.csv", ["temp"], ["on"], ["temp_next"])
    assert tr.m == 300
    assert np.all((tr.states >= 19.0) & (tr.states <= 22.0))
    assert set(np.unique(tr.actions)) == {0.0, 1.0}
    assert (
        run("simulate", "tcl", "-n", 300, "--seed", 1, "--out", tmp_path / "b.csv").exit_code == 0
    )
    assert (tmp_path / "b.csv").read_bytes() == (work / "tcl.csv").read_bytes()
    res = run("simulate", "tcl", "-n", 50, "--noise-sd", 0.1, "--out", tmp_path / "n.csv", "-q")
    assert res.exit_code == 0 and res.output == ""
    tn = read_transitions(tmp_path / "n.csv", ["temp"], ["on"], ["temp_next"])
    assert tn.m == 50


def test_simulate_refuses_to_overwrite(work, tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("mine")
    assert_fails(run("simulate", "tcl", "--out", p), "x.csv", "exists", "--force")
    assert p.read_text() == "mine"
    assert run("simulate", "tcl", "-n", 5, "--out", p, "--force", "-q").exit_code == 0
    assert_fails(run("simulate", "tcl", "--out", p, "--force", "--noise-sd", "-1"), "--noise-sd")


def test_simulate_unknown_system_is_a_usage_error(tmp_path):
    res = run("simulate", "pendulum", "--out", tmp_path / "x.csv")
    assert res.exit_code == 2 and "Traceback" not in res.output


# ---------------------------------------------------------------------- solve


def test_solve_writes_everything(solved, work):
    out, res = solved
    for f in (
        "values.csv",
        "result.npz",
        "problem.toml",
        "metadata.json",
        "value_function.png",
        "policy.png",
        "manifest.json",
    ):
        assert (out / f).is_file(), f
    assert "values at stage 0" in res.stdout
    lines = (out / "values.csv").read_text().splitlines()
    assert lines[0] == "radius,stage,temp,value,on"
    assert len(lines) == 1 + 3 * 19 * 35
    resolved = tomllib.loads((out / "problem.toml").read_text())
    assert isinstance(resolved["embedding"]["regularization"], float)
    assert resolved["data"]["path"] == "../tcl.csv"
    meta = json.loads((out / "metadata.json").read_text())
    for key in ("kdrc_version", "created", "seed", "data_sha256", "run_seconds", "command"):
        assert key in meta, key
    import hashlib

    assert meta["data_sha256"] == hashlib.sha256((work / "tcl.csv").read_bytes()).hexdigest()
    r = load_result(out)
    assert r.values.shape == (3, 19, 35)
    assert r.policy(0, np.array([[20.0], [21.5]])).shape == (2, 1)
    # the resolved problem file solves again to the same values
    again = run("solve", out / "problem.toml", "--out", work / "again", "-q")
    assert again.exit_code == 0 and again.output == ""
    assert load_result(work / "again") == r


def test_solve_refuses_non_empty_folder_and_deletes_nothing(solved, work):
    out, _ = solved
    (out / "mine.txt").write_text("keep me")
    before = sorted(p.name for p in out.iterdir())
    assert_fails(
        run("solve", work / "problem.toml", "--out", out), str(out), "not empty", "--force"
    )
    assert sorted(p.name for p in out.iterdir()) == before
    res = run("solve", work / "problem.toml", "--out", out, "--force", "-q")
    assert res.exit_code == 0, res.output
    assert (out / "mine.txt").read_text() == "keep me"
    load_result(out)


def test_solve_unwritable_output(work):
    blocker = work / "a-file"
    blocker.write_text("")
    assert_fails(run("solve", work / "problem.toml", "--out", blocker / "out"), "a-file")
    assert_fails(run("solve", work / "problem.toml", "--out", blocker), "not a folder")


CSV_HEADER = "temp,on,temp_next\n"


@pytest.mark.parametrize(
    ("rows", "fragments"),
    [
        ("20.0,0,20.2\n21.0,1,nan\n", ["bad.csv", "line 3", "'temp_next'", "non-finite"]),
        ("20.0,0,20.2\n21.0,off,20.5\n", ["bad.csv", "line 3", "'on'", "not a number"]),
        ("20.0,0,20.2\n21.0,1\n", ["bad.csv", "line 3", "ragged"]),
    ],
)
def test_solve_bad_csv(work, tmp_path, rows, fragments):
    (tmp_path / "bad.csv").write_text(CSV_HEADER + rows)
    p = _problem(tmp_path, "p.toml", lambda t: t.replace('"tcl.csv"', '"bad.csv"'))
    assert_fails(run("solve", p, "--out", tmp_path / "out"), *fragments)
    assert not (tmp_path / "out").exists()


def test_solve_missing_column(tmp_path):
    (tmp_path / "bad.csv").write_text("temp,action,temp_next\n20,0,20\n")
    p = _problem(tmp_path, "p.toml", lambda t: t.replace('"tcl.csv"', '"bad.csv"'))
    assert_fails(run("solve", p, "--out", tmp_path / "o"), "bad.csv", "no column named 'on'")


def test_solve_missing_data_file(tmp_path):
    p = _problem(tmp_path, "p.toml", lambda t: t.replace('"tcl.csv"', '"none.csv"'))
    assert_fails(run("solve", p, "--out", tmp_path / "o"), "none.csv", "does not exist")


def test_solve_missing_problem_file(tmp_path):
    assert_fails(run("solve", tmp_path / "none.toml", "--out", tmp_path / "o"), "none.toml")


@pytest.mark.parametrize(
    ("old", "new", "fragments"),
    [
        ("horizon = 18", "horizon = 18\nhorizn = 3", ["unknown key 'problem.horizn'", "horizon"]),
        ("[output]", "[outputs]", ["unknown key 'outputs'", "allowed"]),
        ("horizon = 18", 'horizon = "18"', ["problem.horizon", "integer", "string"]),
        ("gamma = 100.0", 'gamma = "wide"', ["kernel.state.gamma", "number"]),
        (
            "safe_set = { lower = [19.0], upper = [22.0] }",
            "safe_set = { lower = [19.0, 0.0], upper = [22.0, 1.0] }",
            ["problem.safe_set.lower", "dimension 2", "data.state", "1 column"],
        ),
        (
            "lower = [18.0], upper",
            "lower = [18.0, 0.0], upper",
            ["output.grid.lower", "dimension 2"],
        ),
        (
            "safe_set = { lower = [19.0], upper = [22.0] }",
            "safe_set = { lower = [22.0], upper = [19.0] }",
            ["problem.safe_set", "empty"],
        ),
        ("[[0.0], [1.0]]", "[[0.0], [1.0, 1.0]]", ["problem.actions[1]", "length 2"]),
        ("[0.0, 0.01, 0.05]", "[0.0, -0.01]", ["ambiguity.radii[1]", ">= 0"]),
        ('type = "mmd-ball"', 'type = "wasserstein"', ["ambiguity.type", "'mmd-ball'"]),
        ("[data]", "[data", ["invalid TOML"]),
    ],
)
def test_solve_bad_problem_file(work, old, new, fragments):
    assert old in EXAMPLE
    p = _problem(work, "bad.toml", lambda t: t.replace(old, new, 1))
    err = assert_fails(run("solve", p, "--out", work / "never"), "bad.toml", *fragments)
    assert err.startswith("kdrc: error:")
    assert not (work / "never").exists()


def test_solve_state_dimension_of_the_data(tmp_path):
    S = np.random.default_rng(0).uniform(19, 22, (20, 2))
    np.savez(tmp_path / "d.npz", temp=S, on=np.zeros(20), temp_next=S)
    p = _problem(tmp_path, "p.toml", lambda t: t.replace('"tcl.csv"', '"d.npz"'))
    assert_fails(run("solve", p, "--out", tmp_path / "o"), "d.npz", "dimension 2", "dimension 1")


def test_solve_npz_data(work, tmp_path):
    tr = read_transitions(work / "tcl.csv", ["temp"], ["on"], ["temp_next"])
    np.savez(
        tmp_path / "d.npz", temp=tr.states[:, 0], on=tr.actions[:, 0], temp_next=tr.next_states
    )
    p = _problem(
        tmp_path,
        "p.toml",
        lambda t: t.replace('"tcl.csv"', '"d.npz"').replace("[0.0, 0.01, 0.05]", "[0.0]"),
    )
    res = run("solve", p, "--out", tmp_path / "o", "-q")
    assert res.exit_code == 0, res.output
    assert load_result(tmp_path / "o").radii == (0.0,)


def test_solve_cost_problem(work, tmp_path):
    text = EXAMPLE.replace(
        """type = "safety"                  # or "cost"
horizon = 18                     # transitions: states x_0..x_18 must stay in the safe set
safe_set = { lower = [19.0], upper = [22.0] }""",
        """type = "cost"
horizon = 5
x_ref = [20.5]
Q = [[1.0]]
R = [[0.01]]
terminal_Q = [[1.0]]""",
    ).replace('"tcl.csv"', f'"{(work / "tcl.csv").as_posix()}"')
    p = _problem(tmp_path, "cost.toml", text=text)
    res = run("solve", p, "--out", tmp_path / "o", "-q")
    assert res.exit_code == 0, res.output
    r = load_result(tmp_path / "o")
    assert r.problem.kind == "cost"
    v = r.values[0, 0]
    assert v[17] < v[0] and v[17] < v[-1]  # cheapest near x_ref = 20.5


# ------------------------------------------------------------------- validate


def test_validate(solved):
    out, _ = solved
    res = run("validate", out, "--system", "tcl", "--rollouts", 40, "--seed", 3, "--cells", 400)
    assert res.exit_code == 0, res.output
    lines = (out / "validation.csv").read_text().splitlines()
    assert lines[0] == (
        "radius,temp,computed,mc_estimate,mc_lower,mc_upper,policy_value,optimal_value,certified"
    )
    assert len(lines) == 1 + 3 * 35
    rows = np.array([[float(c) for c in line.split(",")] for line in lines[1:]])
    assert np.all(rows[:, 4] <= rows[:, 3]) and np.all(rows[:, 3] <= rows[:, 5])
    assert np.all(rows[:, 6] <= rows[:, 7] + 1e-9)  # no policy beats the optimum
    # certified: the computed value at or below the exact value of its policy
    np.testing.assert_array_equal(rows[:, 8], rows[:, 2] <= rows[:, 6] + 1e-9)
    assert "v ≤ truth" in res.stdout
    assert (out / "validation.png").is_file()
    assert "validation on tcl" in res.stdout
    load_result(out)  # the result is still complete


def test_validate_writes_what_the_library_computes(solved):
    # kdrc.validation is what the command runs: the same settings give the same table
    from kdrc.reference.systems import TCL
    from kdrc.validation import plan_validation, validate_result

    out, _ = solved
    res = run("validate", out, "--rollouts", 30, "--seed", 5, "--cells", 300, "-q")
    assert res.exit_code == 0, res.output
    result = load_result(out)
    plan = plan_validation(result, TCL(), rollouts=30, cells=300)
    assert (plan.rollouts, plan.rollouts_automatic, plan.exact) == (30, False, "grid_dp, 300 cells")
    steps = []
    report = plan.run(seed=5, progress=lambda done, total: steps.append((done, total)))
    assert steps == [(k, 7) for k in range(1, 8)]  # 3 radii × (rollouts, exact) + optimum
    header, rows = report.table()
    lines = (out / "validation.csv").read_text().splitlines()
    assert lines[0] == ",".join(header) and len(lines) == 1 + len(rows) == 1 + 3 * 35
    got = np.array([[float(c) for c in line.split(",")] for line in lines[1:]])
    assert np.array_equal(got, np.array(rows, dtype=float))
    meta = json.loads((out / "validation.json").read_text())
    assert {k: meta[k] for k in ("rollouts", "seed", "exact", "cells", "points")} == {
        "rollouts": 30,
        "seed": 5,
        "exact": "grid_dp, 300 cells",
        "cells": 300,
        "points": 35,
    }
    assert [s["radius"] for s in report.summary()] == [0.0, 0.01, 0.05]
    assert all(s["gap"] >= -1e-9 for s in report.summary())  # no policy beats the optimum
    again = validate_result(result, TCL(), rollouts=30, seed=5, cells=300)
    assert np.array_equal(again.policy_values, report.policy_values)
    with pytest.raises(InputError, match="4 and 2"):
        plan_validation(result, SYSTEMS["cwh"]())


def test_validate_other_noise_and_errors(solved, tmp_path):
    out, _ = solved
    res = run("validate", out, "--rollouts", 5, "--cells", 200, "--noise-sd", 0.2, "-q")
    assert res.exit_code == 0 and res.output == ""
    assert_fails(run("validate", tmp_path, "--rollouts", 5), "not a complete kdrc result")
    assert_fails(run("validate", tmp_path / "none"), "no such result folder")


# ------------------------------------------------------------------ reproduce


def test_reproduce_reduced(tmp_path):
    out = tmp_path / "demo"
    res = run("reproduce", "tcl", "--out", out, "--samples", 300, "--cells", 800)
    assert res.exit_code == 0, res.output
    for f in (
        "tcl.csv",
        "paper.toml",
        "defaults.toml",
        "moment.toml",
        "reproduce.png",
        "summary.csv",
        "values.csv",
        "groundtruth.csv",
        "metadata.json",
    ):
        assert (out / f).is_file(), f
    assert "MAE" in res.stdout and all(k in res.stdout for k in ("paper", "defaults", "moment"))
    summary = (out / "summary.csv").read_text().splitlines()
    assert summary[0].startswith("method,radius,mae,mae_in_S")
    assert len(summary) == 1 + 2 * 3 + 1
    assert any(row.startswith("moment,0.0,") for row in summary[1:])
    paper = load_result(out / "paper")
    assert paper.cme.kernel_.combine == "sum" and paper.cme.lambda_eff_ == 200.0
    assert paper.radii == (0.0, 0.01, 0.05) and paper.points.shape == (35, 1)
    defaults = load_result(out / "defaults")
    assert defaults.cme.kernel_.combine == "product"
    # the moment set (Yang 2018), the paper's red curve, on the default embedding
    moment = load_result(out / "moment")
    assert moment.ambiguity.name == "moment" and moment.radii == (0.0,)
    assert (moment.ambiguity.b, moment.ambiguity.c) == (0.1, 1.5)
    assert moment.ambiguity.source == "system" and moment.ambiguity.system == "tcl"
    assert moment.cme.kernel_ == defaults.cme.kernel_
    assert moment.cme.lambda_eff_ == defaults.cme.lambda_eff_
    mv, nominal = moment.values[0], defaults.values[0]  # (N + 1, G); nominal: ε = 0
    x = moment.points[:, 0]
    assert np.all((mv >= 0.0) & (mv <= 1.0))
    assert np.all(mv[:, (x < 19.0) | (x > 22.0)] == 0.0)
    # The moment set holds genuine distributions on the next states, so its Bellman
    # operator is monotone: the safety value falls with the number of steps to go.
    assert np.all(np.diff(mv, axis=0) >= -1e-9)
    # Below the nominal (ε = 0) value at every grid point -- observed, not implied: the
    # set does not contain the CME's weights (signed at every query, and their mean and
    # spread about the system's moments exceed b and c·σ̂² at some queries), so this is a
    # regression check of this data set (the margin inside S is about 0.4).
    assert np.all(mv[0] <= nominal[0] + 1e-9)
    values_csv = (out / "values.csv").read_text().splitlines()
    assert sum(line.startswith("moment,") for line in values_csv) == 35
    # the problem files written there solve again
    again = run("solve", out / "paper.toml", "--out", tmp_path / "again", "-q")
    assert again.exit_code == 0, again.output
    assert load_result(tmp_path / "again") == paper
    # ... also the moment method's, whose embedding was shared with defaults: a fresh fit
    again = run("solve", out / "moment.toml", "--out", tmp_path / "again-moment", "-q")
    assert again.exit_code == 0, again.output
    assert load_result(tmp_path / "again-moment") == moment
    # a second run refuses the folder, and with --force keeps the user's files
    (out / "mine.txt").write_text("keep")
    assert_fails(run("reproduce", "tcl", "--out", out, "--samples", 50), "not empty")
    res = run("reproduce", "tcl", "--out", out, "--samples", 60, "--cells", 200, "--force", "-q")
    assert res.exit_code == 0, res.output
    assert (out / "mine.txt").read_text() == "keep"
    assert load_result(out / "paper").cme.transitions_.m == 60


def test_reproduce_tcl_returns_what_it_writes(tmp_path):
    from kdrc.experiments.tcl import TCL_RADII, reproduce_tcl

    steps: dict[str, list] = {}
    run_ = reproduce_tcl(
        tmp_path / "r",
        samples=60,
        cells=200,
        progress=lambda desc, done, total: steps.setdefault(desc, []).append((done, total)),
    )
    assert run_.path == tmp_path / "r" and set(run_.methods) == {"paper", "defaults", "moment"}
    assert run_.grid.shape == (35, 1) and run_.truth.shape == (35,)
    summary = (tmp_path / "r" / "summary.csv").read_text().splitlines()
    assert len(summary) == 1 + len(run_.summary) == 1 + 2 * len(TCL_RADII) + 1
    assert [row.split(",")[0] for row in summary[1:]] == [s["method"] for s in run_.summary]
    assert steps["sampling 60 transitions"] == [(0, None), (1, 1)]
    assert steps["paper: fitting the embedding"][-1] == (1, 1)
    assert steps["moment: solving"][-1] == (18, 18)
    assert "moment: fitting the embedding" not in steps  # it shares the defaults' embedding
    meta = json.loads((tmp_path / "r" / "metadata.json").read_text())
    assert meta["timing"]["moment"].get("fit_seconds") is None
    assert meta["timing"]["paper"]["fit_seconds"] >= 0


# ------------------------------------------------------------- help and startup


def premature_breaks(text: str, width: int) -> list[str]:
    """Lines of rendered help that end although the next line's first word would fit.

    rich wraps greedily, so a line followed by more text of its paragraph is full: the
    next word did not fit.  Checked: the description (between the usage line and the
    first panel) and the help column of a Commands panel.  One column of slack.
    """
    lines = text.splitlines()
    bad: list[str] = []

    def check(block: list[str], room: int) -> None:
        for a, b in itertools.pairwise(block):
            if a.strip() and b.strip() and len(a.rstrip()) + 1 + len(b.split()[0]) <= room:
                bad.append(a.strip())

    start = next(i for i, line in enumerate(lines) if line.strip().startswith("Usage:")) + 1
    description = []
    for line in lines[start:]:
        if line.lstrip().startswith("╭"):
            break
        description.append(line.removeprefix(" "))
    check(description, width - 3)  # one column of padding on either side
    rows, inside = [], False
    for line in lines:
        s = line.strip()
        if s.startswith("╭") and "Commands" in s:
            inside = True
        elif inside and s.startswith("╰"):
            break
        elif inside:
            rows.append(s[2:-2])  # inside "│ " and " │"
    if rows:
        name = rows[0].split()[0]
        x0 = len(rows[0]) - len(rows[0][len(name) :].lstrip())  # where the help column starts
        column = []
        for r in rows:
            if r[:x0].strip():  # a new command: a new paragraph
                column.append("")
            column.append(r[x0:])
        check(column, len(rows[0]) - x0 - 1)
    return bad


def _help(target, *args: str) -> str:
    res = CliRunner().invoke(target, [*args, "--help"], env={"COLUMNS": "100"})
    assert res.exit_code == 0, res.output
    return res.stdout


def test_the_wrap_check_finds_a_hard_wrapped_docstring():
    # typer's rich help keeps a docstring's single newlines: the check must see that
    plain = typer.Typer()

    @plain.command()
    def hard(x: int = 0) -> None:
        """First line.

        A second paragraph, hard-wrapped at a narrow width so that its lines
        end long before the terminal does.
        """

    @plain.command()
    def other() -> None:
        """Another command."""

    assert premature_breaks(_help(plain, "hard"), 100) == [
        "A second paragraph, hard-wrapped at a narrow width so that its lines"
    ]


@pytest.mark.parametrize(
    "command", [None, "simulate", "solve", "validate", "sweep", "reproduce", "export"]
)
def test_help_paragraphs_wrap_cleanly(command):
    text = _help(app, *([command] if command else []))
    assert premature_breaks(text, 100) == [], text
    if command == "simulate":  # lists every built-in system
        assert all(name in text for name in SYSTEMS)


def test_option_help_has_no_hard_line_breaks():
    group = typer.main.get_command(app)
    for name, command in group.commands.items():
        assert all("\n" not in p for p in command.help.split("\n\n")), name
        for p in command.params:
            assert "\n" not in (getattr(p, "help", None) or ""), (name, p.name)


def test_paragraphs_joins_lines_and_keeps_lists_and_examples():
    from kdrc.cli.helptext import paragraphs

    doc = """Title line
    continued.

    A paragraph
    over  two lines.

    - an item
      wrapped
    - another

        kdrc solve a.toml
        kdrc solve b.toml
    \f
    hidden
    text"""
    assert paragraphs(doc) == (
        "Title line continued.\n\nA paragraph over two lines.\n\n- an item wrapped\n"
        "- another\n\n    kdrc solve a.toml\n    kdrc solve b.toml\n\f\nhidden\ntext"
    )
    assert paragraphs(None) is None


def test_system_help_is_the_registry_s():
    # the CLI writes the systems out (its help must not import numpy): they must agree
    from kdrc.cli.common import SYSTEM_HELP, System

    assert [s.value for s in System] == list(SYSTEMS)
    assert SYSTEM_HELP == {
        s.name: f"{s.description}, columns {', '.join((*s.state_names, *s.action_names))}"
        for s in SYSTEMS.values()
    }


_PROBE = """
import sys
from kdrc.cli import main
sys.argv = ["kdrc", *sys.argv[1:]]
try:
    main()
except SystemExit:
    pass
loaded = sorted(
    m for m in sys.modules
    if m.split(".")[0] in ("numpy", "scipy", "matplotlib", "dask", "distributed")
    or (m.startswith("kdrc.") and not m.startswith(("kdrc.cli", "kdrc._version")))
)
print("LOADED", " ".join(loaded), file=sys.stderr)
"""


def _loaded(*args: str, cwd=None) -> list[str]:
    """The heavy modules (numpy, scipy, ..., kdrc's library) ``kdrc ARGS`` imports."""
    p = subprocess.run(
        [sys.executable, "-c", _PROBE, *args],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "100"},
        cwd=cwd,
        timeout=120,
    )
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("LOADED"), p.stderr
    return last.split()[1:]


@pytest.mark.parametrize(
    "args",
    [("--help",), ("--version",), ("solve", "--help"), ("simulate", "--help"), ("sweep", "--help")],
)
def test_help_imports_neither_numpy_nor_the_library(args):
    # the deterministic stand-in for a fast start: help imports typer (and rich) only
    assert _loaded(*args) == []


def test_the_import_probe_sees_a_command_s_imports(tmp_path):
    loaded = _loaded("simulate", "tcl", "-n", "5", "--out", "x.csv", "-q", cwd=tmp_path)
    assert "numpy" in loaded and "kdrc.reference.systems" in loaded
    assert (tmp_path / "x.csv").is_file()


# ----------------------------------------------------------------- subprocess


def test_entry_point_in_a_subprocess(tmp_path):
    env = {**os.environ, "COLUMNS": "120"}
    p = subprocess.run(
        [sys.executable, "-m", "kdrc", "solve", str(tmp_path / "none.toml"), "--out", "x"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert p.returncode == 1
    assert p.stderr.strip().splitlines() == [
        f"kdrc: error: {tmp_path / 'none.toml'}: problem file does not exist"
    ]
    v = subprocess.run(
        [sys.executable, "-m", "kdrc", "--version"], capture_output=True, text=True, env=env
    )
    assert v.returncode == 0 and v.stdout.startswith("kdrc ")


def test_a_bug_is_one_line_and_exit_70_and_a_traceback_only_when_asked(work, tmp_path):
    # an exception that is not kdrc's (a bug, here injected into the fit) must not
    # print a traceback at a user: one line that says it is a bug, and exit status 70
    code = (
        "import sys\n"
        "from kdrc.embedding.cme import ConditionalMeanEmbedding\n"
        "def fit(self, *a, **k):\n"
        "    raise TypeError('injected: unsupported operand')\n"
        "ConditionalMeanEmbedding.fit = fit\n"
        "from kdrc.cli.app import main\n"
        "sys.argv = ['kdrc', 'solve', sys.argv[1], '--out', sys.argv[2], '--quiet']\n"
        "main()\n"
    )
    args = [sys.executable, "-c", code, str(work / "problem.toml"), str(tmp_path / "out")]
    env = {k: v for k, v in os.environ.items() if k != "KDRC_DEBUG"}
    proc = subprocess.run(args, capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 70, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("kdrc: internal error: TypeError: injected: unsupported operand")
    assert "KDRC_DEBUG=1" in lines[0]
    assert not (tmp_path / "out").exists()
    debug = subprocess.run(
        args, capture_output=True, text=True, env={**env, "KDRC_DEBUG": "1"}, timeout=120
    )
    assert debug.returncode != 0 and "Traceback" in debug.stderr
