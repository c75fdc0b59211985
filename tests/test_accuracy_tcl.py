"""benchmarks/accuracy_tcl.py: its oracle noise laws are what they claim, and an oracle
given the true law reproduces the benchmark's ground truth."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import kdrc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
tcl = pytest.importorskip("accuracy_tcl")
accuracy = pytest.importorskip("accuracy")


def test_empirical_noise_cdf_is_the_empirical_cdf():
    # the oracle's noise law is the library's EmpiricalLaw (kdrc.embedding.additive)
    w = np.random.default_rng(0).normal(size=501)
    noise = tcl.EmpiricalLaw(w)
    x = np.concatenate([w[:20], np.linspace(-4, 4, 41)])  # at the atoms and between
    expected = (w[None, :] <= x[:, None]).mean(axis=1)
    np.testing.assert_array_equal(noise.cdf(x), expected)
    lo, hi = noise.support()
    assert noise.cdf(lo) == 0.0 and noise.cdf(hi) == 1.0


def test_kde_noise_is_the_smoothed_law():
    """The KDE's CDF is a CDF, centred on the residuals, with variance var(w) + h² (h is
    Silverman's bandwidth; the table's linear interpolation is exact to ~1e-6 here)."""
    w = np.random.default_rng(1).normal(0.0, 0.4, size=4000)
    noise = tcl.kde_noise(w)
    F = noise.cdf(noise.t)
    assert F[0] == pytest.approx(0.0, abs=1e-9) and F[-1] == pytest.approx(1.0, abs=1e-9)
    assert np.all(np.diff(F) >= -1e-12)
    dens = np.diff(F)
    mid = 0.5 * (noise.t[1:] + noise.t[:-1])
    mean = np.sum(dens * mid)
    var = np.sum(dens * (mid - mean) ** 2)
    iqr = np.subtract(*np.percentile(w, [75, 25]))
    h = 0.9 * min(w.std(ddof=1), iqr / 1.34) * w.size ** (-0.2)
    assert mean == pytest.approx(w.mean(), abs=1e-4)
    assert var == pytest.approx(w.var() + h**2, rel=1e-3)


def test_gauss_oracle_with_the_true_law_is_the_ground_truth(monkeypatch):
    """Residuals standardised to mean 0 and sd 0.4 (ddof 1) make the Gaussian oracle's law the
    true one: its values must equal the benchmark's ground truth (same grid) to rounding."""
    case = accuracy.make_case("tcl-normal", 400)
    data = kdrc.sample_transitions(case.system, 400, lower=[19], upper=[22], seed=3)
    f = case.system.mean_next(data.states, data.actions)
    w = data.next_states - f
    w = (w - w.mean()) / w.std(ddof=1) * 0.4
    data = kdrc.Transitions(data.states, data.actions, f + w)
    monkeypatch.setattr(tcl, "CELLS", 600)
    v = tcl.oracle_values(case, data, "gauss")
    g = kdrc.grid_dp(kdrc.TCL(noise=stats.norm(0, 0.4)), case.problem, 19.0, 22.0, cells=600)
    np.testing.assert_allclose(v, g.value(case.points), atol=1e-12)
    # and the empirical oracle on these 400 residuals is near it but not equal
    e = tcl.oracle_values(case, data, "empirical")
    inside = case.problem.safe_set.contains(case.points)
    gap = np.abs(e - v)[inside].mean()
    assert 0.0 < gap < 0.05
