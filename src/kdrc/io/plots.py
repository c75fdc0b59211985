"""Figures: value functions, policies, the reproduced experiment and validations.

Every function draws on a given matplotlib ``Axes`` (or a new one when
``ax`` is None) and returns it.  Files are written through
:class:`matplotlib.figure.Figure` with the Agg canvas, so no display and no
global pyplot state are needed.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from kdrc.core.errors import InputError

__all__ = [
    "new_figure",
    "plot_policy",
    "plot_reproduce",
    "plot_validation",
    "plot_validation_scatter",
    "plot_values",
    "save_figure",
    "save_result_figures",
    "set_label",
]

_SAFE = {"color": "tab:green", "alpha": 0.12}
_TARGET = {"color": "tab:orange", "alpha": 0.2}
_BELOW = {
    "loc": "upper center",
    "bbox_to_anchor": (0.5, -0.16),
    "ncol": 2,
    "fontsize": "small",
    "frameon": False,
}


def new_figure(ncols: int = 1, nrows: int = 1, *, size: tuple[float, float] | None = None):
    """A Figure (Agg canvas, no pyplot) and its axes (a single Axes when 1×1)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size or (6.4 * ncols, 4.4 * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, (axes[0, 0] if axes.size == 1 else axes.ravel())


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a figure atomically (temporary file + rename)."""
    import io

    from kdrc.io.tables import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def _axes(ax):
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.subplots(layout="constrained")[1]


#: 1-D plots draw at most this many points (evenly spaced in sorted order, both ends
#: kept): a figure a few hundred pixels wide shows no more, and a policy mesh over
#: 10⁶ points would take more memory than the solve.
MAX_PLOT_POINTS = 4000


def _sorted_sample(x: np.ndarray, limit: int = MAX_PLOT_POINTS) -> np.ndarray:
    """Indices that sort ``x``, thinned evenly to at most ``limit`` (ends kept)."""
    order = np.argsort(x, kind="stable")
    if order.size <= limit:
        return order
    return order[np.unique(np.linspace(0, order.size - 1, limit).round().astype(int))]


def _window(points, dim: int) -> tuple[float, float]:
    """The span of the plotted points along ``dim``, widened by 5 % on each side (by
    0.5, or 5 % of the magnitude, when the points do not spread)."""
    x = np.asarray(points, dtype=float).reshape(len(points), -1)[:, dim]
    lo, hi = float(x.min()), float(x.max())
    pad = 0.05 * (hi - lo) if hi > lo else max(0.05 * abs(lo), 0.5)
    return lo - pad, hi + pad


def _clipped(s, dim: int, points) -> tuple[float, float] | None:
    """A set's interval along ``dim``, clipped to the window of the points: a set
    of ±1e308 is drawn over the plot, not at its own (overflowing) scale.  ``None``
    when it misses the window."""
    lo, hi = _window(points, dim)
    a, b = max(float(s.lower[dim]), lo), min(float(s.upper[dim]), hi)
    return (a, b) if a < b else None


def _boxes(problem, names):
    for name in names:
        s = getattr(problem, name, None)
        if s is not None and hasattr(s, "lower"):
            yield name, s


def _shade(ax, problem, points, dim: int = 0) -> None:
    styles = {"safe_set": (_SAFE, "safe set S"), "target": (_TARGET, "target T")}
    for name, s in _boxes(problem, styles):
        span = _clipped(s, dim, points)
        if span is not None:
            style, label = styles[name]
            ax.axvspan(*span, label=label, zorder=0, lw=0, **style)


def _outline(ax, problem, points) -> None:
    """The edges of the safe set (and target) that lie in the window of the points;
    an edge a set's clipping made (an unbounded side) is not drawn."""
    from matplotlib.patches import Rectangle

    colors = {"safe_set": "tab:green", "target": "tab:orange"}
    for name, s in _boxes(problem, colors):
        x, y = _clipped(s, 0, points), _clipped(s, 1, points)
        if x is None or y is None:
            continue
        if x == (s.lower[0], s.upper[0]) and y == (s.lower[1], s.upper[1]):
            w, h = x[1] - x[0], y[1] - y[0]
            ax.add_patch(Rectangle((x[0], y[0]), w, h, fill=False, ec=colors[name], lw=2))
            continue
        for k, (own_x, own_y) in enumerate(((s.lower[0], s.lower[1]), (s.upper[0], s.upper[1]))):
            if own_x == x[k]:  # the vertical edge at this end of x is the set's own
                ax.plot([x[k], x[k]], y, color=colors[name], lw=2)
            if own_y == y[k]:
                ax.plot(x, [y[k], y[k]], color=colors[name], lw=2)


def set_label(result, radius: float) -> str:
    """A result's series label: ``ε = r`` for a set with radii; the set itself for one
    without (``nominal``; ``calibrated (0.95)``: its confidence), whose single radius is 0."""
    amb = getattr(result, "ambiguity", None)
    name = getattr(amb, "name", None)
    if name == "calibrated":
        return f"calibrated ({amb.confidence:g})"
    if name == "nominal":
        return "nominal"
    return f"ε = {radius:g}"


def _value_label(problem) -> str:
    kind = getattr(problem, "kind", "safety")
    return {"safety": "safety probability", "reach-avoid": "reach-avoid probability"}.get(
        kind, "cost"
    )


def _check_points(result) -> int:
    P = np.asarray(result.points)
    if P.size == 0:
        raise InputError("the result has no output points to plot (solve with points=...)")
    if P.shape[1] > 2:
        raise InputError(f"plots need 1-D or 2-D states, this result has {P.shape[1]}-D states")
    return P.shape[1]


def _is_grid_2d(P: np.ndarray) -> bool:
    """Whether 2-D points are exactly a tensor grid (each pair of axis values once)."""
    xs, ys = np.unique(P[:, 0]), np.unique(P[:, 1])
    return xs.size * ys.size == P.shape[0] and np.unique(P, axis=0).shape[0] == P.shape[0]


def _grid_2d(P: np.ndarray, z: np.ndarray):
    xs, ys = np.unique(P[:, 0]), np.unique(P[:, 1])
    if xs.size * ys.size != P.shape[0]:
        raise InputError("2-D plots need the output points to form a grid")
    order = np.lexsort((P[:, 1], P[:, 0]))
    return xs, ys, z[order].reshape(xs.size, ys.size).T


def plot_values(
    result,
    ax=None,
    *,
    stage: int = 0,
    radius: float | None = None,
    shade: bool = True,
    legend: bool = True,
    title: str | None = None,
):
    """Value function at the output points.

    1-D states: one curve per radius against the state, the safe set (and
    target) shaded.  2-D states: a colour map of one ``radius`` (default the
    first) with the safe set outlined.

    Parameters
    ----------
    result : DPResult
    ax : matplotlib Axes, optional
    stage : int
        0 (default) is the initial stage.
    radius : float, optional
        2-D only: the radius shown.

    Returns
    -------
    matplotlib Axes
    """
    d = _check_points(result)
    N = result.values.shape[1] - 1
    if not 0 <= stage <= N:
        raise InputError(f"stage must be in 0..{N}, got {stage}")
    ax = _axes(ax)
    tr = result.transitions
    P = np.asarray(result.points)
    if d == 1:
        if shade:
            _shade(ax, result.problem, P)
        x = P[:, 0]
        order = _sorted_sample(x)
        for i, r in enumerate(result.radii):
            label = set_label(result, r)
            ax.plot(x[order], result.values[i, stage][order], marker="o", ms=3, label=label)
        ax.set_xlabel(tr.state_names[0])
        ax.set_ylabel(_value_label(result.problem))
        if legend:
            ax.legend(loc="best", fontsize="small")
    else:
        i = result._radius_index(radius, None)
        z = result.values[i, stage]
        if _is_grid_2d(P):
            xs, ys, Z = _grid_2d(P, z)
            mesh = ax.pcolormesh(xs, ys, Z, shading="nearest", cmap="viridis")
        else:  # scattered output points
            mesh = ax.scatter(P[:, 0], P[:, 1], c=z, s=18, cmap="viridis", edgecolors="none")
        ax.figure.colorbar(mesh, ax=ax, label=_value_label(result.problem))
        if shade:
            _outline(ax, result.problem, P)
        ax.set_xlabel(tr.state_names[0])
        ax.set_ylabel(tr.state_names[1])
        title = title or set_label(result, result.radii[i])
    ax.set_title(title if title is not None else f"value at stage {stage}")
    ax.grid(alpha=0.3)
    return ax


def _action_labels(result) -> list[str]:
    names = result.transitions.action_names
    out = []
    for a in result.problem.action_array:
        if len(a) == 1:
            out.append(f"{names[0]} = {a[0]:g}")
        else:
            out.append("(" + ", ".join(f"{v:g}" for v in a) + ")")
    return out


def plot_policy(result, ax=None, *, radius: float | None = None, stage: int = 0, title=None):
    """The policy at the output points.

    1-D states: the action index over (stage, state), one colour per action.
    2-D states: the action over the state grid at ``stage``.

    Returns
    -------
    matplotlib Axes
    """
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch

    d = _check_points(result)
    ax = _axes(ax)
    i = result._radius_index(radius, None)
    pol = result.policy_index[i]  # (N, G)
    M = result.problem.action_array.shape[0]
    colors = [f"C{j % 10}" for j in range(M)]
    cmap = ListedColormap(colors)
    norm = BoundaryNorm(np.arange(M + 1) - 0.5, M)
    tr = result.transitions
    P = np.asarray(result.points)
    if d == 1:
        x = P[:, 0]
        order = _sorted_sample(x)
        stages = np.arange(pol.shape[0])
        ax.pcolormesh(stages, x[order], pol[:, order].T, cmap=cmap, norm=norm, shading="nearest")
        ax.set_xlabel("stage")
        ax.set_ylabel(tr.state_names[0])
        _hlines(ax, result.problem, P)
    else:
        if _is_grid_2d(P):
            xs, ys, Z = _grid_2d(P, pol[stage])
            ax.pcolormesh(xs, ys, Z, cmap=cmap, norm=norm, shading="nearest")
        else:  # scattered output points
            ax.scatter(P[:, 0], P[:, 1], c=pol[stage], s=18, cmap=cmap, norm=norm)
        _outline(ax, result.problem, P)
        ax.set_xlabel(tr.state_names[0])
        ax.set_ylabel(tr.state_names[1])
    handles = [
        Patch(color=c, label=lab) for c, lab in zip(colors, _action_labels(result), strict=True)
    ]
    ax.legend(handles=handles, loc="upper right", fontsize="small", framealpha=0.8)
    ax.set_title(title if title is not None else f"policy ({set_label(result, result.radii[i])})")
    return ax


def _hlines(ax, problem, points) -> None:
    s = getattr(problem, "safe_set", None)
    if s is not None and hasattr(s, "lower"):
        lo, hi = _window(points, 0)
        for v in (s.lower[0], s.upper[0]):
            if lo <= v <= hi:  # a bound off the plot would stretch its axis
                ax.axhline(v, color="k", lw=1, ls="--")


def save_result_figures(result, directory: str | os.PathLike) -> list[str]:
    """Write ``value_function.png`` and ``policy.png`` of a result; return the names."""
    directory = Path(directory)
    fig, ax = new_figure()
    plot_values(result, ax=ax)
    save_figure(fig, directory / "value_function.png")
    names = ["value_function.png"]
    if result.policy_index.shape[1] > 0:
        fig, ax = new_figure()
        plot_policy(result, ax=ax)
        save_figure(fig, directory / "policy.png")
        names.append("policy.png")
    return names


def plot_reproduce(
    grid: np.ndarray,
    methods: Mapping[str, tuple[Sequence[float], np.ndarray]],
    truth: tuple[np.ndarray, np.ndarray] | None,
    safe_set: tuple[float, float],
    *,
    xlabel: str = "temperature x [°C]",
    errors: Mapping[str, Sequence[float]] | None = None,
    references: Mapping[str, tuple[np.ndarray, str]] | None = None,
):
    """The figure of the reproduced experiment: one panel per method.

    Parameters
    ----------
    grid : (G,) array
        Output states.
    methods : mapping name -> (radii, values (R, G))
    truth : (x (K,), v (K,)), optional
        Ground truth, drawn as a black line in every panel.
    safe_set : (lower, upper)
    errors : mapping name -> MAE per radius, optional
        Shown in the legend (a reference's first entry is its MAE).
    references : mapping name -> (values (G,), colour), optional
        Other methods drawn as one curve in every panel (e.g. the moment set
        of Yang 2018 in red), with ``name`` as the legend entry.

    Returns
    -------
    matplotlib Figure
    """
    fig, axes = new_figure(len(methods), size=(6.0 * len(methods), 4.4))
    axes = np.atleast_1d(axes)
    for ax, (name, (radii, values)) in zip(axes, methods.items(), strict=True):
        ax.axvspan(*safe_set, label="safe set S", zorder=0, lw=0, **_SAFE)
        for i, r in enumerate(radii):
            lab = f"ε = {r:g}"
            if errors is not None:
                lab += f"  (MAE {errors[name][i]:.3f})"
            ax.plot(grid, values[i], marker="o", ms=3.5, label=lab)
        for ref_name, (ref_values, colour) in (references or {}).items():
            lab = ref_name
            if errors is not None and ref_name in errors:
                lab += f"  (MAE {errors[ref_name][0]:.3f})"
            ax.plot(grid, ref_values, color=colour, lw=1.8, marker="s", ms=3, label=lab)
        if truth is not None:
            ax.plot(*truth, color="k", lw=1.5, ls="--", label="ground truth")
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylim(-0.03, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(**_BELOW)
    axes[0].set_ylabel("safety probability (stage 0)")
    return fig


def plot_validation(
    grid: np.ndarray,
    radii: Sequence[float],
    computed: np.ndarray,
    mc: Sequence,
    policy_values: np.ndarray | None,
    optimum: tuple[np.ndarray, np.ndarray] | None,
    problem,
    *,
    xlabel: str = "state",
):
    """Computed values against Monte Carlo rollouts and the exact ground truth.

    One panel per radius: the kernel DP's value, the Monte Carlo estimate of
    the same policy with its confidence interval, the exact value of the
    policy (grid DP, if given) and the optimal value (if given).

    Returns
    -------
    matplotlib Figure
    """
    R = len(radii)
    fig, axes = new_figure(R, size=(5.2 * R, 4.2))
    axes = np.atleast_1d(axes)
    for i, ax in enumerate(axes):
        _shade(ax, problem, np.asarray(grid).reshape(len(grid), -1))
        ax.plot(grid, computed[i], marker="o", ms=3, label="computed (kernel DP)")
        m = mc[i]
        yerr = np.vstack([m.estimate - m.lower, m.upper - m.estimate])
        ax.errorbar(grid, m.estimate, yerr=yerr, fmt="s", ms=3, capsize=2, label="Monte Carlo")
        if policy_values is not None:
            ax.plot(grid, policy_values[i], lw=1.2, label="policy, exact")
        if optimum is not None:
            ax.plot(*optimum, color="k", ls="--", lw=1.2, label="optimum, exact")
        ax.set_title(f"ε = {radii[i]:g}")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        ax.legend(**_BELOW)
    axes[0].set_ylabel(_value_label(problem))
    return fig


def plot_validation_scatter(
    radii: Sequence[float],
    computed: np.ndarray,
    mc: Sequence,
    policy_values: np.ndarray | None,
    problem,
):
    """Computed values against Monte Carlo rollouts at any state dimension.

    One panel per radius: the Monte Carlo estimate of the policy (with its
    confidence interval) against the kernel DP's value at each output point,
    and the exact value of the policy (if given); on the diagonal the
    computed value is what the policy achieves.

    Parameters
    ----------
    radii : sequence of float
    computed : (R, G) array
        Stage-0 values of the kernel DP at the output points.
    mc : sequence of MonteCarloResult
        One per radius, at the same points.
    policy_values : (R, G) array, optional
        Exact values of the same policies (grid DP).
    problem
        For the axis labels.

    Returns
    -------
    matplotlib Figure
    """
    R = len(radii)
    fig, axes = new_figure(R, size=(4.8 * R, 4.6))
    axes = np.atleast_1d(axes)
    label = _value_label(problem)
    for i, ax in enumerate(axes):
        c = np.asarray(computed[i])
        m = mc[i]
        yerr = np.vstack([m.estimate - m.lower, m.upper - m.estimate])
        ax.errorbar(
            c, m.estimate, yerr=yerr, fmt="o", ms=3, capsize=1.5, alpha=0.7, label="Monte Carlo"
        )
        if policy_values is not None:
            ax.plot(c, policy_values[i], "x", ms=4, color="k", label="policy, exact")
        lo = float(min(c.min(), m.lower.min()))
        hi = float(max(c.max(), m.upper.max()))
        pad = 0.03 * max(hi - lo, 1e-9)
        ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="0.4", lw=1, ls="--")
        ax.set_title(f"ε = {radii[i]:g}")
        ax.set_xlabel(f"computed {label} (kernel DP)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize="small")
    axes[0].set_ylabel(f"{label} of the policy")
    return fig
