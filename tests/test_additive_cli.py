"""``[embedding] noise = "additive"`` from the problem file to the command line: the
schema's keys and refusals, ``solve_config`` (equal to ``kdrc.solve_additive`` called
directly on the same data and grid), ``kdrc solve`` nominal and calibrated, the saved
folder read back (``kdrc.load_result``) equal to the solved result, and what the other
commands do with it (``export`` writes its policy, ``validate`` checks it on the true
system and ``validate --env`` in an environment, ``sweep`` refuses it in one line)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

import kdrc
from conftest import assert_fails, optional
from kdrc.cli.app import app
from kdrc.config import load_config, parse_config
from kdrc.control.additive import AdditiveResult, solve_additive
from kdrc.control.store import read_result
from kdrc.core.errors import ConfigError, ResultError
from kdrc.embedding.additive import AdditiveNoiseModel, ResidualCheckError
from kdrc.io.policy import load_policy
from kdrc.io.tables import write_transitions_csv
from kdrc.pipeline import solve_config

runner = CliRunner()

CELLS = 400
PROBLEM = """\
[data]
path = "{data}"
state = ["temp"]
action = ["on"]

[embedding]
noise = "additive"
cells = {cells}

[problem]
type = "safety"
horizon = 8
actions = [[0.0], [1.0]]
safe_set = {{ lower = [19.0], upper = [22.0] }}
"""
CALIBRATED = '\n[ambiguity]\ntype = "calibrated"\nconfidence = 0.95\n'


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def _tcl_data(m: int, seed: int) -> kdrc.Transitions:
    tcl = kdrc.TCL(noise=stats.norm(0, 0.4))
    return kdrc.sample_transitions(
        tcl, m, lower=[19], upper=[22], seed=seed, state_names=("temp",), action_names=("on",)
    )


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """1000 TCL transitions (noise N(0, 0.4²)), the nominal and calibrated problem files,
    and 1000 transitions whose noise sd grows from 0.05 to 0.65 across the safe set."""
    d = tmp_path_factory.mktemp("additive-cli")
    write_transitions_csv(_tcl_data(1000, 0), d / "tcl.csv")
    rng = np.random.default_rng(1)
    X = rng.uniform(19, 22, (1000, 1))
    A = rng.choice([0.0, 1.0], size=(1000, 1))
    sd = 0.05 + 0.2 * (X - 19)
    hetero = kdrc.Transitions(
        X, A, 0.9 * X + 2.0 - 0.5 * A + sd * rng.normal(size=X.shape), ("temp",), ("on",)
    )
    write_transitions_csv(hetero, d / "hetero.csv")
    (d / "nominal.toml").write_text(PROBLEM.format(data="tcl.csv", cells=CELLS))
    (d / "calibrated.toml").write_text(PROBLEM.format(data="tcl.csv", cells=CELLS) + CALIBRATED)
    (d / "hetero.toml").write_text(PROBLEM.format(data="hetero.csv", cells=CELLS))
    return d


@pytest.fixture(scope="module")
def solved(work):
    """``kdrc solve`` of both files: {name: (folder, the run)}."""
    out = {}
    for name in ("nominal", "calibrated"):
        res = run("solve", work / f"{name}.toml", "--out", work / f"out-{name}")
        assert res.exit_code == 0, res.output
        out[name] = (work / f"out-{name}", res)
    return out


def _direct(path, ambiguity=None) -> AdditiveResult:
    """The same solve by hand: the file's data, problem and grid, the library's calls."""
    cfg = load_config(path)
    tr = cfg.load_data()
    problem = cfg.build_problem()
    model = AdditiveNoiseModel().fit(tr, actions=problem.action_array)
    return solve_additive(problem, model, ambiguity, points=cfg.grid(), cells=CELLS)


# ------------------------------------------------------------------- solving


@pytest.mark.parametrize(
    ("name", "ambiguity"), [("nominal", None), ("calibrated", kdrc.Calibrated(0.95))]
)
def test_cli_solve_equals_the_direct_call(work, solved, name, ambiguity):
    """The folder holds exactly the values and policy of solve_additive on the same fit
    and grid (equality, not a tolerance: the same computation)."""
    out, res = solved[name]
    loaded = kdrc.load_result(out)
    assert isinstance(loaded, AdditiveResult)
    direct = _direct(work / f"{name}.toml", ambiguity)
    np.testing.assert_array_equal(loaded.values, direct.values)
    np.testing.assert_array_equal(loaded.policy_index, direct.policy_index)
    np.testing.assert_array_equal(loaded.points, direct.points)
    np.testing.assert_array_equal(loaded.grid.values, direct.grid.values)
    np.testing.assert_array_equal(loaded.model.residuals_, direct.model.residuals_)
    assert loaded == direct
    # values.csv: stage 0 at the 35 default points, the values to the last bit
    rows = [ln.split(",") for ln in (out / "values.csv").read_text().splitlines()[1:]]
    stage0 = np.array([float(r[3]) for r in rows if r[1] == "0"])
    np.testing.assert_array_equal(stage0, direct.values[0, 0])
    # the summary table and the model's line
    assert "values at stage" in res.stdout
    assert f"{direct.values[0, 0].mean():.4f}" in res.stdout
    assert "additive-noise model: 1000 pooled residuals" in res.stderr
    assert ("calibrated" in res.stderr) == (name == "calibrated")


def test_calibrated_from_the_cli_is_below_nominal(solved):
    nominal = kdrc.load_result(solved["nominal"][0])
    cal = kdrc.load_result(solved["calibrated"][0])
    assert np.all(cal.values <= nominal.values + 1e-12)
    assert cal.values[0, 0].mean() < nominal.values[0, 0].mean()  # it does erode something
    meta = json.loads((solved["calibrated"][0] / "metadata.json").read_text())
    assert meta["certificate"]["confidence"] == 0.95
    assert (
        meta["config"]["ambiguity"]
        == {
            "type": "calibrated",
            "confidence": 0.95,
            "levels": 64,
        }
        or meta["config"]["ambiguity"]["type"] == "calibrated"
    )
    assert "certificate" not in json.loads((solved["nominal"][0] / "metadata.json").read_text())


def test_the_resolved_problem_file_solves_to_the_same_result(work, solved, tmp_path):
    """problem.toml in the folder has every default explicit (seed, cells,
    max_spread_ratio, the output grid) and none of the embedding's keys; solved again it
    gives the same result."""
    out = solved["nominal"][0]
    doc = load_config(out / "problem.toml")
    assert doc.embedding.noise == "additive" and doc.embedding.cells == (CELLS,)
    assert doc.embedding.max_spread_ratio == 2.0 and doc.kernel is None
    text = (out / "problem.toml").read_text()
    for key in ("regularization", "convention", "bandwidth", "normalize", "factorization"):
        assert key not in text
    res = run("solve", out / "problem.toml", "--out", tmp_path / "again", "-q")
    assert res.exit_code == 0, res.output
    assert kdrc.load_result(tmp_path / "again") == kdrc.load_result(out)
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["config"]["embedding"] == {
        "noise": "additive",
        "seed": 0,
        "cells": [CELLS],
        "max_spread_ratio": 2.0,
    }
    assert meta["kind"] == "additive" and meta["solver"] == "additive-grid"
    assert meta["fit_seconds"] >= 0 and meta["solve_seconds"] >= 0


def test_state_dependent_noise_is_one_line_naming_the_check(work, tmp_path):
    res = run("solve", work / "hetero.toml", "--out", tmp_path / "x")
    err = assert_fails(res, "hetero.toml", "residual check 'spread' failed", "state 0")
    assert err.startswith("kdrc: error: ")
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())
    with pytest.raises(ResidualCheckError, match=r"hetero\.toml: fitting") as e:  # the API
        solve_config(work / "hetero.toml")
    assert e.value.check == "spread"


PROBLEM_2D = """\
[data]
path = "{data}"
state = ["x", "y"]
action = ["a"]

