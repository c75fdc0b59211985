"""Policy files (kdrc.io.policy): export, load, the lookup rules, refusing damaged files;
``kdrc export``; ``result.to_dataframe()``, ``result.to_xarray()`` and ``repr(result)``.

The independent answers: the result's own policy (``DPResult.policy``, the CME backup
at any state) at grid points and between them; ``numpy.interp`` and scipy's
``RegularGridInterpolator`` for the multilinear rule.
"""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import RegularGridInterpolator
from typer.testing import CliRunner

import kdrc
from conftest import optional
from kdrc import (
    TCL,
    Box,
    ConditionalMeanEmbedding,
    DoubleIntegrator,
    Gaussian,
    InputError,
    MMDBall,
    ResultError,
    SafetyProblem,
    StateActionKernel,
    load_policy,
    sample_transitions,
    save_result,
    solve,
)
from kdrc.cli.app import app
from kdrc.io.policy import FORMAT_VERSION, checksum, grid_axes
from test_docs_bridges import loader_from_docs

AXIS = np.linspace(18.0, 23.0, 201)
TCL_PROBLEM = SafetyProblem(horizon=5, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))


@pytest.fixture(scope="module")
def tcl_result():
    tr = sample_transitions(
        TCL(), 300, lower=[19.0], upper=[22.0], seed=0, state_names=("temp",), action_names=("on",)
    )
    cme = ConditionalMeanEmbedding().fit(tr)
    return solve(TCL_PROBLEM, cme, MMDBall((0.0, 0.02)), points=AXIS[:, None])


@pytest.fixture(scope="module")
def smooth_result():
    """A 2-D result with five action levels and a smooth (Gaussian) action kernel, the
    data's actions continuous on [-1, 1]."""
    di = DoubleIntegrator()
    rng = np.random.default_rng(4)
    X = rng.uniform(-1.0, 1.0, (300, 2))
    A = rng.uniform(-1.0, 1.0, (300, 1))
    Xn = di.step(X, A, rng)
    tr = kdrc.Transitions(X, A, Xn, ("pos", "vel"), ("acc",))
    kernel = StateActionKernel(
        state=Gaussian.from_length_scale(0.3), action=Gaussian.from_length_scale(0.3)
    )
    cme = ConditionalMeanEmbedding(kernel=kernel, bandwidth="fixed").fit(tr)
    acts = [[-1.0], [-0.5], [0.0], [0.5], [1.0]]
    prob = SafetyProblem(horizon=3, actions=acts, safe_set=Box((-1.0, -1.0), (1.0, 1.0)))
    return solve(prob, cme)


def test_nearest_policy_is_the_results_at_and_between_grid_points(tcl_result, tmp_path):
    path = tcl_result.export_policy(tmp_path / "p.npz")
    pol = load_policy(path)
    assert pol.rule == "nearest" and pol.horizon == 5 and pol.state_names == ("temp",)
    assert pol.radius == 0.0 and pol.kdrc_version == kdrc.__version__
    X = np.random.default_rng(1).uniform(18.0, 23.0, 1500)
    for k in range(5):
        exact = tcl_result.policy(k, AXIS)
        np.testing.assert_array_equal(pol(k, AXIS), exact)  # at the grid points
        # between them: the action of the nearest grid point; where both ends of a cell
        # take the same action, the result's own policy inside the cell takes it too
        # (the policy of a 1-D TCL switches once, at a threshold: a cell holds at most
        # one switch, and such a cell's ends differ)
        i = np.clip(np.searchsorted(AXIS, X) - 1, 0, AXIS.size - 2)
        same = exact[i, 0] == exact[i + 1, 0]
        inside = (X >= 19.0) & (X <= 22.0)  # outside S every action is worth 0: ties
        np.testing.assert_array_equal(
            pol(k, X)[same & inside], tcl_result.policy(k, X)[same & inside]
        )
        near = np.where(X - AXIS[i] <= AXIS[i + 1] - X, i, i + 1)
        np.testing.assert_array_equal(pol(k, X), exact[near])
    # the other radius
    other = load_policy(tcl_result.export_policy(tmp_path / "q.npz", radius=0.02))
    np.testing.assert_array_equal(other(2, AXIS), tcl_result.policy(2, AXIS, radius=0.02))


