"""kdrc.io.plots: each figure holds the artists its data asks for.

The independent answer is the result itself: the plotted line data, mesh arrays and
shaded spans are compared with ``result.values``, ``result.policy_index`` and the
problem's boxes (exact equality: plotting copies the numbers, it computes nothing).
"""

from types import SimpleNamespace

import matplotlib.image
import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.collections import PathCollection, QuadMesh
from matplotlib.patches import Rectangle

from kdrc import (
    SYSTEMS,
    Box,
    ConditionalMeanEmbedding,
    CostProblem,
    Delta,
    Gaussian,
    MMDBall,
    QuadraticCost,
    ReachAvoidProblem,
    SafetyProblem,
    StateActionKernel,
    sample_transitions,
    solve,
)
from kdrc.core.errors import InputError, ResultError
from kdrc.io.plots import (
    new_figure,
    plot_policy,
    plot_reproduce,
    plot_validation,
    plot_validation_scatter,
    plot_values,
    save_figure,
    save_result_figures,
)

RADII = (0.0, 0.01, 0.05)
SAFE = Box((19.0,), (22.0,))
TARGET = Box((20.0,), (21.0,))
ACTIONS = [[0.0], [1.0]]
POINTS = np.linspace(22.5, 18.5, 9)[:, None]  # descending: the plots must sort
DI_SAFE = Box((-0.8, -0.8), (0.8, 0.8))


@pytest.fixture(scope="module")
def cme(tcl_data):
    tr = tcl_data(150, seed=1, state_names=("temp",), action_names=("on",))
    return ConditionalMeanEmbedding(StateActionKernel(Gaussian(100.0), Delta())).fit(tr)


@pytest.fixture(scope="module")
def safety(cme):
    problem = SafetyProblem(horizon=3, actions=ACTIONS, safe_set=SAFE)
    return solve(problem, cme, MMDBall(RADII), points=POINTS)


@pytest.fixture(scope="module")
def results_2d():
    """The double integrator (safe set [-1, 1]², three accelerations): one result on a
    4 x 3 tensor grid given in reverse order, one on scattered points."""
    di = SYSTEMS["double-integrator"]
    tr = sample_transitions(
        di(), 90, lower=di.lower, upper=di.upper, seed=2, state_names=di.state_names
    )
    kernel = StateActionKernel(Gaussian(25.0), Delta())
    cme = ConditionalMeanEmbedding(kernel, regularization=0.2, bandwidth=None).fit(tr)
    prob = SafetyProblem(horizon=2, actions=di().actions, safe_set=DI_SAFE)
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 4), np.linspace(-1, 1, 3), indexing="ij"), -1)
    grid = solve(prob, cme, MMDBall((0.0, 0.01)), points=g.reshape(-1, 2)[::-1])
    pts = [[-0.5, 0.3], [0.0, 0.0], [0.7, -0.9]]
    return grid, solve(prob, cme, MMDBall((0.0, 0.01)), points=pts)


def _spans(ax):
    """(x0, x1, label) of the axvspan rectangles (matplotlib >= 3.9 makes Rectangles)."""
    return sorted(
        (p.get_x(), p.get_x() + p.get_width(), p.get_label())
        for p in ax.patches
        if isinstance(p, Rectangle)
    )


# ---------------------------------------------------------------- plot_values


def test_values_1d_one_sorted_line_per_radius_and_the_safe_set_shaded(safety):
    _, ax = new_figure()
    assert plot_values(safety, ax=ax) is ax
    assert len(ax.lines) == len(RADII)
    order = np.argsort(POINTS[:, 0])
    for i, (line, r) in enumerate(zip(ax.lines, RADII, strict=True)):
        assert line.get_label() == f"ε = {r:g}"
        np.testing.assert_array_equal(line.get_xdata(), POINTS[order, 0])
        np.testing.assert_array_equal(line.get_ydata(), safety.values[i, 0][order])
    assert _spans(ax) == [(19.0, 22.0, "safe set S")]
    assert ax.get_xlabel() == "temp" and ax.get_ylabel() == "safety probability"
    assert ax.get_title() == "value at stage 0"
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["safe set S", "ε = 0", "ε = 0.01", "ε = 0.05"]