[embedding]
noise = "additive"
cells = 20

[problem]
type = "safety"
horizon = 3
actions = [[-1.0], [1.0]]
safe_set = {{ lower = [-1.0, -1.0], upper = [1.0, 1.0] }}
"""


def _data_2d(path, cov) -> None:
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (1500, 2))
    A = rng.choice([-1.0, 1.0], size=(1500, 1))
    W = rng.multivariate_normal([0, 0], cov, size=1500)
    tr = kdrc.Transitions(X, A, 0.9 * X + 0.1 * A + W, ("x", "y"), ("a",))
    write_transitions_csv(tr, path)


def test_2d_correlated_noise_is_one_line_naming_the_check(tmp_path):
    """The grid DP in 2-D integrates the noise as a product of its coordinates' laws:
    correlated residuals are refused before any progress is shown ('independence');
    independent ones solve, equal to the direct call."""
    _data_2d(tmp_path / "corr.csv", [[0.01, 0.008], [0.008, 0.01]])
    p = tmp_path / "corr.toml"
    p.write_text(PROBLEM_2D.format(data="corr.csv"))
    assert_fails(
        run("solve", p, "--out", tmp_path / "o"), "corr.toml", "residual check 'independence'"
    )
    _data_2d(tmp_path / "ind.csv", [[0.01, 0.0], [0.0, 0.01]])
    p = tmp_path / "ind.toml"
    p.write_text(PROBLEM_2D.format(data="ind.csv"))
    res = run("solve", p, "--out", tmp_path / "ok", "-q")
    assert res.exit_code == 0, res.output
    cfg = load_config(p)
    tr, problem = cfg.load_data(), cfg.build_problem()
    model = AdditiveNoiseModel().fit(tr, actions=problem.action_array)
    direct = solve_additive(problem, model, points=cfg.grid(), cells=20)
    assert kdrc.load_result(tmp_path / "ok") == direct


def test_too_few_transitions_for_an_action_names_it(work, tmp_path):
    tr = _tcl_data(400, 5)
    A = tr.actions.copy()
    A[A[:, 0] == 1.0] = 0.0
    A[:12] = 1.0
    write_transitions_csv(
        kdrc.Transitions(tr.states, A, tr.next_states, ("temp",), ("on",)), tmp_path / "few.csv"
    )
    p = tmp_path / "few.toml"
    p.write_text(PROBLEM.format(data="few.csv", cells=CELLS))
    assert_fails(
        run("solve", p, "--out", tmp_path / "o"),
        "few.toml: fitting the additive-noise model",
        "action [1.0] was taken in 12 transitions",
        "at least 30",
    )


def test_overwriting_is_refused_as_for_a_dp_result(work, solved):
    out = solved["nominal"][0]
    before = (out / "manifest.json").read_bytes()
    assert_fails(run("solve", work / "nominal.toml", "--out", out), "not empty", "--force")
    assert (out / "manifest.json").read_bytes() == before
    res = run("solve", work / "nominal.toml", "--out", out, "--force", "-q")
    assert res.exit_code == 0, res.output
    assert res.output == ""
    with pytest.raises(ResultError, match="not empty"):
        kdrc.load_result(out).save(out)


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (lambda t: t.replace('"additive"', '"bogus"'), ("embedding.noise", "'kernel'")),
        (
            lambda t: t + '\n[ambiguity]\ntype = "mmd-ball"\nradii = [0.01]\n',
            ("ambiguity.type", "'nominal' or 'calibrated'", "'mmd-ball'"),
        ),
        (
            lambda t: t.replace("cells = ", "normalize = true\ncells = "),
            ("embedding.normalize", "noise = 'additive'"),
        ),
        (
            lambda t: t.replace("cells = ", "regularization = 0.1\ncells = "),
            ("embedding.regularization",),
        ),
        (
            lambda t: t.replace('noise = "additive"\n', ""),
            ("embedding.cells", "noise = 'additive'"),
        ),
        (
            lambda t: t + '\n[kernel]\nstate = { type = "gaussian", gamma = 1.0 }\n',
            ("kernel", "noise = 'additive'"),
        ),
        (lambda t: t.replace(f"cells = {CELLS}", "cells = [10, 10]"), ("embedding.cells",)),
        (lambda t: t.replace(f"cells = {CELLS}", "cells = 1"), ("embedding.cells", "at least 2")),
        (
            lambda t: t.replace(f"cells = {CELLS}", "max_spread_ratio = 0.5"),
            ("embedding.max_spread_ratio", "> 1"),
        ),
    ],
)
def test_bad_keys_get_specific_messages(work, tmp_path, edit, fragments):
    p = tmp_path / "bad.toml"
    p.write_text(edit(PROBLEM.format(data=(work / "tcl.csv").as_posix(), cells=CELLS)))
    assert_fails(run("solve", p, "--out", tmp_path / "out"), "bad.toml", *fragments)
    with pytest.raises(ConfigError):
        load_config(p)


def test_calibrated_beyond_construction_c_is_refused_by_the_file(work):
    base = PROBLEM.format(data="tcl.csv", cells=CELLS)
    cost = base.replace('type = "safety"', 'type = "cost"\nx_ref = [20.5]\nQ = 1.0').replace(
        "safe_set = { lower = [19.0], upper = [22.0] }\n", ""
    )
    doc = __import__("tomllib").loads(cost + CALIBRATED)
    with pytest.raises(ConfigError, match=r"ambiguity.type: calibrated with noise = 'additive'"):
        parse_config(doc, base_dir=work, source="cost.toml")


def test_a_cost_problem_is_solved_on_the_data_box(work):
    """Cost has no safe box: the grid is the box of the data's states, and the value is
    solve_additive's on that box."""
    text = PROBLEM.format(data="tcl.csv", cells=200)
    text = text.replace('type = "safety"', 'type = "cost"\nx_ref = [20.5]\nQ = 1.0')
    text = text.replace("safe_set = { lower = [19.0], upper = [22.0] }\n", "")
    (work / "cost.toml").write_text(text)
    cfg = load_config(work / "cost.toml")
    res = solve_config(cfg)
    tr = cfg.load_data()
    lo, hi = tr.states.min(axis=0), tr.states.max(axis=0)
    assert res.metadata["grid"]["lower"] == lo.tolist()
    assert res.metadata["grid"]["upper"] == hi.tolist()
    problem = cfg.build_problem()
    model = AdditiveNoiseModel().fit(tr, actions=problem.action_array)
    direct = solve_additive(problem, model, points=res.points, cells=200, lower=lo, upper=hi)
    np.testing.assert_array_equal(res.values, direct.values)
    assert parse_config(res.metadata["config"], base_dir=work).embedding.cells == (200,)


