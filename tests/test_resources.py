"""Resource guards (kdrc.core.resources): the estimates, the memory override, the refusals
before any heavy work, and the long-solve warning (one line; silent under --quiet)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from typer.testing import CliRunner

from cli_issue_problem_file import EXAMPLE
from kdrc.ambiguity.base import stage_flops
from kdrc.ambiguity.mmd_ball import MMDBall
from kdrc.ambiguity.mmd_support import EXACT_FLOPS, PATH_FLOPS, MMDSupport
from kdrc.ambiguity.moment import LP_FLOPS, Moment
from kdrc.cli.app import app
from kdrc.control import dp
from kdrc.core import resources
from kdrc.core.errors import ConfigError, KdrcError, KdrcResourceWarning, ResourceError
from kdrc.core.problems import Box, SafetyProblem
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels import base as kernels_base
from kdrc.kernels import lowrank
from kdrc.pipeline import solve_config

runner = CliRunner()

# --------------------------------------------------------------------- estimates


def test_the_mirrored_defaults_are_the_layers_above():
    assert resources.BLOCK_BYTES == kernels_base.DEFAULT_BLOCK_BYTES
    assert resources.MAX_RANK_FRACTION == lowrank.DEFAULT_MAX_RANK_FRACTION
    assert resources.CACHE_BYTES == dp.DEFAULT_CACHE_BYTES


def test_grid_estimates_by_hand():
    assert resources.grid_size([100, 100, 10]) == 10**5
    assert resources.grid_size([10**8] * 3) == 10**24  # exact, no overflow
    assert resources.grid_bytes(10**8, 1) == 2 * 10**8 * 8
    assert resources.grid_bytes(1000, 3) == 2 * 1000 * 3 * 8


def test_factor_estimates_by_hand():
    blocks, temp = [1000, 3000], 3 * 64 * 2**20
    dense = 8 * (1000**2 + 3000**2)
    assert resources.factor_bytes(blocks, factorization="dense") == dense + temp
    work = 8 * 3000 * 750  # the pivoted Cholesky's work array of the largest block
    assert resources.factor_bytes(blocks, factorization="auto") == dense + work + temp
    assert resources.factor_bytes(blocks, rank=40) == 8 * 4000 * 40 + work
    assert resources.factor_bytes([]) == 0
    # flops: the dense Cholesky b³/3 plus the kernel, and the selection on 1000 points
    select = 6 * 9.0 * 1000**3
    got = resources.factor_flops([2000], dim=1, factorization="dense")
    assert resources.factor_flops([1000, 1000], dim=1, subsample=1000) == pytest.approx(
        6 * 9.0 * 2 * 500**3 + 2 * (1000**3 / 3 + 20 * 1000**2)
    )
    assert got == pytest.approx(select + 2000**3 / 3 + 20 * 2000**2)
    got = resources.factor_flops([2000], dim=1, rank=10)
    assert got == pytest.approx(select + 2000 * 100 + 20 * 2000 * 10)


def test_query_gram_estimates_by_hand():
    assert resources.query_gram_bytes(1300, 300) == 1300 * 300 * 8  # kept
    # too large for the cache: one block of max(2**26, cache / 4) bytes of rows
    n, m, cache = 10**6, 10**4, 2**30
    rows = (2**30 // 4) // (8 * m)
    assert resources.query_gram_bytes(n, m, cache) == 8 * rows * m


def test_dp_estimate_by_hand():
    m, G, N, M, R = 300, 35, 18, 2, 3
    n = m + G
    need = resources.dp_need(m, G, N, M, R)
    held = (N + 1) * n * R + N * G * R + (N + 1) * n
    assert need.bytes == 2 * 8 * held + 8 * n * m + 8 * 8 * n * M * R
    flops = N * (2.0 * n * m * M * R + 2.0 * m * m * R) + 20 * n * m
    assert need.flops == pytest.approx(flops)
    assert need.key == "cme"  # m is the largest of (N + 1, G, m)
    # the largest of them names the need
    assert resources.dp_need(300, 10**8, 18, 2, 3).key == "points"
    horizon = resources.dp_need(300, 35, 10**5, 2, 3)
    assert (horizon.key, horizon.subject) == ("problem.horizon", "100000 stages")
    # both sides of the bounds, no tie-break values, a blocked kernel
    other = resources.dp_need(m, G, N, M, R, robust=False, other_side=True, blocked=True)
    held = (N + 1) * n * R + N * G * R + 2 * (N + 1) * G * R
    assert other.bytes == 2 * 8 * held + 8 * n * m + 8 * 8 * n * M * R
    assert other.flops == pytest.approx(N * (2.0 * n * m * R + 2.0 * m * m * R) + 20 * n * m)


def test_worst_case_and_writing_estimates_by_hand():
    # an ambiguity set's own programmes add their flops to every stage
    base = resources.dp_need(300, 35, 18, 2, 3)
    more = resources.dp_need(300, 35, 18, 2, 3, worst_case_flops=1e9)
    assert more.flops == pytest.approx(base.flops + 18 * 1e9)
    # mmd-support: queries x actions x radii worst cases over its k support points
    spec = MMDSupport(radii=(0.01, 0.05))
    assert stage_flops(spec, m=7000, queries=7035, actions=2, radii=2) == pytest.approx(
        7035 * 2 * 2 * PATH_FLOPS * 7000
    )
    exact = MMDSupport(radii=(0.05,), solver="exact", support=np.linspace(0, 1, 11))
    assert stage_flops(exact, m=7000, queries=100, actions=2, radii=1) == pytest.approx(
        100 * 2 * EXACT_FLOPS * 11
    )
    assert stage_flops(MMDBall((0.01,)), m=7000, queries=7035, actions=2, radii=1) == 0.0
    # the moment set: one LP per query and action over the m next states
    assert stage_flops(Moment(), m=7000, queries=7035, actions=2, radii=1) == pytest.approx(
        7035 * 2 * LP_FLOPS * 7000
    )
    # the paper-size serial DP took 86 s (docs/mmd-support.md): the estimate is that order
    paper = 18 * stage_flops(spec, m=7000, queries=7035, actions=2, radii=1)
    assert 30 < paper / resources.FLOPS_PER_SECOND < 300
    # writing: R (N+1) G rows of values.csv and the arrays of result.npz
    w = resources.write_need(35, 10**5, 3, 335, 300, 1)
    rows = 3 * (10**5 + 1) * 35
    arrays = 8 * (3 * (10**5 + 1) * 335 + (10**5 + 1) * 335 + 10**5 * 35 * 3 + 300 * 3)
    assert w.bytes == 0 and (w.key, w.subject) == ("problem.horizon", "100000 stages")
    assert w.seconds == pytest.approx(
        rows / resources.CSV_ROWS_PER_SECOND + arrays / resources.NPZ_BYTES_PER_SECOND
    )
    assert w.time == w.seconds
    assert resources.write_need(10**6, 18, 1, 10**6, 300, 1).key == "points"


def test_formatting():
    assert resources.format_count(35) == "35"
    assert resources.format_count(10**8) == "10⁸"
    assert resources.format_count(2.5e8) == "2.5 × 10⁸"
    assert resources.format_bytes(80e9) == "80 GB"
    assert resources.format_bytes(3.2e6) == "3.2 MB"
    assert resources.format_bytes(512) == "512 B"


# ------------------------------------------------------------- the memory override


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("8GB", 8 * 10**9),
        ("500MB", 500 * 10**6),
        ("500 mb", 500 * 10**6),
        ("1.5GiB", int(1.5 * 2**30)),
        ("2k", 2000),
        ("1048576", 1048576),
        ("1e9", 10**9),
        ("4T", 4 * 10**12),
    ],
)
def test_parse_size_good(text, value):
    assert resources.parse_size(text) == value


@pytest.mark.parametrize(
    "text", ["", "abc", "-1GB", "0", "0.1", "8XB", "GB", "nan", "inf", "8 G B"]
)
def test_parse_size_bad(text):
    with pytest.raises(ConfigError, match=r"KDRC_MEMORY_LIMIT: expected a size such as"):
        resources.parse_size(text)


def test_memory_available_override(monkeypatch):
    monkeypatch.setenv("KDRC_MEMORY_LIMIT", "200MB")
    assert resources.memory_available() == (200 * 10**6, "KDRC_MEMORY_LIMIT=200MB")
    monkeypatch.setenv("KDRC_MEMORY_LIMIT", "lots")
    with pytest.raises(ConfigError, match="KDRC_MEMORY_LIMIT"):
        resources.memory_available()
    monkeypatch.delenv("KDRC_MEMORY_LIMIT")
    available, source = resources.memory_available()
    assert source in ("available", "unknown")
    assert available is None or available > 0


def test_check_refuses_and_warns(monkeypatch):
    monkeypatch.setenv("KDRC_MEMORY_LIMIT", "1GB")
    big = resources.Need("output.grid", "10⁸ points", 3 * 10**9, 0.0, "the grid")
    with pytest.raises(ResourceError) as exc:
        resources.check([big, resources.Need("data", "300 transitions", 10**6)])
    assert str(exc.value) == (
        "output.grid: 10⁸ points need ≈ 3 GB (the grid); KDRC_MEMORY_LIMIT=1GB allows 1 GB"
    )
    slow = resources.Need("problem.horizon", "10⁶ stages", 10, 1e13)
    with pytest.warns(KdrcResourceWarning, match=r"problem.horizon: 10⁶ stages will take roughly"):
        resources.check([slow])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resources.check([slow], warn=False)
        with resources.warned():
            resources.check([slow])
        resources.check([resources.Need("data", "300 transitions", 10, 1e9)])


# ------------------------------------------------------------------- the library


def _no_fit(monkeypatch):
    def fail(self, transitions, **kwargs):
        raise AssertionError("the embedding was fitted")

    monkeypatch.setattr(ConditionalMeanEmbedding, "fit", fail)


def test_dp_solve_refuses_points_before_allocating(monkeypatch, tcl_cme):
    cme = tcl_cme(200, 0)
    problem = SafetyProblem(horizon=10, actions=[[0.0], [1.0]], safe_set=Box([19.0], [22.0]))
    points = np.linspace(18, 23, 2000)[:, None]
    monkeypatch.setenv("KDRC_MEMORY_LIMIT", "1MB")

    def fail(*args, **kwargs):
        raise AssertionError("the query Gram was built")

    monkeypatch.setattr(ConditionalMeanEmbedding, "query_gram", fail)
    with pytest.raises(ResourceError, match=r"^points: 2000 points need ≈ [0-9.]+ MB .*1 MB$"):
        dp.solve(problem, cme, points=points)
    monkeypatch.delenv("KDRC_MEMORY_LIMIT")
    monkeypatch.undo()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a normal small solve: no warning
        res = dp.solve(problem, cme, points=points[:50])
    assert res.values.shape == (1, 11, 50)


def test_solve_config_refuses_the_grid_before_reading_the_data(tmp_path, monkeypatch):
    _no_fit(monkeypatch)
    (tmp_path / "p.toml").write_text(EXAMPLE.replace("points = [35]", "points = [100000000]"))
    monkeypatch.setenv("KDRC_MEMORY_LIMIT", "23GB")
    # no tcl.csv exists: the refusal comes before the data are read
    with pytest.raises(ResourceError, match=r"^output.grid: 10⁸ points need ≈ \d+ GB"):
        solve_config(tmp_path / "p.toml")


# ------------------------------------------------------------------------- the CLI


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("resources")
    res = runner.invoke(app, ["simulate", "tcl", "--samples", "60", "--out", str(d / "tcl.csv")])
    assert res.exit_code == 0, res.output
    return d


def _cli(*args, env=None):
    return runner.invoke(app, [str(a) for a in args], env=env)


def _one_error_line(res, *fragments):
    assert res.exit_code == 1, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("kdrc: error: "), err
    assert "Traceback" not in res.output
    for f in fragments:
        assert f in err[0], (f, err[0])
    return err[0]


def test_cli_refuses_a_huge_grid(data, monkeypatch):
    _no_fit(monkeypatch)
    problem = data / "big.toml"
    problem.write_text(EXAMPLE.replace("points = [35]", "points = [100000000]"))
    out = data / "big"
    res = _cli("solve", problem, "--out", out, env={"KDRC_MEMORY_LIMIT": "23GB"})
    line = _one_error_line(res, "output.grid: 10⁸ points need ≈ ", "GB", "23 GB")
    assert "19 stages × 10⁸ points × 3 radii" in line
    assert not out.exists()


def test_cli_refuses_or_warns_a_long_horizon(data, monkeypatch):
    _no_fit(monkeypatch)
    problem = data / "long.toml"
    problem.write_text(EXAMPLE.replace("horizon = 18", "horizon = 100000"))
    res = _cli("solve", problem, "--out", data / "long", env={"KDRC_MEMORY_LIMIT": "200MB"})
    line = _one_error_line(res, "problem.horizon: 100000 stages need ≈ ", " MB", "200 MB")
    assert "100001 stages × 35 points × 3 radii" in line
    assert not (data / "long").exists()


def _stop(self, transitions, **kwargs):
    raise KdrcError("stopped before the fit")


def test_cli_warns_a_long_solve_in_one_line_and_not_under_quiet(data, monkeypatch):
    monkeypatch.setattr(ConditionalMeanEmbedding, "fit", _stop)
    problem = data / "longer.toml"
    problem.write_text(
        EXAMPLE.replace("horizon = 18", "horizon = 10000000").replace("[35]", "[1000]")
    )
    env = {"KDRC_MEMORY_LIMIT": "10TB"}
    res = _cli("solve", problem, "--out", data / "longer", env=env)
    assert res.exit_code == 1, res.output
    lines = [x for x in res.stderr.splitlines() if x.startswith("kdrc: ")]
    assert len(lines) == 2, res.stderr
    assert lines[0].startswith("kdrc: warning: problem.horizon: 10⁷ stages will take roughly")
    assert "flop" in lines[0]
    assert lines[1].startswith("kdrc: error: ")
    assert lines[1].endswith("longer.toml: fitting the embedding: stopped before the fit")
    res = _cli("solve", problem, "--out", data / "longer", "--quiet", env=env)
    assert res.stderr.strip().splitlines() == [lines[1]]
    assert not (data / "longer").exists()


def test_cli_counts_writing_the_result_in_the_warning(data, monkeypatch):
    # a 3-stage solve on 10⁶ points writes 1.2 × 10⁷ rows of values.csv (about 24 s at
    # CSV_ROWS_PER_SECOND): the warning says what writing adds
    monkeypatch.setattr(ConditionalMeanEmbedding, "fit", _stop)
    monkeypatch.setattr(resources, "LONG_SECONDS", 5.0)
    problem = data / "wide.toml"
    text = EXAMPLE.replace("horizon = 18", "horizon = 3").replace("[35]", "[1000000]")
    problem.write_text(text)
    res = _cli("solve", problem, "--out", data / "wide", env={"KDRC_MEMORY_LIMIT": "1TB"})
    lines = [x for x in res.stderr.splitlines() if x.startswith("kdrc: warning: ")]
    assert len(lines) == 1, res.stderr
    assert "to write the result" in lines[0] and "output.grid: 10⁶ points" in lines[0]


def test_cli_small_solve_is_not_warned(data):
    problem = data / "small.toml"
    problem.write_text(EXAMPLE.replace("horizon = 18", "horizon = 3"))
    res = _cli("solve", problem, "--out", data / "small")
    assert res.exit_code == 0, res.output
    # 60 transitions: the support warning (few effective data) is due, no resource warning
    lines = [x for x in res.stderr.splitlines() if "warning" in x]
    assert all("rest on too few data" in x for x in lines), res.stderr
    assert (data / "small" / "result.npz").exists()


def test_the_cache_budget_grows_with_the_memory_but_not_below_the_floor(monkeypatch):
    # 1.5 GiB at least; 40 % of what KDRC_MEMORY (or the machine) allows; 16 GiB at most.
    monkeypatch.setenv(resources.MEMORY_ENV, "1 GB")
    assert resources.cache_budget() == resources.CACHE_BYTES
    monkeypatch.setenv(resources.MEMORY_ENV, "20 GiB")
    assert resources.cache_budget() == int(0.4 * 20 * 2**30)
    monkeypatch.setenv(resources.MEMORY_ENV, "1 TiB")
    assert resources.cache_budget() == resources.MAX_CACHE_BYTES
    monkeypatch.setenv(resources.MEMORY_ENV, "lots")
    assert resources.cache_budget() == resources.CACHE_BYTES  # check() reports the bad value
