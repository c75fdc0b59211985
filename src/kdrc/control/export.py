"""A result leaves kdrc: a policy file, a DataFrame, an xarray Dataset, a short repr.

Behind :meth:`DPResult.export_policy <kdrc.control.result.DPResult.export_policy>`,
:meth:`~kdrc.control.result.DPResult.to_dataframe`,
:meth:`~kdrc.control.result.DPResult.to_xarray` and the result's ``repr``.  pandas and
xarray are imported only when asked for (the extras ``kdrc[pandas]``, ``kdrc[xarray]``).
"""

from __future__ import annotations

import html
import os
from pathlib import Path

import numpy as np

from kdrc.core.errors import InputError
from kdrc.core.sources import require
from kdrc.io.policy import check_axes, grid_axes, write_policy
from kdrc.kernels.base import Delta

__all__ = ["default_rule", "export_policy", "result_dataframe", "result_repr", "result_xarray"]


def _additive(result) -> bool:
    """An AdditiveResult (its policy is its grid DP's cell policy, a finite action set)."""
    return hasattr(result, "model") and hasattr(result, "grid")


def default_rule(result) -> str:
    """``"nearest"`` for a discrete action kernel (delta) or an additive result's finite
    action set, ``"multilinear"`` otherwise."""
    if _additive(result):
        return "nearest"
    return "nearest" if isinstance(result.cme.kernel_.action, Delta) else "multilinear"


def export_policy(
    result,
    path: str | os.PathLike,
    grid=None,
    rule: str | None = None,
    *,
    radius: float | None = None,
    force: bool = False,
) -> Path:
    """Write the policy of one radius as a policy file (see :mod:`kdrc.io.policy`).

    Parameters
    ----------
    result : DPResult or AdditiveResult
        An additive result's policy is its grid DP's (the policy of each state's cell).
    path : path-like
    grid : sequence of 1-D arrays, optional
        One strictly increasing array of coordinates per state dimension; the policy is
        evaluated at their tensor product.  Default: the result's output points, which
        must then form a tensor grid (a ``[output.grid]``).
    rule : {"nearest", "multilinear"}, optional
        Default :func:`default_rule`: nearest for a discrete action kernel, multilinear
        for a smooth one (continuous action values).
    radius : float, optional
        Which solved radius (default the first).
    force : bool
        Replace an existing file.

    Returns
    -------
    Path
    """
    r = result._radius_index(radius, None)
    tr = result.transitions
    d = tr.state_dim
    rule = default_rule(result) if rule is None else rule
    N = result.horizon
    if grid is None:
        found = grid_axes(result.points) if result.points.size else None
        if found is None:
            raise InputError(
                "the result's output points do not form a tensor grid; give the grid to "
                "export on (export_policy(path, grid=[axis_0, ...]))"
            )
        axes, index = found
        table = np.zeros((N, *(len(a) for a in axes)), dtype=np.int64)
        table[(slice(None), *index.T)] = result.policy_index[r]
    else:
        axes = check_axes(grid, d)
        mesh = np.meshgrid(*axes, indexing="ij")
        P = np.column_stack([m.reshape(-1) for m in mesh])
        if _additive(result):  # the grid DP's policy in each point's cell
            g = result.grid
            idx = g.policy_index.reshape(N, -1)[:, g.cell_index(P)][:, :, None]
        else:  # every stage from one query Gram (and one set of the set's weights) per block
            _, idx = result.evaluate_stages(P)  # (N, n, R)
        table = idx[:, :, r].reshape((N, *(len(a) for a in axes)))
    return write_policy(
        path,
        axes,
        table,
        result.problem.action_array,
        rule=rule,
        state_names=tr.state_names,
        action_names=tr.action_names,
        radius=result.radii[r],
        force=force,
    )


def _tidy(result) -> tuple[list[str], list[list]]:
    from kdrc.control.store import values_table

    return values_table(result)


def result_dataframe(result):
    """The tidy table of ``values.csv`` as a pandas DataFrame.

    One row per (radius, stage, output point): ``radius``, ``stage``, the state
    columns, ``value``, and the action columns (the policy's action; NaN at the
    terminal stage N, where no decision is taken).
    """
    pd = require("pandas", "pandas", "DPResult.to_dataframe")
    header, rows = _tidy(result)
    df = pd.DataFrame(rows, columns=header)
    for name in result.cme.transitions_.action_names:
        df[name] = df[name].astype(float)
    df["stage"] = df["stage"].astype(int)
    return df


def result_xarray(result):
    """Values and policy as an xarray Dataset.

    Dimensions ``radius``, ``stage`` (0..N) and, when the output points form a tensor
    grid, one per state column (named by it); otherwise ``point`` with the state
    columns as coordinates along it.  Variables: ``value`` and one per action column
    (NaN at stage N).
    """
    xr = require("xarray", "xarray", "DPResult.to_xarray")
    tr = result.cme.transitions_
    P = result.points
    R, N1, G = result.values.shape
    acts = result.problem.action_array
    pol = np.full((R, N1, G, acts.shape[1]), np.nan)
    pol[:, : N1 - 1] = acts[result.policy_index]
    found = grid_axes(P) if G else None
    coords: dict = {"radius": list(result.radii), "stage": np.arange(N1)}
    if found is not None:
        axes, index = found
        shape = tuple(len(a) for a in axes)
        dims = ("radius", "stage", *tr.state_names)
        flat = np.ravel_multi_index(tuple(index.T), shape)
        order = np.argsort(flat)
        v = result.values[:, :, order].reshape(R, N1, *shape)
        a = pol[:, :, order].reshape(R, N1, *shape, acts.shape[1])
        coords.update({name: axes[j] for j, name in enumerate(tr.state_names)})
    else:
        dims = ("radius", "stage", "point")
        v, a = result.values, pol
        coords.update({name: ("point", P[:, j]) for j, name in enumerate(tr.state_names)})
    data = {"value": (dims, v)}
    for j, name in enumerate(tr.action_names):
        data[name] = (dims, a[..., j])
    attrs = {"radii": list(result.radii), "horizon": result.horizon}
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _lines(result) -> list[str]:
    tr = result.cme.transitions_
    p = result.problem
    v0 = result.values[:, 0] if result.values.size else None
    rng = (
        f"stage-0 values in [{v0.min():.4g}, {v0.max():.4g}]"
        if v0 is not None and v0.size
        else "no output points"
    )
    return [
        f"DPResult: {type(p).__name__}, horizon {result.horizon}, "
        f"{p.action_array.shape[0]} action(s) of {list(tr.action_names)}",
        f"  data: {tr.m} transitions, state {list(tr.state_names)}; "
        f"ambiguity {type(result.ambiguity).__name__}, radii {list(result.radii)}",
        f"  {result.points.shape[0]} output point(s), {rng}",
    ]


def result_repr(result) -> str:
    """Three lines: the problem, the data and ambiguity, the output."""
    return "\n".join(_lines(result))


def result_repr_html(result) -> str:
    """The same lines as :func:`result_repr`, for notebooks."""
    lines = [html.escape(s.strip()) for s in _lines(result)]
    return "<div><strong>" + lines[0] + "</strong><br>" + "<br>".join(lines[1:]) + "</div>"