def test_values_1d_options(safety):
    _, ax = new_figure()
    plot_values(safety, ax=ax, stage=2, shade=False, legend=False, title="late")
    assert _spans(ax) == [] and ax.get_legend() is None and ax.get_title() == "late"
    order = np.argsort(POINTS[:, 0])
    np.testing.assert_array_equal(ax.lines[1].get_ydata(), safety.values[1, 2][order])
    # the last stage N = 3 is the terminal indicator of the safe set
    _, ax = new_figure()
    plot_values(safety, ax=ax, stage=3)
    want = SAFE.contains(POINTS[order]).astype(float)
    np.testing.assert_array_equal(ax.lines[0].get_ydata(), want)
    for stage in (-1, 4):
        with pytest.raises(InputError, match=r"stage must be in 0\.\.3, got"):
            plot_values(safety, ax=ax, stage=stage)


def test_values_1d_reach_avoid_shades_the_target_and_cost_has_its_label(cme):
    ra = ReachAvoidProblem(horizon=2, actions=ACTIONS, safe_set=SAFE, target=TARGET)
    res = solve(ra, cme, MMDBall((0.0,)), points=POINTS)
    _, ax = new_figure()
    plot_values(res, ax=ax)
    assert _spans(ax) == [(19.0, 22.0, "safe set S"), (20.0, 21.0, "target T")]
    assert ax.get_ylabel() == "reach-avoid probability" and len(ax.lines) == 1
    cost = CostProblem(horizon=2, actions=ACTIONS, stage_cost=QuadraticCost((20.5,), 1.0))
    res = solve(cost, cme, MMDBall((0.0, 0.01)), points=POINTS)
    _, ax = new_figure()
    plot_values(res, ax=ax)
    assert ax.get_ylabel() == "cost" and _spans(ax) == [] and len(ax.lines) == 2


def test_values_2d_grid_mesh_matches_the_values(results_2d):
    grid, _ = results_2d
    fig, ax = new_figure()
    plot_values(grid, ax=ax, radius=0.01)
    (mesh,) = [c for c in ax.collections if isinstance(c, QuadMesh)]
    # Z[iy, ix] is the value at (xs[ix], ys[iy]), whatever order the points came in
    Z = np.asarray(mesh.get_array()).reshape(3, 4)
    P = grid.points
    xs, ys = np.unique(P[:, 0]), np.unique(P[:, 1])
    for g, (x, y) in enumerate(P):
        assert Z[np.searchsorted(ys, y), np.searchsorted(xs, x)] == grid.values[1, 0, g]
    assert ax.get_title() == "ε = 0.01"
    assert len(fig.axes) == 2 and fig.axes[1].get_ylabel() == "safety probability"  # colorbar
    (box,) = [p for p in ax.patches if isinstance(p, Rectangle)]  # the safe set outlined
    assert not box.get_fill()
    assert (box.get_x(), box.get_y()) == (-0.8, -0.8)
    assert (box.get_width(), box.get_height()) == (1.6, 1.6)  # 0.8 - (-0.8) is exact
    assert ax.get_xlabel() == "pos" and ax.get_ylabel() == "vel"
    with pytest.raises(
        InputError, match=r"radius 0\.5 was not solved; solved radii: \[0\.0, 0\.01"
    ):
        plot_values(grid, ax=ax, radius=0.5)


def test_values_2d_scattered_points_are_a_scatter(results_2d):
    _, scattered = results_2d
    _, ax = new_figure()
    plot_values(scattered, ax=ax)
    (sc,) = [c for c in ax.collections if isinstance(c, PathCollection)]
    np.testing.assert_array_equal(sc.get_offsets(), scattered.points)
    np.testing.assert_array_equal(sc.get_array(), scattered.values[0, 0])
    assert not [c for c in ax.collections if isinstance(c, QuadMesh)]


def test_values_without_ax_uses_a_new_pyplot_axes(safety):
    import matplotlib.pyplot as plt

    ax = plot_values(safety)
    try:
        assert isinstance(ax, Axes) and len(ax.lines) == len(RADII)
    finally:
        plt.close(ax.figure)