def test_multilinear_policy_interpolates_the_results(smooth_result, tmp_path):
    axes = [np.linspace(-1, 1, 9), np.linspace(-1, 1, 6)]
    path = smooth_result.export_policy(tmp_path / "s.npz", grid=axes)
    pol = load_policy(path)
    assert pol.rule == "multilinear"  # the default for a smooth action kernel
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    X = np.random.default_rng(2).uniform(-1.0, 1.0, (400, 2))
    for k in range(3):
        at_grid = smooth_result.policy(k, mesh)
        np.testing.assert_array_equal(pol(k, mesh), at_grid)
        ref = RegularGridInterpolator(axes, at_grid[:, 0].reshape(9, 6), method="linear")
        np.testing.assert_allclose(pol(k, X)[:, 0], ref(X), rtol=0, atol=1e-12)
        # outside the box: the nearest face
        out = np.array([[-3.0, 0.1], [2.0, -5.0]])
        np.testing.assert_allclose(pol(k, out)[:, 0], ref(np.clip(out, -1, 1)), atol=1e-12)


def test_multilinear_in_1d_is_numpy_interp(tcl_result, tmp_path):
    pol = load_policy(tcl_result.export_policy(tmp_path / "m.npz", rule="multilinear"))
    X = np.random.default_rng(3).uniform(17.0, 24.0, 300)
    for k in range(5):
        at = tcl_result.policy(k, AXIS)[:, 0]
        np.testing.assert_allclose(pol(k, X)[:, 0], np.interp(X, AXIS, at), rtol=0, atol=1e-12)


def test_export_on_a_user_grid_and_refusals(tcl_result, smooth_result, tmp_path):
    grid = np.array([19.0, 20.0, 21.5])
    pol = load_policy(tcl_result.export_policy(tmp_path / "g.npz", grid=grid))
    np.testing.assert_array_equal(pol(1, grid), tcl_result.policy(1, grid))
    np.testing.assert_array_equal(pol.axes[0], grid)
    with pytest.raises(InputError, match="strictly increasing"):
        tcl_result.export_policy(tmp_path / "x.npz", grid=[[2.0, 1.0]])
    with pytest.raises(InputError, match="1 axes for 2 state dimension"):
        smooth_result.export_policy(tmp_path / "x.npz", grid=[np.zeros(3)])
    with pytest.raises(InputError, match="do not form a tensor grid"):
        smooth_result.export_policy(tmp_path / "x.npz")  # no output points
    with pytest.raises(InputError, match="rule must be one of"):
        tcl_result.export_policy(tmp_path / "x.npz", rule="cubic")
    with pytest.raises(InputError, match=r"radius 0\.5 was not solved"):
        tcl_result.export_policy(tmp_path / "x.npz", radius=0.5)
    # never overwrites without force, and writes atomically
    target = tmp_path / "mine.npz"
    target.write_bytes(b"mine")
    with pytest.raises(ResultError, match="exists; use --force"):
        tcl_result.export_policy(target)
    assert target.read_bytes() == b"mine"
    tcl_result.export_policy(target, force=True)
    assert load_policy(target).horizon == 5
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    pol = load_policy(target)
    with pytest.raises(InputError, match=r"stage must be an integer in 0\.\.4"):
        pol(5, [20.0])
    with pytest.raises(InputError, match=r"expected shape \(n, 1\)"):
        pol(0, np.zeros((3, 2)))


def test_grid_axes_recognises_tensor_grids_in_any_order():
    axes = [np.array([0.0, 1.0, 3.0]), np.array([-1.0, 2.0])]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    perm = np.random.default_rng(0).permutation(P.shape[0])
    found, index = grid_axes(P[perm])
    for a, b in zip(found, axes, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.column_stack([found[j][index[:, j]] for j in (0, 1)]), P[perm])
    assert grid_axes(P[:-1]) is None
    assert grid_axes(np.vstack([P[:-1], P[:1]])) is None  # a point twice, one missing


# --------------------------------------------------------------- damaged files


def _arrays(path) -> dict:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def _save(path, arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())


