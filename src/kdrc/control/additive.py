"""The nominal DP of an :class:`~kdrc.embedding.additive.AdditiveNoiseModel`, on a grid.

A fitted additive-noise model is a known system ``x⁺ = f̂(x, a) + w`` with ``w`` the
empirical law of the pooled residuals, so its DP is solved the way the exact ground
truth of :mod:`kdrc.reference` is: on a tensor grid over the safe box, the noise
integrated over the cells exactly (:func:`kdrc.grid_dp` in 1-D,
:func:`kdrc.grid_dp_nd` above, which needs independent noise coordinates: checked
here on the residuals).  The only approximation beyond the model is the cell-centre
one, O(h²) where the value is smooth.

With no ambiguity set it is the nominal value of the learned model: use it where the
declaration ``noise = "additive"`` holds (the model's fit checks the residuals' spread).

With ``kdrc.Calibrated(confidence)`` it is **construction (c)** of the certificates
(``docs/certificates.md``), 1-D safety and reach-avoid: each backup replaces the
expectation of the next values by a worst case over

* the **mean**: every shift ``s`` of the successor within the half-width ``δ_a(x)`` of
  the mean's simultaneous band at the source cell (:meth:`AdditiveNoiseModel.mean_halfwidth`
  at the confidence, plus half a cell for the cell-centre chain), taken by *eroding* the
  next values, ``v_δ(y) = min_{|s| ≤ δ_a(x) + h/2} v(y + s)`` (0 beyond the grid:
  outside S);
* the **noise law**: the Clopper–Pearson band of construction (a) on the law of
  ``v_δ(x⁺)`` (:mod:`kdrc.solvers.band`), at ``Calibrated``'s per-backup level, with
  ``n = m``: every pooled residual counts for every query, where (a) has the Kish
  size of the embedding's weights (a few hundred).

Its worst case is closed-form per row, as for (a); the grid recursion is
:func:`kdrc.grid_dp`'s (its ``expectation`` hook).  The guarantee is measured, as for
(a), by ``benchmarks/coverage.py`` (``--methods additive-cal``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kdrc.ambiguity.calibrated import Calibrated, _thresholds
from kdrc.ambiguity.nominal import Nominal
from kdrc.control.additive_store import (
    additive_results_equal,
    read_additive_result,
    save_additive_result,
)
from kdrc.core.errors import InputError, KdrcSupportWarning
from kdrc.core.problems import Box, CostProblem, Problem
from kdrc.core.provenance import run_metadata
from kdrc.core.validation import as_matrix, check_is_fitted
from kdrc.embedding.additive import DEFAULT_GRID_CELLS, AdditiveNoiseModel, ResidualCheckError
from kdrc.reference.grid import GridDPResult, grid_dp
from kdrc.reference.grid_nd import GridDPNDResult, grid_dp_nd
from kdrc.solvers.band import band_lower, cp_table, monotone_cdf

__all__ = [
    "CONSTRUCTION",
    "DEFAULT_CELLS",
    "MAX_CORRELATION",
    "AdditiveResult",
    "check_independence",
    "cumulative_rows",
    "load_additive_result",
    "robust_expectation",
    "solve_additive",
]

#: Resolution of the Clopper–Pearson table of construction (c) (F̂ rounded up to 1/CP_CELLS:
#: finer than (a)'s 1/2048, since with n = m the band itself is only ≈ sqrt(F̂/m) wide).
CP_CELLS = 8192

CONSTRUCTION = (
    "(c) additive noise: kernel-ridge mean with a Scheffé band (erosion of the next values) "
    "and a Clopper-Pearson band on the pooled residuals' law of the eroded value (n = m)"
)

#: Default cells per axis of the grid, by state dimension (d >= 4: give ``cells``).
DEFAULT_CELLS = DEFAULT_GRID_CELLS

#: Beyond this fraction of an action's data range (per coordinate), a grid box that
#: reaches past the states where the action was taken gets a KdrcSupportWarning.
EXTRAPOLATION_TOL = 0.02

#: The largest rank correlation between residual coordinates that the product-law grid
#: DP (d >= 2) accepts.
MAX_CORRELATION = 0.2


@dataclass(frozen=True, eq=False)
class AdditiveResult:
    """Values and policy of the additive-noise model's DP (on a grid over a box).

    Attributes
    ----------
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    model : AdditiveNoiseModel
        The fitted model that was solved.
    grid : GridDPResult or GridDPNDResult
        The grid DP (values, policy and continuation values at the cell centres).
    points : (G, d) array
        Output points; ``values`` (1, N + 1, G) and ``policy_index`` (1, N, G) there
        (the layout of :class:`~kdrc.control.result.DPResult`, one "radius").
    metadata : dict
        The model's selection and residual checks, the grid, the package versions.
    ambiguity : Nominal or Calibrated
        The set that was solved for.

    ``save`` writes the result folder of :mod:`kdrc.control.additive_store` (the layout of
    a :class:`~kdrc.control.result.DPResult`'s); :func:`kdrc.load_result` reads it back.
    """

    problem: Problem
    model: AdditiveNoiseModel
    grid: GridDPResult | GridDPNDResult
    points: np.ndarray
    values: np.ndarray
    policy_index: np.ndarray
    metadata: dict = field(default_factory=dict)
    ambiguity: Nominal | Calibrated = field(default_factory=Nominal)

    radii: tuple[float, ...] = (0.0,)

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    @property
    def transitions(self):
        """The transitions the model was fitted to."""
        return self.model.transitions_

    def _radius_index(self, radius: float | None, index: int | None) -> int:
        """0, the one "radius" (for the figures of :mod:`kdrc.io.plots`)."""
        if index not in (None, 0) or (radius is not None and radius != 0.0):
            raise InputError("an additive result has one value function (radius 0)")
        return 0

    def save(self, directory, *, force: bool = False, **kwargs):
        """Write this result to ``directory`` atomically (see
        :func:`kdrc.control.additive_store.save_additive_result`)."""
        return save_additive_result(self, directory, force=force, **kwargs)

    def plot(self, ax=None, **kwargs):
        """Value function at the output points (see :func:`kdrc.io.plots.plot_values`)."""
        from kdrc.io.plots import plot_values

        return plot_values(self, ax=ax, **kwargs)

    def plot_policy(self, ax=None, **kwargs):
        """Policy at the output points over stages (see :func:`kdrc.io.plots.plot_policy`)."""
        from kdrc.io.plots import plot_policy

        return plot_policy(self, ax=ax, **kwargs)

    def export_policy(
        self, path, grid=None, rule: str | None = None, *, radius=None, force: bool = False
    ):
        """Write the policy as a standalone policy file (see
        :meth:`kdrc.control.result.DPResult.export_policy`): on the output grid, or on
        ``grid``, the grid DP's policy of each point's cell; default rule nearest."""
        from kdrc.control.export import export_policy

        return export_policy(self, path, grid, rule, radius=radius, force=force)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, AdditiveResult) and additive_results_equal(self, other)

    __hash__ = None  # type: ignore[assignment]

    def value(self, states, stage: int = 0) -> np.ndarray:
        """Value at ``states`` and ``stage`` (linear interpolation of the grid's
        continuation values, the problem's indicators applied exactly): (n,)."""
        X = as_matrix(states, "states", self.model.state_dim)
        return np.asarray(self.grid.value(X, stage))

    def policy(self, stage: int, states) -> np.ndarray:
        """Actions at ``stage`` (0..N-1): the policy of each state's nearest cell: (n, p)."""
        X = as_matrix(states, "states", self.model.state_dim)
        return self.grid.policy(stage, X)

    def policy_fn(self, radius: float | None = None) -> Callable[[int, np.ndarray], np.ndarray]:
        """The policy as a callable ``(stage, states) -> actions`` (for rollouts)."""
        return lambda stage, states: self.policy(stage, states)

    def __repr__(self) -> str:
        shape = getattr(self.grid, "shape", None) or (self.grid.cells,)
        return (
            f"AdditiveResult({type(self.problem).__name__}, horizon {self.horizon}, grid "
            f"{'×'.join(map(str, shape))}, {self.points.shape[0]} output points)"
        )


def load_additive_result(directory) -> AdditiveResult:
    """Load an additive result saved by :meth:`AdditiveResult.save` (what
    :func:`kdrc.load_result` calls for such a folder); it compares equal to the saved one.

    Raises
    ------
    ResultError
        The folder is missing, incomplete, damaged, of another format or kind, or the
        model fitted again differs from the saved one
        (:func:`kdrc.control.additive_store.read_additive_result`).
    """
    return AdditiveResult(**read_additive_result(directory))


def _grid_box(problem: Problem, d: int, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    if lower is not None or upper is not None:
        if lower is None or upper is None:
            raise InputError("give both lower and upper of the grid box, or neither")
        lo = np.asarray(lower, dtype=float).reshape(-1)
        hi = np.asarray(upper, dtype=float).reshape(-1)
    elif isinstance(problem, CostProblem) or not isinstance(problem.safe_set, Box):
        raise InputError(
            "solve_additive puts its grid on the safe box; this problem has none "
            f"({type(problem).__name__}): give lower= and upper= of the grid"
        )
    else:
        lo = np.asarray(problem.safe_set.lower, dtype=float)
        hi = np.asarray(problem.safe_set.upper, dtype=float)
    if lo.size != d or hi.size != d:
        raise InputError(f"the grid box has {lo.size} and {hi.size} coordinates, the state {d}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise InputError(f"the grid box must be finite with upper > lower: {lo} .. {hi}")
    return lo, hi


def _check_extrapolation(model: AdditiveNoiseModel, actions, lo, hi) -> list[dict]:
    """Warn (once) where the grid box reaches past the states an action was taken at: the
    mean is extrapolated there (by its affine part).  Returns what was found."""
    import warnings

    tr = model.transitions_
    found = []
    for a in actions:
        rows = np.all(tr.actions == a[None, :], axis=1)
        X = tr.states[rows]
        dlo, dhi = X.min(axis=0), X.max(axis=0)
        tol = EXTRAPOLATION_TOL * np.maximum(dhi - dlo, 1e-12)
        for c in np.flatnonzero((lo < dlo - tol) | (hi > dhi + tol)):
            found.append(
                {
                    "action": a.tolist(),
                    "coordinate": int(c),
                    "grid": [float(lo[c]), float(hi[c])],
                    "data": [float(dlo[c]), float(dhi[c])],
                }
            )
    if found:
        f = found[0]
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        warnings.warn(
            f"the grid box {f['grid']} on coordinate {f['coordinate']} reaches past the states "
            f"where action {f['action']} was taken ({f['data'][0]:.4g} to {f['data'][1]:.4g})"
            f"{more}: the additive model's mean is extrapolated there, so values near those "
            "edges rest on no transitions",
            KdrcSupportWarning,
            stacklevel=3,
        )
    return found


def check_independence(model: AdditiveNoiseModel) -> None:
    """Refuse (:class:`ResidualCheckError` ``"independence"``) a fitted model whose residual
    coordinates are rank-correlated beyond :data:`MAX_CORRELATION`: the grid DP in d >= 2
    integrates the noise as a product of its coordinates' laws (a no-op in 1-D)."""
    corr = np.asarray(model.residual_checks_["rank_correlation"])
    off = np.abs(corr - np.eye(corr.shape[0]))
    i, j = np.unravel_index(int(np.argmax(off)), off.shape)
    if off[i, j] > MAX_CORRELATION:
        raise ResidualCheckError(
            "independence",
            f"the residual check 'independence' failed: residual coordinates {i} and {j} "
            f"have rank correlation {corr[i, j]:+.2f} (|ρ| > {MAX_CORRELATION}); the grid DP "
            "in d >= 2 integrates the noise as a product of its coordinates' laws, which "
            "would misstate this noise: use the conditional mean embedding",
        )


#: Cells up to which (c) keeps the row-wise cumulative sums of each transition matrix
#: (dense, 8 cells² bytes per action: 72 MB at 3000 cells); above, it multiplies the
#: matrices by the threshold indicators instead (64 × a nominal backup's work).
MAX_CUMSUM_CELLS = 6000


def _above_intervals(ve: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs of cells with ``ve >= t_l`` for every threshold: their threshold index,
    first cell and end (one past the last), each (n_runs,), sorted by threshold."""
    above = np.zeros((t.size, ve.size + 2), dtype=np.int8)
    above[:, 1:-1] = ve[None, :] >= t[:, None]
    lev, pos = np.nonzero(np.diff(above, axis=1))  # a run's start, then its end, per level
    return lev[0::2], pos[0::2], pos[1::2]


def robust_expectation(
    P: list,
    v: np.ndarray,
    widths: list[np.ndarray],
    n: int,
    alpha: float,
    levels: int,
    cumulative: list | None = None,
) -> np.ndarray:
    """Construction (c)'s worst case at every cell and action: (M, cells).

    ``P`` are the cell transition matrices of the fitted model (rows: masses of the
    pooled residuals' law over the successor cells, exact multiples of 1/n; mass that
    leaves the grid is missing from a row), ``v`` the next values at the cell centres,
    ``widths[j]`` (cells,) the erosion half-width in cells of each source cell under
    action j (its mean band), ``n`` the residuals, ``alpha`` the per-backup level and
    ``levels`` the thresholds' count (as ``Calibrated``).  Rows with the same width
    share one eroded value vector.  The estimated CDF of the eroded value at threshold
    ``t`` is 1 − the row's mass on the cells where it is ``>= t`` (lost mass counts as
    value 0): from the rows' cumulative sums, a difference per run of such cells
    (``cumulative``: those of :func:`cumulative_rows`, computed once per solve; built
    here when not given), or above :data:`MAX_CUMSUM_CELLS` by the indicator product.
    """
    from scipy.ndimage import minimum_filter1d

    cells = v.shape[0]
    out = np.empty((len(P), cells))
    table = cp_table(alpha, cells=CP_CELLS)  # one n: one row of the table
    t = _thresholds(np.maximum(v, 0.0), levels)  # rounding down to any t is conservative
    if t.size == 0:  # every next value is 0
        return np.zeros((len(P), cells))
    ns = np.full(cells, float(n))
    for j, (Pa, w) in enumerate(zip(P, widths, strict=True)):
        w = np.broadcast_to(np.asarray(w, dtype=np.int64), (cells,))
        cum = None
        if cells <= MAX_CUMSUM_CELLS:
            cum = cumulative[j] if cumulative is not None else cumulative_rows(Pa)
        kept = None if cum is not None else np.asarray(Pa @ np.ones(cells)).reshape(-1)
        F = np.empty((cells, t.size))
        for width in np.unique(w):
            rows = np.flatnonzero(w == width)
            ve = minimum_filter1d(v, size=2 * int(width) + 1, mode="constant", cval=0.0)
            if cum is None:
                below = (ve[:, None] < t[None, :]).astype(float)
                part = np.asarray(Pa[rows] @ below)
                F[rows] = part + (1.0 - kept[rows])[:, None]
                continue
            lev, start, end = _above_intervals(ve, t)
            mass = cum[np.ix_(rows, end)] - cum[np.ix_(rows, start)]  # (rows, runs)
            per = np.zeros((rows.size, t.size))
            if lev.size:  # Σ over each threshold's runs (sorted by threshold)
                first = np.flatnonzero(np.diff(lev, prepend=-1))
                per[:, lev[first]] = np.add.reduceat(mass, first, axis=1)
            F[rows] = 1.0 - per
        F = monotone_cdf(np.clip(F, 0.0, 1.0))
        out[j] = band_lower(t, table.lookup(ns, F))
    return out


def cumulative_rows(Pa) -> np.ndarray:
    """``[0, cumsum(row)]`` of every row of a (dense or sparse) transition matrix:
    (cells, cells + 1), so that the mass on cells ``[a, b)`` is ``C[:, b] − C[:, a]``."""
    dense = Pa.toarray() if hasattr(Pa, "toarray") else np.asarray(Pa)
    C = np.zeros((dense.shape[0], dense.shape[1] + 1))
    np.cumsum(dense, axis=1, out=C[:, 1:])
    return C


def solve_additive(
    problem: Problem,
    model: AdditiveNoiseModel,
    ambiguity: Nominal | Calibrated | None = None,
    *,
    points=None,
    cells=None,
    lower=None,
    upper=None,
) -> AdditiveResult:
    """Solve ``problem`` for the fitted additive-noise model by DP on a grid.

    Parameters
    ----------
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
        Its actions must be among the model's ``actions_``.
    model : AdditiveNoiseModel
        Fitted.
    ambiguity : Nominal or Calibrated, optional
        Default nominal (the model's exact DP).  ``Calibrated(confidence)``: the
        certified value of construction (c) (1-D safety and reach-avoid; see the module
        docstring), a lower bound on the true value of the returned policy with the
        measured coverage of ``docs/certificates.md``.
    points : (G, d) array, optional
        Output points at which ``values`` and ``policy_index`` are tabulated.
    cells : int or sequence of int, optional
        Cells per axis (default :data:`DEFAULT_CELLS` by dimension; required for
        d >= 4).
    lower, upper : (d,) arrays, optional
        The grid box; default the safe set (a :class:`~kdrc.core.problems.Box`), which
        the grid should equal so that the set is a union of cells.  A cost problem
        needs them (mass that leaves the box is clamped to its boundary cells).

    Returns
    -------
    AdditiveResult

    Raises
    ------
    InputError
        An unfitted model, a problem whose dimension or actions do not match it, no
        grid box, a grid too large for memory; an ambiguity set other than nominal and
        calibrated, or calibrated on a cost problem or in d >= 2.
    ResidualCheckError
        d >= 2 and residual coordinates correlated beyond :data:`MAX_CORRELATION`.

    Warns
    -----
    KdrcSupportWarning
        The grid box reaches past the states where an action was taken (by more than
        :data:`EXTRAPOLATION_TOL` of their range): the mean is extrapolated there.
    """
    if not isinstance(model, AdditiveNoiseModel):
        raise InputError(f"solve_additive needs an AdditiveNoiseModel, got {type(model).__name__}")
    check_is_fitted(model, "fits_")
    d = model.state_dim
    actions = problem.action_array
    if actions.shape[1] != model.action_dim:
        raise InputError(
            f"the problem's actions have {actions.shape[1]} coordinates, the model's "
            f"{model.action_dim}"
        )
    model.action_index(actions)  # every problem action must have a fitted mean
    ambiguity = Nominal() if ambiguity is None else ambiguity
    if not isinstance(ambiguity, Nominal | Calibrated):
        raise InputError(
            "solve_additive takes Nominal() or Calibrated(confidence=...), got "
            f"{type(ambiguity).__name__} (the MMD and moment sets need the embedding)"
        )
    robust = isinstance(ambiguity, Calibrated)
    if robust and (d != 1 or isinstance(problem, CostProblem)):
        raise InputError(
            "construction (c) (solve_additive with Calibrated) certifies 1-D safety and "
            f"reach-avoid problems; this one is {d}-D {type(problem).__name__}: use "
            "kdrc.solve(problem, cme, kdrc.Calibrated(...)) with the embedding"
        )
    lo, hi = _grid_box(problem, d, lower, upper)
    extrapolated = _check_extrapolation(model, actions, lo, hi)
    if cells is None:
        if d not in DEFAULT_CELLS:
            raise InputError(f"give cells= (per axis) for a {d}-D grid; the defaults cover d <= 3")
        cells = DEFAULT_CELLS[d]
    extra: dict = {}
    if d == 1:
        n_cells = int(np.asarray(cells).reshape(-1)[0])
        expectation = None
        if robust:
            h = float(hi[0] - lo[0]) / n_cells
            centres = lo[0] + (np.arange(n_cells) + 0.5) * h
            conf = float(ambiguity.confidence)
            deltas = [
                model.mean_halfwidth(centres[:, None], a[None, :], conf)[:, 0] for a in actions
            ]
            widths = [np.ceil((dl + 0.5 * h) / h - 1e-9).astype(np.int64) for dl in deltas]
            n_res, alpha, levels = model.residuals_.shape[0], ambiguity.alpha, ambiguity.levels

            cums: list = []  # the transition matrices' row sums, once per solve

            def expectation(P, v):
                if not cums and n_cells <= MAX_CUMSUM_CELLS:
                    cums.extend(cumulative_rows(Pa) for Pa in P)
                return robust_expectation(
                    P, v, widths, n_res, alpha, levels, cums if cums else None
                )

            extra = {
                "construction": CONSTRUCTION,
                "confidence": conf,
                "backup_level": alpha,
                "levels": levels,
                "residuals": int(n_res),
                "mean_halfwidth": [[float(d.min()), float(d.max())] for d in deltas],
                "erosion_cells": [[int(w.min()), int(w.max())] for w in widths],
            }
        grid = grid_dp(
            model, problem, float(lo[0]), float(hi[0]), cells=n_cells, expectation=expectation
        )
        shape: tuple[int, ...] = (n_cells,)
    else:
        check_independence(model)
        grid = grid_dp_nd(model, problem, lo, hi, cells)
        shape = tuple(int(c) for c in grid.shape)
    P = np.zeros((0, d)) if points is None else as_matrix(points, "points", d)
    N = problem.horizon
    values = np.zeros((1, N + 1, P.shape[0]))
    policy_index = np.zeros((1, N, P.shape[0]), dtype=np.int64)
    if P.shape[0]:
        for k in range(N + 1):
            values[0, k] = grid.value(P, k)
        idx = grid.cell_index(P)
        policy_index[0] = grid.policy_index.reshape(N, -1)[:, idx]
    metadata = {
        **run_metadata(),
        "solver": "additive-grid",
        "ambiguity": type(ambiguity).__name__,
        **({"certificate": extra} if extra else {}),
        "grid": {"lower": lo.tolist(), "upper": hi.tolist(), "cells": list(shape)},
        "extrapolated": extrapolated,
        "model": model.summary(),
    }
    return AdditiveResult(problem, model, grid, P, values, policy_index, metadata, ambiguity)