def test_results_that_cannot_be_plotted(safety):
    from dataclasses import replace

    _, ax = new_figure()
    empty = replace(safety, points=np.zeros((0, 1)), values=safety.values[:, :, :0])
    with pytest.raises(InputError, match="no output points to plot"):
        plot_values(empty, ax=ax)
    three = replace(safety, points=np.zeros((4, 3)))
    with pytest.raises(InputError, match="plots need 1-D or 2-D states, this result has 3-D"):
        plot_values(three, ax=ax)
    with pytest.raises(InputError, match="plots need 1-D or 2-D states"):
        plot_policy(three, ax=ax)


# ---------------------------------------------------------------- plot_policy


def test_policy_1d_mesh_is_the_policy_index_over_stage_and_state(safety):
    _, ax = new_figure()
    assert plot_policy(safety, ax=ax, radius=0.05) is ax
    (mesh,) = [c for c in ax.collections if isinstance(c, QuadMesh)]
    order = np.argsort(POINTS[:, 0])
    want = safety.policy_index[2][:, order].T  # (state, stage)
    np.testing.assert_array_equal(np.asarray(mesh.get_array()).reshape(want.shape), want)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["on = 0", "on = 1"]
    assert sorted(line.get_ydata()[0] for line in ax.lines) == [19.0, 22.0]  # safe set edges
    assert ax.get_xlabel() == "stage" and ax.get_ylabel() == "temp"
    assert ax.get_title() == "policy (ε = 0.05)"


def test_policy_2d_grid_and_scatter(results_2d):
    grid, scattered = results_2d
    _, ax = new_figure()
    plot_policy(grid, ax=ax, stage=1, title="t")
    (mesh,) = [c for c in ax.collections if isinstance(c, QuadMesh)]
    assert sorted(np.asarray(mesh.get_array()).ravel()) == sorted(grid.policy_index[0, 1])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["a0 = -1", "a0 = 0", "a0 = 1"]
    assert ax.get_title() == "t"
    _, ax = new_figure()
    plot_policy(scattered, ax=ax)
    (sc,) = [c for c in ax.collections if isinstance(c, PathCollection)]
    np.testing.assert_array_equal(sc.get_array(), scattered.policy_index[0, 0])


def test_policy_labels_of_vector_actions(results_2d):
    from dataclasses import replace

    grid, _ = results_2d
    two = SafetyProblem(horizon=2, actions=[[0, 1], [1.5, 0], [0, 0]], safe_set=DI_SAFE)
    _, ax = new_figure()
    plot_policy(replace(grid, problem=two), ax=ax)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["(0, 1)", "(1.5, 0)", "(0, 0)"]


# ------------------------------------------------------ figures of many panels


def _mc(estimate, half):
    e = np.asarray(estimate, float)
    return SimpleNamespace(estimate=e, lower=e - half, upper=e + half)


def test_reproduce_one_panel_per_method_with_its_curves():
    grid = np.linspace(19, 22, 5)
    methods = {
        "nominal": ((0.0,), np.full((1, 5), 0.5)),
        "mmd-ball": ((0.0, 0.01), np.vstack([np.full(5, 0.6), np.full(5, 0.4)])),
    }
    truth = (np.linspace(19, 22, 50), np.full(50, 0.55))
    errors = {"nominal": [0.05], "mmd-ball": [0.05, 0.125], "moment": [0.2]}
    refs = {"moment": (np.full(5, 0.3), "tab:red")}
    fig = plot_reproduce(grid, methods, truth, (19.0, 22.0), errors=errors, references=refs)
    axes = fig.axes
    assert [ax.get_title() for ax in axes] == ["nominal", "mmd-ball"]
    # radii + the reference + the ground truth
    assert [len(ax.lines) for ax in axes] == [3, 4]
    labels = [line.get_label() for line in axes[1].lines]
    assert labels == [
        "ε = 0  (MAE 0.050)",
        "ε = 0.01  (MAE 0.125)",
        "moment  (MAE 0.200)",
        "ground truth",
    ]
    np.testing.assert_array_equal(axes[1].lines[1].get_ydata(), methods["mmd-ball"][1][1])
    assert all(_spans(ax) == [(19.0, 22.0, "safe set S")] for ax in axes)
    assert axes[0].get_ylabel() == "safety probability (stage 0)"
    # without truth, errors or references: only the radii
    fig = plot_reproduce(grid, methods, None, (19.0, 22.0))
    assert [len(ax.lines) for ax in fig.axes] == [1, 2]
    assert fig.axes[1].lines[0].get_label() == "ε = 0"