# --------------------------------------------------------------- the result folder


def test_save_load_round_trip_from_the_api(tmp_path):
    """A result made in Python: the folder holds its transitions, and the loaded result
    has the same arrays, metadata and model; value and policy agree at new states."""
    tr = _tcl_data(800, 3)
    problem = kdrc.SafetyProblem(horizon=6, actions=[[0.0], [1.0]], safe_set=kdrc.Box([19], [22]))
    model = AdditiveNoiseModel(seed=2).fit(tr, actions=problem.action_array)
    pts = np.linspace(19.0, 22.0, 13)[:, None]
    for k, amb in enumerate((None, kdrc.Calibrated(confidence=0.9))):
        res = solve_additive(problem, model, amb, points=pts, cells=300)
        path = res.save(tmp_path / f"r{k}")
        assert (path / "transitions.csv").is_file()
        back = kdrc.load_result(path)
        assert back == res
        for name in ("values", "policy_index", "points"):
            np.testing.assert_array_equal(getattr(back, name), getattr(res, name))
        np.testing.assert_array_equal(back.grid.continuation, res.grid.continuation)
        for key in ("solver", "ambiguity", "grid", "model", "certificate", "extrapolated"):
            assert json.loads(json.dumps(res.metadata.get(key))) == back.metadata.get(key)
        assert back.model.get_params() == res.model.get_params()
        xs = np.linspace(18.5, 22.5, 17)[:, None]
        for stage in (0, 3):
            np.testing.assert_array_equal(back.value(xs, stage), res.value(xs, stage))
            np.testing.assert_array_equal(back.policy(stage, xs), res.policy(stage, xs))
        assert type(back.ambiguity) is type(res.ambiguity)
    with pytest.raises(ResultError, match="additive-noise result"):
        read_result(tmp_path / "r0")  # a DPResult's reader names what the folder is


