"""The example problem files under ``examples/`` solve as their comments say.

Each ``examples/tcl/*.toml`` is copied with ``examples/`` into a temporary folder, its
``tcl.csv`` made by ``kdrc simulate`` (800 transitions instead of the comments' 7000)
and its horizon shortened to 6, then solved by ``kdrc solve``: exit 0, a result that
loads back, values in [0, 1].  The certified files' values lie at or below the nominal
value of the same data (their sets contain the nominal law).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import kdrc
from kdrc.cli import app

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples" / "tcl").glob("*.toml"))
runner = CliRunner()


@pytest.fixture(scope="module")
def copy(tmp_path_factory):
    d = tmp_path_factory.mktemp("examples") / "examples"
    shutil.copytree(ROOT / "examples", d)
    res = runner.invoke(
        app,
        ["simulate", "tcl", "--samples", "800", "--seed", "0", "--out", str(d / "tcl" / "tcl.csv")],
    )
    assert res.exit_code == 0, res.output
    return d


def _solve(copy: Path, path: Path, out: Path, change=lambda t: t):
    text = change(path.read_text().replace("horizon = 18", "horizon = 6"))
    assert "horizon = 6" in text
    local = copy / "tcl" / f"_{path.name}"
    local.write_text(text)
    res = runner.invoke(app, ["solve", str(local), "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    return kdrc.load_result(out)


def test_there_are_example_problem_files():
    assert {p.name for p in EXAMPLES} >= {"problem.toml", "certified.toml", "additive.toml"}


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_each_example_solves_and_its_certificate_is_below_nominal(copy, path, tmp_path):
    result = _solve(copy, path, tmp_path / "out")
    v = result.values
    assert v.shape[0] == len(result.radii) and np.all((v >= 0.0) & (v <= 1.0))
    if 'type = "calibrated"' in path.read_text():
        nominal = _solve(
            copy,
            path,
            tmp_path / "nominal",
            lambda t: t.replace('type = "calibrated"', 'type = "nominal"').replace(
                "confidence = 0.95\n", ""
            ),
        )
        assert np.all(v[0] <= nominal.values[0] + 1e-12)
        assert v[0, 0].mean() < nominal.values[0, 0].mean()  # and not equal: a real band
