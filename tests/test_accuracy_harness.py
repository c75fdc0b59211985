"""benchmarks/accuracy.py at reduced size: its double integrator with velocity-only noise
has a correct ground truth, and the harness's numbers are what they claim."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import kdrc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
accuracy = pytest.importorskip("accuracy")


def test_velocity_noise_draws_leave_the_position_exact():
    di = accuracy.velocity_noise_integrator(0.1)
    data = kdrc.sample_transitions(di, 2000, lower=[-1, -1], upper=[1, 1], seed=0)
    w = data.next_states - di.mean_next(data.states, data.actions)
    assert np.all(w[:, 0] == 0.0)
    assert w[:, 1].std() == pytest.approx(0.1, rel=0.05)  # 2000 draws: rel. sd 1.6 %


def test_velocity_noise_ground_truth_against_monte_carlo():
    """The grid DP with a point-mass position marginal against Monte Carlo rollouts of its
    own policy from four states on the steep band near the corners (8000 rollouts each:
    95 % half-width ≤ 0.011).  With a noise-free position the cell-centre error is O(h):
    measured at 6 transitions, the grid value lies 0.020-0.032 above its policy's Monte
    Carlo value at 200 cells and 0.003-0.018 at 400 (where the benchmark's ground truth is
    computed); hence the tolerance 0.011 + 0.035 at 200 cells.  Giving the position the
    velocity's noise instead moves these values by 0.03-0.3."""
    di = accuracy.velocity_noise_integrator(0.1)
    problem = kdrc.SafetyProblem(
        horizon=6, actions=[[-1.0], [0.0], [1.0]], safe_set=kdrc.Box((-1.0, -1.0), (1.0, 1.0))
    )
    g = kdrc.grid_dp_nd(di, problem, [-1, -1], [1, 1], 200)
    x0 = np.array([[-0.8, -0.6], [-0.7, -0.8], [0.5, 1.0], [0.8, 0.6]])
    mc = kdrc.monte_carlo(di, problem, g.policy, x0, rollouts=8000, seed=1)
    v = g.value(x0)
    assert np.all((v > 0.3) & (v < 0.8))  # not a trivial 0 or 1
    assert np.all(v >= mc.lower - 1e-9)  # a policy's value is at most the optimum
    np.testing.assert_allclose(v, mc.estimate, atol=0.011 + 0.035)


def test_harness_reduced_run(tmp_path):
    """Two data sets, m = 1200, TCL with Laplace noise: the summary's numbers agree with a
    direct computation, and the defaults' error at this size stays below 0.08 (0.03-0.05
    measured at m = 1500)."""
    rows = accuracy.main(
        [
            "--rows",
            "tcl-laplace",
            "--datasets",
            "2",
            "--samples",
            "1200",
            "--plot",
            str(tmp_path / "p.png"),
        ]
    )
    (row,) = rows
    assert row["datasets"] == 2 and row["m"] == 1200
    case = accuracy.make_case("tcl-laplace", 1200)
    truth = accuracy.ground_truth(case, 0)
    np.testing.assert_allclose(row["truth"], truth)
    run = accuracy.one_dataset(case, row["seeds"][0])
    inside = np.asarray(row["inside"])
    err = (run["values"] - truth)[inside]
    assert row["per_dataset_mae"][0] == pytest.approx(np.abs(err).mean())
    assert row["per_dataset_signed"][0] == pytest.approx(err.mean())
    assert 0 < row["mae_mean"] < 0.08
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_cwh_harness_reports_the_estimate_against_its_policys_monte_carlo():
    """benchmarks/accuracy_cwh.py at a toy size: its figures are consistent with each
    other (the signed error is the mean estimate minus the mean Monte Carlo value of the
    returned policy; |signed| ≤ MAE ≤ max; the optimism shares are fractions)."""
    cwh = pytest.importorskip("accuracy_cwh")
    (run,) = cwh.main(
        [
            "--samples",
            "250",
            "--datasets",
            "1",
            "--horizon",
            "3",
            "--points",
            "4",
            "--rollouts",
            "40",
            "--seed0",
            "7",
        ]
    )
    assert 0.0 <= abs(run["signed"]) <= run["mae"] <= run["max_abs"] <= 1.0
    assert 0.0 <= run["above_interval"] + run["below_interval"] <= 1.0
    assert run["signed"] == pytest.approx(run["mean_estimate"] - run["mean_mc"], abs=1e-12)
    assert run["mc_halfwidth"] > 0.0