def test_a_2d_result_round_trips(tmp_path):
    """The N-D grid (the double integrator, 2-D) saves and loads with its model."""
    di = kdrc.SYSTEMS["double-integrator"]()
    problem = kdrc.SafetyProblem(
        horizon=3, actions=[[-1.0], [0.0], [1.0]], safe_set=kdrc.Box((-1.0, -1.0), (1.0, 1.0))
    )
    tr = kdrc.sample_transitions(di, 1500, lower=[-1, -1], upper=[1, 1], seed=0)
    model = AdditiveNoiseModel().fit(tr, actions=problem.action_array)
    pts = kdrc.tensor_grid([-0.9, -0.9], [0.9, 0.9], 5)
    res = solve_additive(problem, model, points=pts, cells=20)
    back = kdrc.load_result(res.save(tmp_path / "di", plots=False))
    assert back == res
    xs = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    np.testing.assert_array_equal(back.value(xs, 1), res.value(xs, 1))


def test_a_changed_folder_is_refused(solved, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(solved["nominal"][0], out)
    with open(out / "values.csv", "a") as fh:
        fh.write("0,0,19.0,0.5,0.0\n")
    with pytest.raises(ResultError, match="changed or damaged"):
        kdrc.load_result(out)


# ------------------------------------------------------------ the other commands


def test_export_writes_the_grid_policy(solved, tmp_path):
    out = solved["nominal"][0]
    res = run("export", out, "--out", tmp_path / "policy.npz")
    assert res.exit_code == 0, res.output
    pol = load_policy(tmp_path / "policy.npz")
    result = kdrc.load_result(out)
    for stage in (0, 5):
        np.testing.assert_array_equal(
            pol(stage, result.points), result.policy(stage, result.points)
        )
    res = run("export", out, "--out", tmp_path / "fine.npz", "--points", "101")
    assert res.exit_code == 0, res.output
    xs = np.linspace(18.0, 23.0, 101)[:, None]
    np.testing.assert_array_equal(load_policy(tmp_path / "fine.npz")(2, xs), result.policy(2, xs))


def test_validate_checks_the_policy_on_the_true_system(solved):
    """validate on the TCL with the data's noise: rollouts of the grid policy and the exact
    value of that policy; the table's columns are the DP result's."""
    out = solved["calibrated"][0]
    res = run(
        "validate",
        out,
        "--system",
        "tcl",
        "--noise-sd",
        "0.4",
        "--rollouts",
        "50",
        "--cells",
        "600",
    )
    assert res.exit_code == 0, res.output
    assert "v ≤ truth" in res.stdout
    result = kdrc.load_result(out)
    lines = (out / "validation.csv").read_text().splitlines()
    head = lines[0].split(",")
    table = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    col = {name: table[:, i] for i, name in enumerate(head)}
    np.testing.assert_array_equal(col["temp"], result.points[:, 0])
    np.testing.assert_array_equal(col["computed"], result.values[0, 0])
    # the certified value lies below the exact value of its own policy at every point
    # (this data set; the coverage figures are benchmarks/coverage.py's), and so does
    # the column that says so
    assert np.all(col["computed"] <= col["policy_value"] + 1e-9)
    np.testing.assert_array_equal(col["certified"], 1.0)
    assert json.loads((out / "validation.json").read_text())["system"] == "tcl"


def test_sweep_refuses_in_one_line(work, tmp_path):
    assert_fails(
        run("sweep", work / "nominal.toml", "--out", tmp_path / "sw"),
        "nominal.toml",
        "noise = 'additive'",
        "kdrc solve",
    )


def test_env_validation_rolls_the_grid_policy_out(solved):
    # `kdrc validate --env` takes an additive result like a DPResult: its grid policy
    # rolled out in the environment (the TCL with the data's noise), the outcome against
    # the result's own stage-0 value at the episodes' initial states; the certificate
    # lies below the rolled-out safety probability's upper confidence limit
    optional("gymnasium")
    import gym_envs
    from kdrc.gym import rollout

    gym_envs.register()
    d = solved["calibrated"][0]
    res = run("validate", d, "--env", "kdrc-tests/TCL-v0", "--rollouts", 60)
    assert res.exit_code == 0, res.output
    assert "validation in kdrc-tests/TCL-v0, 60 episodes" in res.stdout
    (row,) = json.loads((d / "validation-env.json").read_text())["radii"]
    result = kdrc.load_result(d)
    again = rollout(
        "kdrc-tests/TCL-v0",
        result.policy_fn(),
        60,
        0,
        horizon=result.horizon,
        problem=result.problem,
    )
    assert row["estimate"] == again.estimate and row["decided"] == 60
    assert row["computed"] == pytest.approx(float(result.value(again.initial_states, 0).mean()))
    assert row["computed"] <= row["upper"]
    assert_fails(run("validate", solved["nominal"][0], "--env", "Pendulum-v1"), "3-D observations")