def test_validation_one_panel_per_radius_with_error_bars(safety):
    grid = np.linspace(19, 22, 4)
    computed = np.array([[0.2, 0.4, 0.6, 0.8], [0.1, 0.3, 0.5, 0.7]])
    mc = [_mc(c + 0.01, 0.05) for c in computed]
    fig = plot_validation(grid, (0.0, 0.01), computed, mc, computed - 0.02, None, safety.problem)
    assert [ax.get_title() for ax in fig.axes] == ["ε = 0", "ε = 0.01"]
    for i, ax in enumerate(fig.axes):
        (bars,) = ax.containers  # the Monte Carlo error bars
        np.testing.assert_allclose(bars.lines[0].get_ydata(), mc[i].estimate, rtol=1e-15)
        assert [line.get_label() for line in ax.lines if not line.get_label().startswith("_")] == [
            "computed (kernel DP)",
            "policy, exact",
        ]
        assert _spans(ax) == [(19.0, 22.0, "safe set S")]
    assert fig.axes[0].get_ylabel() == "safety probability"
    fig = plot_validation(grid, (0.0,), computed, mc, None, (grid, computed[0]), safety.problem)
    labels = [line.get_label() for line in fig.axes[0].lines]
    assert "optimum, exact" in labels and "policy, exact" not in labels


def test_validation_scatter_has_the_diagonal(safety):
    computed = np.array([[0.2, 0.5, 0.9]])
    mc = [_mc([0.25, 0.45, 0.95], 0.04)]
    fig = plot_validation_scatter((0.0,), computed, mc, computed, safety.problem)
    (ax,) = fig.axes
    diagonal = [line for line in ax.lines if line.get_linestyle() == "--"]
    (d,) = diagonal
    np.testing.assert_array_equal(d.get_xdata(), d.get_ydata())
    # it spans the computed values and the intervals: [min(0.2, 0.21), max(0.9, 0.99)]
    # padded by 3 % of the width
    lo, hi = 0.2, 0.99
    pad = 0.03 * (hi - lo)
    np.testing.assert_allclose(d.get_xdata(), [lo - pad, hi + pad], rtol=1e-12)
    assert ax.get_xlabel() == "computed safety probability (kernel DP)"
    assert ax.get_ylabel() == "safety probability of the policy"


# --------------------------------------------------------------- files


def test_new_figure_shapes():
    fig, ax = new_figure()
    assert isinstance(ax, Axes) and type(fig.canvas).__name__ == "FigureCanvasAgg"
    _, axes = new_figure(3, 2)
    assert axes.shape == (6,)


def test_save_figure_writes_a_png_atomically(tmp_path, safety):
    fig, ax = new_figure(size=(2.0, 1.5))
    plot_values(safety, ax=ax)
    path = tmp_path / "v.png"
    path.write_bytes(b"old")
    out = save_figure(fig, path, dpi=50)
    assert out == path
    data = path.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 1000
    assert matplotlib.image.imread(path).shape[:2] == (75, 100)  # 1.5 x 2 inches at 50 dpi
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.png"]  # no temporary left
    # the format follows the suffix
    svg = save_figure(fig, tmp_path / "v.svg")
    assert b"<svg" in svg.read_bytes()[:1000]
    # an unwritable destination leaves nothing behind
    with pytest.raises(ResultError, match="cannot write"):
        save_figure(fig, tmp_path / "missing" / "v.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.png", "v.svg"]


def test_save_result_figures(tmp_path, safety):
    names = save_result_figures(safety, tmp_path)
    assert names == ["value_function.png", "policy.png"]
    for n in names:
        assert (tmp_path / n).read_bytes().startswith(b"\x89PNG")


