import importlib
import importlib.util
import os

import matplotlib
import numpy as np
import pytest
from scipy import stats
from threadpoolctl import threadpool_limits

from kdrc import TCL, ConditionalMeanEmbedding, Delta, Gaussian, StateActionKernel
from kdrc.reference.systems import sample_transitions

matplotlib.use("Agg")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "cvxpy: compares against cvxpy + Clarabel; skipped where cvxpy is not installed"
    )


def optional(name: str):
    """Import an optional package (an extra: pandas, gymnasium, minari, ...) or skip.

    Under ``make test`` (``KDRC_REQUIRE_EXTRAS=1``), which installs the test extra, a
    missing package is an error instead: CI never skips these tests silently.
    """
    if os.environ.get("KDRC_REQUIRE_EXTRAS") == "1":
        return importlib.import_module(name)
    return pytest.importorskip(name)


def pytest_runtest_setup(item):
    if item.get_closest_marker("cvxpy") and importlib.util.find_spec("cvxpy") is None:
        pytest.skip("cvxpy is not installed")


@pytest.fixture(autouse=True, scope="session")
def _single_threaded_blas():
    """Tests run with one BLAS thread (numpy's and scipy's OpenBLAS pools alike): on the
    2-core CI machine this keeps runtimes predictable; results do not depend on it."""
    with threadpool_limits(1):
        yield


@pytest.fixture
def rng():
    """A fresh ``numpy.random.default_rng(0)`` per test: a test's random data do not depend
    on which tests ran before it (as they do with one module-level generator)."""
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def tcl_data():
    """``tcl_data(m, seed, sd=0.4, **names)``: m transitions of the TCL with N(0, sd²) noise,
    states drawn uniformly on the safe set [19, 22] (and actions from {0, 1}).

    Cached per arguments for the session: Transitions are frozen with read-only arrays.
    ``names`` are sample_transitions' ``state_names`` / ``action_names``.
    """
    cache = {}

    def make(m: int, seed: int, sd: float = 0.4, **names):
        key = (m, seed, sd, tuple(sorted(names.items())))
        if key not in cache:
            cache[key] = sample_transitions(
                TCL(noise=stats.norm(0.0, sd)), m, lower=[19.0], upper=[22.0], seed=seed, **names
            )
        return cache[key]

    return make


@pytest.fixture(scope="session")
def tcl_cme(tcl_data):
    """``tcl_cme(m, seed, sd=0.4, **options)``: the embedding with the paper's kernel
    (Gaussian(100) on the temperature, delta on the switch) and ``options`` of
    ConditionalMeanEmbedding, fitted to ``tcl_data(m, seed, sd)``; a new fit each call."""

    def fit(m: int, seed: int, sd: float = 0.4, **options):
        kernel = StateActionKernel(Gaussian(100.0), Delta())
        return ConditionalMeanEmbedding(kernel, **options).fit(tcl_data(m, seed, sd))

    return fit


def assert_fails(res, *fragments: str) -> str:
    """A failed CLI run (typer's ``CliRunner`` result): a non-zero exit that is not the
    internal-error code 70, exactly one line on stderr, ``kdrc: error: ...``, containing
    every one of ``fragments``, and no traceback.  Returns that line."""
    assert res.exit_code not in (0, 70), res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("kdrc: error:"), err
    assert "Traceback" not in res.output
    for f in fragments:
        assert f in err, (f, err)
    return err
