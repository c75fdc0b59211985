"""End-to-end tests of the scale features of the ``kdrc`` command: every built-in system in
``simulate``, low-rank embeddings in the problem file, N-D tensor grids and scattered
output points, ``validate`` in N-D, and ``sweep`` (serial, on a LocalCluster, bad
schedulers)."""

from __future__ import annotations

import csv
import json
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import assert_fails
from kdrc import Nystrom, load_result, read_transitions
from kdrc.cli.app import app
from kdrc.reference.systems import SYSTEMS
from kdrc.validation import auto_rollouts

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def ok(res):
    assert res.exit_code == 0, (res.output, res.exception)
    return res


def read_csv(path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


TCL_PROBLEM = """\
[data]
path = "tcl.csv"
state = ["temp"]
action = ["on"]

[kernel]
state = { type = "gaussian", gamma = 100.0 }

[embedding]
regularization = 0.1
EMBEDDING

[problem]
type = "safety"
horizon = 4
safe_set = { lower = [19.0], upper = [22.0] }
actions = [[0.0], [1.0]]

[ambiguity]
type = "mmd-ball"
radii = [0.0, 0.01]

[output]
grid = { lower = [18.5], upper = [22.5], points = [9] }
"""

DI_PROBLEM = """\
[data]
path = "di.csv"
state = ["pos", "vel"]
action = ["acc"]

[kernel]
state = { type = "gaussian", gamma = [4.0, 4.0] }

[embedding]
regularization = 0.3

[problem]
type = "safety"
horizon = 4
safe_set = { lower = [-1.0, -1.0], upper = [1.0, 1.0] }
actions = [[-1.0], [0.0], [1.0]]

[ambiguity]
type = "mmd-ball"
radii = [0.0, 0.01]

[output]
OUTPUT
"""


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Simulated TCL (200) and double-integrator (250) transitions and problem files."""
    d = tmp_path_factory.mktemp("scale")
    ok(run("simulate", "tcl", "-n", 200, "--seed", 1, "--out", d / "tcl.csv", "-q"))
    ok(run("simulate", "double-integrator", "-n", 250, "--seed", 2, "--out", d / "di.csv", "-q"))
    (d / "tcl.toml").write_text(TCL_PROBLEM.replace("EMBEDDING\n", ""))
    grid = "grid = { lower = [-1.0, -1.0], upper = [1.0, 1.0], points = [5, 4] }"
    (d / "di.toml").write_text(DI_PROBLEM.replace("OUTPUT", grid))
    return d


@pytest.fixture(scope="module")
def di_result(work):
    out = work / "di-result"
    ok(run("solve", work / "di.toml", "--out", out, "-q"))
    return out


# ------------------------------------------------------------------- simulate


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_simulate_every_system(tmp_path, name):
    spec = SYSTEMS[name]
    ok(run("simulate", name, "-n", 30, "--seed", 4, "--out", tmp_path / "a.csv", "-q"))
    header, _ = read_csv(tmp_path / "a.csv")
    nxt = [f"{s}_next" for s in spec.state_names]
    assert header == [*spec.state_names, *spec.action_names, *nxt]
    tr = read_transitions(tmp_path / "a.csv", spec.state_names, spec.action_names, nxt)
    assert tr.m == 30 and tr.state_dim == len(spec.state_names)
    assert np.all(tr.states >= np.asarray(spec.lower)) and np.all(tr.states <= spec.upper)
    box = getattr(spec(), "action_box", None)
    if box is not None:  # continuous actions (tcl-power): uniform in the box
        assert np.all(tr.actions >= box[0]) and np.all(tr.actions <= box[1])
        assert len(np.unique(tr.actions)) == tr.m
    else:
        acts = {tuple(a) for a in spec().actions}
        assert {tuple(a) for a in tr.actions.tolist()} <= acts
    ok(run("simulate", name, "-n", 30, "--seed", 4, "--out", tmp_path / "b.csv", "-q"))
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_simulate_box_and_noise_per_dimension(tmp_path):
    # repeated option and comma list, one value per state dimension
    res = ok(
        run(
            "simulate",
            "double-integrator",
            "-n",
            200,
            "--out",
            tmp_path / "di.csv",
            "--lower",
            "-0.5",
            "--lower",
            "-0.2",
            "--upper",
            "0.5,0.2",
            "--noise-sd",
            "0.001,0.002",
        )
    )
    assert "pos, vel, acc, pos_next, vel_next" in res.stderr
    tr = read_transitions(tmp_path / "di.csv", ["pos", "vel"], ["acc"], ["pos_next", "vel_next"])
    assert np.all(np.abs(tr.states) <= [0.5, 0.2])
    sys_ = SYSTEMS["double-integrator"](noise_sd=(0.001, 0.002))
    resid = tr.next_states - sys_.mean_next(tr.states, tr.actions)
    assert np.all(np.abs(resid) < [0.01, 0.02])  # the small noise was used, per dimension
    ok(run("simulate", "cwh", "-n", 10, "--out", tmp_path / "c.csv", "--noise-sd", "0.1", "-q"))
    ok(run("simulate", "tcl", "-n", 10, "--out", tmp_path / "t.csv", "--noise-uniform", 0.2))


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (["cwh", "--lower", "-1,-1"], ["--lower", "cwh", "4 state dimensions", "got 2"]),
        (["cwh", "--upper", "1", "--upper", "2"], ["--upper", "got 2"]),
        (["tcl", "--lower", "18,19"], ["--lower", "1 state dimension", "got 2"]),
        (["cwh", "--noise-uniform", "0.1"], ["--noise-uniform", "cwh", "--noise-sd"]),
        (["double-integrator", "--noise-uniform", "0.1"], ["--noise-uniform"]),
        (["double-integrator", "--noise-sd", "0.1,0.1,0.1"], ["--noise-sd", "got 3"]),
        (["double-integrator", "--noise-sd", "0.1,-0.1"], ["--noise-sd", "> 0"]),
        (["double-integrator", "--lower", "a,0"], ["--lower", "not a number: 'a'"]),
        (["double-integrator", "--lower", "0.5,0", "--upper", "0,1"], ["--lower", "pos"]),
        (["tcl", "--noise-sd", "0.1", "--noise-uniform", "0.1"], ["not both"]),
    ],
)
def test_simulate_bad_options(tmp_path, args, fragments):
    assert_fails(run("simulate", *args, "--out", tmp_path / "x.csv"), *fragments)
    assert not (tmp_path / "x.csv").exists()


# ------------------------------------------------------ approximation in a problem file


def test_solve_with_an_approximation_saves_and_loads_it(work, tmp_path):
    emb = 'approximation = { type = "nystrom", rank = 20, seed = 3 }'
    p = work / "tcl-nystrom.toml"
    p.write_text(TCL_PROBLEM.replace("EMBEDDING", emb))
    out = tmp_path / "r"
    ok(run("solve", p, "--out", out, "-q"))
    resolved = tomllib.loads((out / "problem.toml").read_text())
    approx = resolved["embedding"]["approximation"]
    assert approx["type"] == "nystrom" and approx["rank"] == 20 and approx["seed"] == 3
    assert approx["landmarks"] == "pivoted-cholesky"  # defaults filled in
    assert resolved["embedding"]["factorization"] == "auto"
    back = load_result(out)
    assert back.cme.approximation == Nystrom(rank=20, seed=3) and back.cme.rank_ is not None
    # the refitted embedding is the one that produced the saved values
    np.testing.assert_allclose(back.value(back.points, 0), back.values[:, 0].T, atol=1e-12)
    # the resolved problem file solves again to an equal result
    ok(run("solve", out / "problem.toml", "--out", tmp_path / "again", "-q"))
    assert load_result(tmp_path / "again") == back
    rff = 'approximation = { type = "random-fourier", features = 30 }'
    p2 = work / "tcl-rff.toml"
    p2.write_text(TCL_PROBLEM.replace("EMBEDDING", rff))
    ok(run("solve", p2, "--out", tmp_path / "rff", "-q"))
    assert load_result(tmp_path / "rff").cme.approximation.features == 30


@pytest.mark.parametrize(
    ("emb", "fragments"),
    [
        (
            'approximation = { type = "svd", rank = 5 }',
            ["embedding.approximation.type", "unknown approximation", "'nystrom'"],
        ),
        ('approximation = { type = "nystrom", rnk = 5 }', ["'embedding.approximation.rnk'"]),
        ('approximation = { type = "nystrom", rank = -2 }', ["approximation.rank", ">= 1"]),
        ('factorization = "qr"', ["embedding.factorization", "'dense'"]),
    ],
)
def test_solve_bad_approximation(work, emb, fragments):
    p = work / "bad-approx.toml"
    p.write_text(TCL_PROBLEM.replace("EMBEDDING", emb))
    assert_fails(run("solve", p, "--out", work / "never"), "bad-approx.toml", *fragments)
    assert not (work / "never").exists()


# ------------------------------------------------------ N-D grids and scattered points


def test_solve_on_a_two_dimensional_tensor_grid(di_result):
    out = di_result
    header, rows = read_csv(out / "values.csv")
    assert header == ["radius", "stage", "pos", "vel", "value", "acc"]
    assert len(rows) == 2 * 5 * 20  # radii × stages × grid points
    first = np.array([[float(r[2]), float(r[3])] for r in rows[:4]])
    np.testing.assert_allclose(first[:, 1], np.linspace(-1, 1, 4))  # the last one fastest
    assert {"value_function.png", "policy.png"} <= {p.name for p in out.iterdir()}
    grid = tomllib.loads((out / "problem.toml").read_text())["output"]["grid"]
    assert grid == {"lower": [-1.0, -1.0], "upper": [1.0, 1.0], "points": [5, 4]}
    assert load_result(out).points.shape == (20, 2)


def test_solve_on_scattered_points_from_a_file(work, tmp_path):
    pts = "vel,note,pos\n0.1,a,0.2\n-0.5,b,0.3\n0.0,c,0.0\n0.9,d,-0.9\n0.3,e,0.95\n"
    (work / "pts.csv").write_text(pts)
    p = work / "di-points.toml"
    p.write_text(DI_PROBLEM.replace("OUTPUT", 'points = "pts.csv"'))
    out = tmp_path / "r"
    ok(run("solve", p, "--out", out, "-q"))
    header, rows = read_csv(out / "values.csv")
    assert header[2:4] == ["pos", "vel"]
    got = np.array([[float(r[2]), float(r[3])] for r in rows[:5]])
    np.testing.assert_array_equal(
        got, [[0.2, 0.1], [0.3, -0.5], [0.0, 0.0], [-0.9, 0.9], [0.95, 0.3]]
    )
    resolved = tomllib.loads((out / "problem.toml").read_text())
    assert list(resolved["output"]) == ["points"]  # relative to the result folder
    assert (out / resolved["output"]["points"]).resolve() == (work / "pts.csv").resolve()
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["points_file"].endswith("pts.csv") and len(meta["points_sha256"]) == 64
    assert {"value_function.png", "policy.png"} <= {f.name for f in out.iterdir()}
    back = load_result(out)
    ok(run("solve", out / "problem.toml", "--out", tmp_path / "again", "-q"))
    assert load_result(tmp_path / "again") == back


@pytest.mark.parametrize(
    ("content", "fragments"),
    [
        (
            "pos,speed\n0.1,0.2\n",
            ["bad-pts.csv", "line 1", "no column named 'vel'", "output.points"],
        ),
        ("pos,vel\n0.1,0.2\n0.3,fast\n", ["bad-pts.csv", "line 3", "column 'vel'", "not a number"]),
        ("pos,vel\n0.1,0.2\n0.3\n", ["bad-pts.csv", "line 3", "ragged"]),
        (None, ["bad-pts.csv", "points file does not exist"]),
    ],
)
def test_solve_bad_points_file(work, tmp_path, content, fragments):
    if content is not None:
        (tmp_path / "bad-pts.csv").write_text(content)
    p = tmp_path / "p.toml"
    text = DI_PROBLEM.replace("OUTPUT", 'points = "bad-pts.csv"')
    p.write_text(text.replace('"di.csv"', f'"{(work / "di.csv").as_posix()}"'))
    assert_fails(run("solve", p, "--out", tmp_path / "o"), *fragments)
    assert not (tmp_path / "o").exists()


# -------------------------------------------------------------------- validate


def test_validate_two_dimensional_result_with_exact_ground_truth(di_result):
    out = di_result
    res = ok(run("validate", out, "--rollouts", 60, "--seed", 1, "--cells", 40))
    assert "validation on double-integrator" in res.stdout  # the system from the columns
    header, rows = read_csv(out / "validation.csv")
    assert header == [
        "radius",
        "pos",
        "vel",
        "computed",
        "mc_estimate",
        "mc_lower",
        "mc_upper",
        "policy_value",
        "optimal_value",
        "certified",
    ]
    assert len(rows) == 2 * 20
    v = np.array([[float(c) for c in r] for r in rows])
    assert np.all(v[:, 5] <= v[:, 4]) and np.all(v[:, 4] <= v[:, 6])
    assert np.all(v[:, 7] <= v[:, 8] + 1e-9)  # no policy beats the optimum
    # the exact value of the policy and its Monte Carlo estimate agree (60 rollouts)
    assert np.mean(np.abs(v[:, 7] - v[:, 4])) < 0.08
    meta = json.loads((out / "validation.json").read_text())
    assert meta["exact"].startswith("grid_dp_nd") and meta["rollouts"] == 60
    assert meta["monte_carlo_seconds"] >= 0 and meta["exact_seconds"] >= 0
    assert (out / "validation.png").is_file()
    load_result(out)  # still complete


def test_validate_four_dimensional_result_by_monte_carlo(tmp_path):
    ok(run("simulate", "cwh", "-n", 120, "--seed", 3, "--out", tmp_path / "cwh.csv", "-q"))
    lo, hi = "[-50.0, -50.0, -0.5, -0.5]", "[50.0, 50.0, 0.5, 0.5]"
    (tmp_path / "cwh.toml").write_text(
        f"""\
[data]
path = "cwh.csv"
state = ["x", "y", "vx", "vy"]
action = ["ux", "uy"]

[kernel]
state = {{ type = "gaussian", gamma = [0.002, 0.002, 20.0, 20.0] }}

[embedding]
regularization = 0.1

[problem]
type = "safety"
horizon = 3
safe_set = {{ lower = {lo}, upper = {hi} }}
actions = [[0.0, 0.0], [0.005, 0.0], [-0.005, 0.0], [0.0, 0.005], [0.0, -0.005]]

[output]
grid = {{ lower = [-40.0, -40.0, -0.3, -0.3], upper = [40.0, 40.0, 0.3, 0.3], points = 2 }}
"""
    )
    ok(run("solve", tmp_path / "cwh.toml", "--out", tmp_path / "r", "-q"))
    assert not (tmp_path / "r" / "value_function.png").exists()  # no figure beyond 2-D
    res = ok(run("validate", tmp_path / "r", "--system", "cwh", "--rollouts", 20))
    header, rows = read_csv(tmp_path / "r" / "validation.csv")
    assert header[1:5] == ["x", "y", "vx", "vy"] and len(rows) == 16
    assert all(r[-3] == "" and r[-2] == "" for r in rows)  # no exact ground truth in 4-D
    # certified against the Monte Carlo lower end instead
    assert all(r[-1] == str(int(float(r[5]) <= float(r[7]) + 1e-9)) for r in rows)
    assert "none for 4-D" in json.loads((tmp_path / "r" / "validation.json").read_text())["exact"]
    assert "Monte Carlo only" in res.stderr
    assert (tmp_path / "r" / "validation.png").is_file()
    # validating against a system of another dimension is refused
    assert_fails(run("validate", tmp_path / "r", "--system", "tcl", "--rollouts", 5), "4-D")
    assert_fails(
        run("validate", tmp_path / "r", "--noise-uniform", "0.1", "--rollouts", 5),
        "--noise-uniform",
    )


def test_auto_rollouts_fit_a_budget():
    assert auto_rollouts(35, 18, 7000, 3) < 1000  # m = 7000: fewer than the old default
    assert auto_rollouts(35, 18, 7000, 3) >= 50
    assert auto_rollouts(10, 5, 100, 1) == 1000
    assert auto_rollouts(1000, 50, 10**6, 3) == 50


# ----------------------------------------------------------------------- sweep

TIMING = ("fit_seconds", "solve_seconds")


def _sweep_table(out) -> tuple[list[str], list[list[str]]]:
    header, rows = read_csv(out / "sweep.csv")
    keep = [i for i, h in enumerate(header) if h not in TIMING]
    return [header[i] for i in keep], [[r[i] for i in keep] for r in rows]


def test_sweep_serial_and_local_cluster_give_identical_rows(work, tmp_path):
    common = ["--regularization", "0.05,auto", "--radii", "0,0.01", "--system", "tcl", "-q"]
    ok(run("sweep", work / "tcl.toml", "--out", tmp_path / "s", "--scheduler", "serial", *common))
    ok(run("sweep", work / "tcl.toml", "--out", tmp_path / "d", "--workers", 2, *common))
    hs, serial = _sweep_table(tmp_path / "s")
    hd, on_dask = _sweep_table(tmp_path / "d")
    assert hs == hd and serial == on_dask
    assert len(serial) == 2 * 2  # configurations × radii
    for col in ("mean_value", "mean_value_in_safe_set", "mae", "max_error"):
        assert col in hs and all(r[hs.index(col)] != "" for r in serial), col
    with np.load(tmp_path / "s" / "sweep.npz") as a, np.load(tmp_path / "d" / "sweep.npz") as b:
        np.testing.assert_array_equal(a["values"], b["values"])
        np.testing.assert_array_equal(a["policy_index"], b["policy_index"])
        assert a["values"].shape == (4, 9) and a["reference"].shape == (9,)
        err = np.abs(a["values"] - a["reference"]).mean(axis=1)
        np.testing.assert_allclose(err, [float(r[hs.index("mae")]) for r in serial])
    meta = json.loads((tmp_path / "d" / "metadata.json").read_text())
    assert meta["scheduler"] == "LocalCluster" and meta["workers"] == 2
    assert meta["ground_truth"]["method"].startswith("grid_dp")
    assert json.loads((tmp_path / "s" / "metadata.json").read_text())["scheduler"] == "serial"


def test_sweep_over_seeds_and_gammas_of_a_two_dimensional_system(work, tmp_path):
    res = ok(
        run(
            "sweep",
            work / "di.toml",
            "--out",
            tmp_path / "s",
            "--scheduler",
            "serial",
            "--system",
            "double-integrator",
            "--seeds",
            "3,4",
            "-n",
            120,
            "--gamma",
            "4:4",
            "--gamma",
            "8:2",
            "--radii",
            "0",
            "--cells",
            30,
        )
    )
    assert "MAE" in res.stdout
    header, rows = _sweep_table(tmp_path / "s")
    assert len(rows) == 2 * 2
    col = {h: [r[i] for r in rows] for i, h in enumerate(header)}
    assert col["seed"] == ["3", "3", "4", "4"] and col["gamma"] == ["4:4", "8:2", "4:4", "8:2"]
    assert set(col["m"]) == {"120"} and all(x != "" for x in col["mae"])
    meta = json.loads((tmp_path / "s" / "metadata.json").read_text())
    assert meta["data"]["simulated"] == "double-integrator" and meta["data"]["seeds"] == [3, 4]


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (["--scheduler", "localhost"], ["--scheduler", "tcp://HOST:PORT", "'localhost'"]),
        (["--scheduler", "tcp://host:99999"], ["--scheduler"]),
        (["--seeds", "1,2"], ["--seeds", "--system"]),
        (["--seeds", "1,x", "--system", "tcl"], ["--seeds", "'x'"]),
        (["--radii", "0,-0.1"], ["--radii", ">= 0"]),
        (["--regularization", "0,auto"], ["--regularization", "> 0"]),
        (["--gamma", "1:2"], ["--gamma", "one or 1"]),
        (["--system", "cwh"], ["--system cwh", "4-D"]),
        (["--noise-sd", "0.1"], ["--system"]),
    ],
)
def test_sweep_bad_options(work, tmp_path, args, fragments):
    cmd = ["sweep", work / "tcl.toml", "--out", tmp_path / "o", "--scheduler", "serial"]
    if "--scheduler" in args:
        cmd = cmd[:-2]
    assert_fails(run(*cmd, *args), *fragments)
    assert not (tmp_path / "o").exists()


def test_sweep_unreachable_scheduler_fails_with_one_line(work, tmp_path):
    # --timeout 1 bounds the wait; no wall-clock assertion (a busy machine must not fail it)
    res = run(
        "sweep",
        work / "tcl.toml",
        "--out",
        tmp_path / "o",
        "--scheduler",
        "tcp://127.0.0.1:1",
        "--timeout",
        1,
    )
    assert_fails(res, "cannot connect", "tcp://127.0.0.1:1")
    assert not (tmp_path / "o").exists()


def test_sweep_refuses_a_non_empty_folder_and_radii_for_a_set_without_them(work, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    serial = ["--scheduler", "serial", "--radii", "0", "-q"]
    assert_fails(run("sweep", work / "tcl.toml", "--out", out, *serial), "not empty", "--force")
    ok(run("sweep", work / "tcl.toml", "--out", out, *serial, "--force"))
    assert (out / "mine.txt").read_text() == "keep" and (out / "sweep.csv").is_file()
    p = work / "tcl-moment-sweep.toml"
    p.write_text(_with_ambiguity(TCL_PROBLEM.replace("EMBEDDING\n", ""), MOMENT))
    cmd = ["sweep", p, "--out", tmp_path / "n", "--scheduler", "serial", "-q"]
    assert_fails(run(*cmd, "--radii", "0,0.01"), "ambiguity.type = 'moment' has no radii")
    assert not (tmp_path / "n").exists()


def test_sweep_writes_what_the_library_computes(work, tmp_path):
    # kdrc.experiments.sweep is what the command runs: the same settings write the same files
    from kdrc.config import load_config
    from kdrc.core.errors import InputError
    from kdrc.experiments.sweep import SWEEP_COLUMNS, SWEEP_FILES, plan_sweep
    from kdrc.reference.systems import TCL

    opts = ["--regularization", "0.05,auto", "--radii", "0,0.01", "--cells", 300]
    cmd = ["sweep", work / "tcl.toml", "--out", tmp_path / "cli", "--scheduler", "serial"]
    ok(run(*cmd, *opts, "--system", "tcl", "-q"))
    cfg = load_config(work / "tcl.toml")
    plan = plan_sweep(
        cfg,
        radii=[0.0, 0.01],
        regularizations=[0.05, "auto"],
        system=TCL(),
        system_name="tcl",
        noise="authors' (normal sd 6.25 truncated to ±0.3608)",
        cells=300,
        problem_file=work / "tcl.toml",
    )
    assert (plan.configurations, plan.has_reference) == (2, True)
    assert plan.ground_truth == "grid_dp, 300 cells" and plan.points.shape == (9, 1)
    steps = []
    rec = plan.run(tmp_path / "lib", scheduler="serial", progress=lambda *s: steps.append(s))
    assert [s[0] for s in steps if s[1:] == (1, 1)] == [
        "ground truth (grid_dp, 300 cells)",
        "2 configuration(s) × 2 radii (serial)",
        "writing the sweep",
    ]
    assert rec.path == tmp_path / "lib" and sorted(p.name for p in rec.path.iterdir()) == sorted(
        SWEEP_FILES
    )
    assert (rec.rows, rec.configurations, rec.where) == (4, 2, "serial")
    assert rec.has_safe_set and rec.has_reference and not rec.seeded
    # the record is what the command wrote (timings apart)
    header, rows = _sweep_table(tmp_path / "cli")
    keep = [i for i, c in enumerate(rec.columns) if c not in TIMING]
    assert list(rec.columns) == list(SWEEP_COLUMNS) == read_csv(tmp_path / "cli" / "sweep.csv")[0]
    assert header == [rec.columns[i] for i in keep]
    assert rows == _sweep_table(tmp_path / "lib")[1]
    for r_cli, r_lib in zip(rows, rec.table, strict=True):
        for j, i in enumerate(keep):
            x = r_lib[i]
            if x is None:
                assert r_cli[j] == ""
            elif isinstance(x, float):
                assert float(r_cli[j]) == x
            else:
                assert r_cli[j] == str(x)
    with np.load(tmp_path / "cli" / "sweep.npz") as a:
        assert sorted(a.files) == sorted(rec.arrays)
        for k in a.files:
            np.testing.assert_array_equal(a[k], rec.arrays[k])
    meta = json.loads((tmp_path / "cli" / "metadata.json").read_text())
    assert [k for k in meta if k not in ("command", "arguments")] == list(rec.metadata)
    timing = {"created", "sweep_seconds", "run_seconds", "command", "arguments", "ground_truth"}
    mine = json.loads((tmp_path / "lib" / "metadata.json").read_text())
    assert {k: v for k, v in meta.items() if k not in timing} == {
        k: v for k, v in mine.items() if k not in timing
    }
    assert meta["ground_truth"]["method"] == mine["ground_truth"]["method"] == plan.ground_truth
    assert meta["radii"] == [0.0, 0.01] and meta["regularizations"] == [0.05, "auto"]
    with pytest.raises(InputError, match="4-D states"):
        plan_sweep(cfg, system=SYSTEMS["cwh"](), system_name="cwh")
    with pytest.raises(InputError, match="give a system"):
        plan_sweep(cfg, seeds=[1])
    with pytest.raises(InputError, match=">= 0"):
        plan_sweep(cfg, radii=[-0.1])


def _with_ambiguity(text: str, ambiguity: str) -> str:
    """A problem file with its [ambiguity] section replaced."""
    head, rest = text.split("[ambiguity]\n", 1)
    return head + ambiguity + "\n[output]" + rest.split("[output]", 1)[1]


NYSTROM = 'approximation = { type = "nystrom", rank = 12, seed = 3 }\nseed = 2'
NORM = """[ambiguity]
type = "mmd-ball"
radii = [0.0, 0.3]
norm = { kernel = { type = "gaussian", gamma = 30.0 }, regularization = 0.5 }
"""
SUPPORT = """[ambiguity]
type = "mmd-support"
radii = [0.0, 0.05]
support = [[18.5], [19.3], [20.1], [20.9], [21.7], [22.5]]
workers = 1
"""
MOMENT = """[ambiguity]
type = "moment"
b = 0.1
"""


@pytest.mark.parametrize(
    ("name", "embedding", "ambiguity"),
    [
        pytest.param("nystrom-norm", NYSTROM, NORM, id="nystrom-norm"),
        pytest.param("dense-support", 'factorization = "dense"', SUPPORT, id="dense-support"),
        pytest.param("moment", "", MOMENT, id="moment"),
    ],
)
def test_sweep_gives_what_solve_gives_for_every_problem_file(
    work, tmp_path, name, embedding, ambiguity
):
    """kdrc sweep takes every file kdrc solve takes, and each point is that solve's result."""
    text = _with_ambiguity(TCL_PROBLEM.replace("EMBEDDING", embedding), ambiguity)
    p = work / f"tcl-sweep-{name}.toml"
    p.write_text(text)
    cmd = ["sweep", p, "--out", tmp_path / "s", "--scheduler", "serial", "-q"]
    ok(run(*cmd, "--regularization", "0.1,0.3"))
    header, rows = _sweep_table(tmp_path / "s")
    meta = json.loads((tmp_path / "s" / "metadata.json").read_text())
    assert meta["ambiguity"] == tomllib.loads(text)["ambiguity"]["type"]
    with np.load(tmp_path / "s" / "sweep.npz") as z:
        values, policy, task = z["values"], z["policy_index"], z["task"]
    for i, lam in enumerate((0.1, 0.3)):  # 0.1 is the file's own λ
        q = p.with_name(f"{p.stem}-{i}.toml")
        q.write_text(text.replace("regularization = 0.1\n", f"regularization = {lam}\n", 1))
        ok(run("solve", q, "--out", tmp_path / f"r{i}", "-q"))
        res = load_result(tmp_path / f"r{i}")
        if "nystrom" in embedding:
            assert res.cme.rank_ == 2 * 12  # the approximation of the file, per action block
        if "dense" in embedding:
            assert res.cme.rank_ is None
        mine = task == i
        assert mine.sum() == len(res.radii)
        np.testing.assert_allclose(values[mine], res.values[:, 0], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(policy[mine], res.policy_index[:, 0])
        given = {r[header.index("regularization")] for r, m in zip(rows, mine, strict=True) if m}
        assert given == {str(lam)}