def test_unbounded_sets_are_drawn_over_the_points_without_warnings(cme, results_2d):
    # a safe set of ±1e308 (or one side unbounded) once made matplotlib overflow in its
    # transforms (RuntimeWarnings) and squash the curves; it is clipped to the window
    # of the points (their span, 5 % wider), and edges that clipping made are not drawn
    import warnings

    wide = SafetyProblem(horizon=2, actions=ACTIONS, safe_set=Box((-1e308,), (20.0,)))
    one_d = solve(wide, cme, MMDBall((0.0,)), points=POINTS)
    grid, _ = results_2d
    di = SafetyProblem(
        horizon=2, actions=grid.problem.actions, safe_set=Box((-1e308, -0.5), (1e308, 1e308))
    )
    two_d = solve(di, grid.cme, MMDBall((0.0,)), points=grid.points)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, ax = new_figure()
        plot_values(one_d, ax=ax)
        assert _spans(ax) == [(18.3, 20.0, "safe set S")]  # 18.5 - 0.05 * 4
        assert ax.get_xlim()[0] > 18.0
        _, ax = new_figure()
        plot_policy(one_d, ax=ax)
        assert [line.get_ydata()[0] for line in ax.lines] == [20.0]  # only the real bound
        _, ax = new_figure()
        plot_values(two_d, ax=ax)
        edges = [(tuple(ln.get_xdata()), tuple(ln.get_ydata())) for ln in ax.lines]
        assert edges == [((-1.1, 1.1), (-0.5, -0.5))]  # the one finite edge, y = -0.5
        assert not [p for p in ax.patches if isinstance(p, Rectangle)]
        assert ax.get_ylim()[1] < 2.0


def test_1d_plots_of_many_points_draw_an_even_sample_with_both_ends(safety):
    # many output points: the curve and the policy mesh are thinned to MAX_PLOT_POINTS
    # in sorted order (both ends kept); every drawn value is the result's own
    import dataclasses

    from kdrc.io.plots import MAX_PLOT_POINTS

    G = 3 * MAX_PLOT_POINTS + 7
    rng = np.random.default_rng(0)
    P = rng.uniform(18.0, 23.0, (G, 1))
    R, N1 = safety.values.shape[:2]
    many = dataclasses.replace(
        safety,
        points=P,
        values=rng.uniform(0, 1, (R, N1, G)),
        policy_index=rng.integers(0, 2, (R, N1 - 1, G)),
    )
    _, ax = new_figure()
    plot_values(many, ax=ax)
    x = ax.lines[0].get_xdata()
    assert len(x) <= MAX_PLOT_POINTS and (x[0], x[-1]) == (P.min(), P.max())
    assert np.all(np.diff(x) >= 0)
    idx = np.searchsorted(np.sort(P[:, 0]), x)
    order = np.argsort(P[:, 0], kind="stable")
    np.testing.assert_array_equal(ax.lines[0].get_ydata(), many.values[0, 0][order[idx]])
    _, ax = new_figure()
    plot_policy(many, ax=ax)
    (mesh,) = [c for c in ax.collections if isinstance(c, QuadMesh)]
    assert mesh.get_array().size == (N1 - 1) * len(x)


def test_sets_without_radii_are_labelled_by_the_set_not_by_a_radius(cme):
    # nominal and calibrated solve one "radius" 0: the legend and the policy's title name
    # the set (a certificate at confidence 0.95 is not "ε = 0"); sets with radii keep ε
    from kdrc import Calibrated, Nominal

    prob = SafetyProblem(horizon=3, actions=ACTIONS, safe_set=SAFE)
    for amb, want in (
        (Nominal(), "nominal"),
        (Calibrated(confidence=0.9), "calibrated (0.9)"),
        (MMDBall((0.02,)), "ε = 0.02"),
    ):
        res = solve(prob, cme, amb, points=POINTS)
        _, ax = new_figure()
        plot_values(res, ax=ax)
        assert [line.get_label() for line in ax.lines] == [want]
        _, ax = new_figure()
        plot_policy(res, ax=ax)
        assert ax.get_title() == f"policy ({want})"