def test_damaged_or_foreign_files_are_refused(tcl_result, tmp_path):
    good = tcl_result.export_policy(tmp_path / "good.npz")
    raw = good.read_bytes()
    for n in (0, 10, len(raw) // 3, len(raw) // 2, len(raw) - 30, len(raw) - 1):
        cut = tmp_path / f"cut{n}.npz"
        cut.write_bytes(raw[:n])
        with pytest.raises(ResultError, match="cut"):
            load_policy(cut)
    a = _arrays(good)
    edited = {**a, "table": 1 - a["table"]}
    _save(tmp_path / "edited.npz", edited)
    with pytest.raises(ResultError, match="checksum does not match"):
        load_policy(tmp_path / "edited.npz")
    newer = {**a, "format_version": np.array(FORMAT_VERSION + 1)}
    newer["checksum"] = np.array(checksum(newer))  # a well-formed file of version 2
    _save(tmp_path / "v2.npz", newer)
    with pytest.raises(ResultError, match=r"policy format version 2; .* reads version 1 only"):
        load_policy(tmp_path / "v2.npz")
    _save(tmp_path / "other.npz", {"x": np.zeros(3)})
    with pytest.raises(ResultError, match="not a kdrc policy file"):
        load_policy(tmp_path / "other.npz")
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(ResultError, match="not a kdrc policy file"):
        load_policy(tmp_path / "single.npy")
    with pytest.raises(ResultError, match="no such policy file"):
        load_policy(tmp_path / "none.npz")
    # a pickled object array is never unpickled
    with zipfile.ZipFile(good) as z:
        assert all(name.endswith(".npy") for name in z.namelist())


def test_refused_bytes_never_load_as_a_policy(tcl_result, tmp_path):
    # flip one byte at many positions: either refused, or (bytes the zip does not read,
    # e.g. a timestamp) the very same policy
    good = tcl_result.export_policy(tmp_path / "good.npz")
    raw = bytearray(good.read_bytes())
    ref = load_policy(good)
    for pos in np.linspace(0, len(raw) - 1, 60).astype(int):
        bad = bytearray(raw)
        bad[pos] ^= 0xFF
        p = tmp_path / "flip.npz"
        p.write_bytes(bytes(bad))
        try:
            pol = load_policy(p)
        except ResultError:
            continue
        np.testing.assert_array_equal(pol.table, ref.table)
        np.testing.assert_array_equal(pol.actions, ref.actions)


# ------------------------------------------------------------------------- CLI


def test_kdrc_export(tcl_result, tmp_path):
    runner = CliRunner()
    d = save_result(tcl_result, tmp_path / "res", plots=False)
    out = tmp_path / "policy.npz"
    res = runner.invoke(app, ["export", str(d), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "Policy(nearest, 5 stage(s), grid 201" in res.stderr
    np.testing.assert_array_equal(load_policy(out)(0, AXIS), tcl_result.policy(0, AXIS))
    res = runner.invoke(app, ["export", str(d), "--out", str(out)])
    assert res.exit_code == 1 and "exists; use --force" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.output
    res = runner.invoke(
        app,
        [
            "export",
            str(d),
            "--out",
            str(out),
            "--force",
            "--rule",
            "multilinear",
            "--radius",
            "0.02",
            "-q",
        ],
    )
    assert res.exit_code == 0 and res.output == ""
    pol = load_policy(out)
    assert (pol.rule, pol.radius) == ("multilinear", 0.02)
    res = runner.invoke(app, ["export", str(tmp_path / "none"), "--out", str(out), "--force"])
    assert res.exit_code == 1 and "no such result folder" in res.stderr
    # on a grid of its own: 11 points from 19 to 21 (default box: the output points')
    args = ["export", str(d), "--out", str(out), "--force", "-q", "--points", "11"]
    assert runner.invoke(app, [*args, "--lower", "19", "--upper", "21"]).exit_code == 0
    pol = load_policy(out)
    x = np.linspace(19, 21, 11)
    np.testing.assert_array_equal(pol.axes[0], x)
    np.testing.assert_array_equal(pol(3, x), tcl_result.policy(3, x))
    assert runner.invoke(app, args).exit_code == 0
    np.testing.assert_array_equal(load_policy(out).axes[0], np.linspace(18, 23, 11))
    for bad, msg in (
        (["--points", "2.5"], "whole numbers"),
        (["--points", "3,4"], "1 state dimension"),
        (["--lower", "19"], "go with --points"),
        (["--points", "3", "--lower", "22", "--upper", "19"], "must be below"),
    ):
        res = runner.invoke(app, ["export", str(d), "--out", str(out), "--force", *bad])
        assert res.exit_code == 1 and msg in res.stderr, res.stderr


# -------------------------------------------------------- tables and the repr


def test_to_dataframe_is_values_csv(tcl_result, tmp_path):
    pd = optional("pandas")
    df = tcl_result.to_dataframe()
    d = save_result(tcl_result, tmp_path / "r", plots=False)
    csv = pd.read_csv(d / "values.csv")
    assert list(df.columns) == list(csv.columns) == ["radius", "stage", "temp", "value", "on"]
    np.testing.assert_array_equal(df.to_numpy(), csv.to_numpy())
    assert len(df) == 2 * 6 * AXIS.size
    assert df.loc[df.stage == 5, "on"].isna().all()


def test_to_xarray(tcl_result, smooth_result):
    optional("xarray")
    ds = tcl_result.to_xarray()
    assert ds["value"].dims == ("radius", "stage", "temp")
    np.testing.assert_array_equal(ds["value"].to_numpy(), tcl_result.values)
    np.testing.assert_array_equal(ds["temp"].to_numpy(), AXIS)
    pol = ds["on"].sel(radius=0.02).isel(stage=slice(0, 5)).to_numpy()
    np.testing.assert_array_equal(pol, TCL_PROBLEM.action_array[tcl_result.policy_index[1], 0])
    assert np.isnan(ds["on"].isel(stage=5)).all()
    empty = smooth_result.to_xarray()  # no output points
    assert empty["value"].dims == ("radius", "stage", "point") and empty.sizes["point"] == 0


def test_to_xarray_on_points_that_are_not_a_grid(tcl_result):
    optional("xarray")
    cme = tcl_result.cme
    pts = np.array([[19.5], [21.0], [20.2]])  # a grid in 1-D: any distinct points are
    res = solve(TCL_PROBLEM, cme, points=pts)
    ds = res.to_xarray()
    np.testing.assert_array_equal(ds["temp"].to_numpy(), np.sort(pts[:, 0]))
    order = np.argsort(pts[:, 0])
    np.testing.assert_array_equal(ds["value"].to_numpy()[0], res.values[0][:, order])


def test_missing_optional_package_says_which_extra(tcl_result, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "xarray", None)
    with pytest.raises(InputError, match=r"kdrc\[xarray\]"):
        tcl_result.to_xarray()


def test_repr_is_short(tcl_result):
    text = repr(tcl_result)
    assert len(text.splitlines()) <= 4 and len(text) < 400
    assert "SafetyProblem" in text and "300 transitions" in text and "radii [0.0, 0.02]" in text
    html = tcl_result._repr_html_()
    assert html.startswith("<div>") and "SafetyProblem" in html


def test_load_policy_imports_numpy_and_nothing_heavy(tcl_result, tmp_path):
    import subprocess
    import sys

    path = tcl_result.export_policy(tmp_path / "p.npz")
    code = (
        "import sys, kdrc; p = kdrc.load_policy(sys.argv[1]); p(0, [20.0]); "
        "print(sorted({m.split('.')[0] for m in sys.modules} & "
        "{'scipy', 'matplotlib', 'pandas', 'typer', 'rich', 'pydantic', 'csv', 'tempfile'}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_lookup_rules_on_random_tables(data, tmp_path_factory):
    # random grids (1-3 dimensions, axes of 1-5 points), tables and states (inside and
    # outside the box) against brute force (nearest: the closest coordinate per axis,
    # the lower one on a tie) and scipy's RegularGridInterpolator (multilinear, on the
    # clamped states; an axis of one point is constant along it); the docs' loader too
    from kdrc.io.policy import write_policy

    d = data.draw(st.integers(1, 3))
    sizes = [data.draw(st.integers(1, 5)) for _ in range(d)]
    seed = data.draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    axes = [np.sort(rng.choice(np.arange(-10, 11), n, replace=False)).astype(float) for n in sizes]
    K, N = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    acts = rng.normal(size=(K, 2))
    table = rng.integers(0, K, size=(N, *sizes))
    X = rng.uniform(-12, 12, size=(50, d))
    X[:10] = np.column_stack([rng.choice(a, 10) for a in axes])
    mid = [(a[:-1] + a[1:]) / 2 for a in axes]  # ties: exactly halfway between points
    X[10:15] = np.column_stack(
        [rng.choice(m, 5) if m.size else a[:1].repeat(5) for m, a in zip(mid, axes, strict=True)]
    )
    folder = tmp_path_factory.mktemp("lookup")
    load_docs, _ = loader_from_docs()
    for rule in ("nearest", "multilinear"):
        path = write_policy(
            folder / f"{rule}.npz",
            axes,
            table,
            acts,
            rule=rule,
            state_names=[f"x{j}" for j in range(d)],
            action_names=["u", "v"],
            radius=0.0,
        )
        pol, docs = load_policy(path), load_docs(path)
        for k in range(N):
            got = pol(k, X)
            np.testing.assert_allclose(docs(k, X), got, rtol=0, atol=1e-12)
            if rule == "nearest":
                idx = tuple(
                    np.argmin(np.abs(X[:, j, None] - a[None, :]), axis=1)
                    for j, a in enumerate(axes)
                )
                np.testing.assert_array_equal(got, acts[table[k][idx]])
                continue
            Xc = np.column_stack([np.clip(X[:, j], a[0], a[-1]) for j, a in enumerate(axes)])
            keep = [j for j, a in enumerate(axes) if a.size > 1]
            values = acts[table[k]]  # (*sizes, 2)
            for j in sorted(set(range(d)) - set(keep), reverse=True):
                values = values.take(0, axis=j)
            if not keep:
                np.testing.assert_allclose(got, np.broadcast_to(values, got.shape), atol=1e-12)
                continue
            for c in range(2):
                ref = RegularGridInterpolator([axes[j] for j in keep], values[..., c])
                np.testing.assert_allclose(got[:, c], ref(Xc[:, keep]), rtol=0, atol=1e-12)
