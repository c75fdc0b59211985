"""Dynamic programming on a fine grid for 1-D additive-noise systems (:func:`grid_dp`).

See :mod:`kdrc.reference.groundtruth` for the recursion and its conventions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import sparse

from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.core.problems import Box, CostProblem, ReachAvoidProblem, SafetyProblem
from kdrc.core.validation import as_matrix, check_finite
from kdrc.reference._common import (
    Policy,
    _backup,
    _check_problem_dims,
    _checked_terms,
    _frozen,
    _grid_value,
    _kind,
    _noise_window,
)

#: Largest transition storage (all actions together) grid_dp will allocate.
_MAX_BYTES = 2 * 1024**3
#: Number of matrix entries computed at once while building the matrices.
_CHUNK = 1 << 20


@dataclass(frozen=True, eq=False)
class GridDPResult:
    """Value functions and policy of a 1-D grid dynamic programme.

    Attributes
    ----------
    kind : {"safety", "reach-avoid", "cost"}
        The problem kind.
    horizon : int
        N, the number of transitions.
    edges : (cells + 1,) array
        Cell boundaries ``b_0 < ... < b_cells`` (``b_0 = lower``, ``b_cells = upper``).
    centres : (cells,) array
        Cell centres, the states the grid chain lives on.
    values : (N + 1, cells) array
        ``values[k, i]`` is the value at stage k of the cell-centre chain at
        ``centres[i]`` (``values[N]`` is the terminal value).
    policy_index : (N, cells) int array
        Index into ``actions`` of the action at each stage and cell: the
        optimal one, or the one of the evaluated policy.
    continuation : (N, M, cells) array
        ``continuation[k, j, i] = E[v_{k+1}(x+) | x = centres[i], a = actions[j]]``
        on the grid chain.
    actions : (M, p) array
        The problem's finite action set.
    evaluated : bool
        True when a given policy was evaluated rather than optimised.
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
        The problem that was solved (used by :meth:`value`).
    """

    kind: str
    horizon: int
    edges: np.ndarray
    centres: np.ndarray
    values: np.ndarray
    policy_index: np.ndarray
    continuation: np.ndarray
    actions: np.ndarray
    evaluated: bool
    problem: Any = field(repr=False)

    @property
    def cells(self) -> int:
        """Number of grid cells."""
        return int(self.centres.shape[0])

    def _stage(self, stage: int, last: int) -> int:
        if isinstance(stage, bool) or int(stage) != stage or not 0 <= int(stage) <= last:
            raise InputError(f"stage must be an integer in [0, {last}], got {stage!r}")
        return int(stage)

    def cell_index(self, states) -> np.ndarray:
        """Index of the cell holding each state (states outside the grid go to the end cells).

        Parameters
        ----------
        states : (n, 1) or (n,) array

        Returns
        -------
        (n,) int array
        """
        x = as_matrix(states, "states", 1)[:, 0]
        lo, hi = self.edges[0], self.edges[-1]
        idx = np.floor((x - lo) / (hi - lo) * self.cells).astype(np.int64)
        return np.clip(idx, 0, self.cells - 1)

    def policy(self, stage: int, states) -> np.ndarray:
        """Action of the grid policy at ``stage`` for each state (nearest cell centre).

        Parameters
        ----------
        stage : int
            In ``0, ..., horizon - 1``.
        states : (n, 1) or (n,) array

        Returns
        -------
        (n, p) array
            Rows of :attr:`actions`.
        """
        k = self._stage(stage, self.horizon - 1)
        return self.actions[self.policy_index[k, self.cell_index(states)]]

    def value(self, states, stage: int = 0) -> np.ndarray:
        """Value at arbitrary states, from linear interpolation on the grid.

        The smooth part of the recursion is interpolated and the
        discontinuous part is applied exactly at ``states``: for safety the
        value is ``1_S(x) * max_a Q_k(x, a)``, for reach-avoid
        ``1_T(x) + 1_{S \\ T}(x) max_a Q_k(x, a)``, for cost
        ``min_a [c(x, a) + Q_k(x, a)]``, where ``Q_k(., a)`` is the linear
        interpolation of :attr:`continuation` between cell centres (linear
        extrapolation in the outer half cells, up to the grid's ends, and
        constant beyond them).  This keeps the jump of an
        indicator at the boundary of S exact instead of smearing it over a
        cell.  For an evaluated policy the action is the policy's at the
        nearest cell instead of the max / min.  At ``stage = horizon`` the
        terminal value ``1_S``, ``1_T`` or ``g`` is returned exactly.

        Parameters
        ----------
        states : (n, 1) or (n,) array
        stage : int, default 0

        Returns
        -------
        (n,) array
        """
        k = self._stage(stage, self.horizon)
        X = as_matrix(states, "states", 1)
        prob = self.problem
        terms = prob.terms(X)
        if k == self.horizon:
            return terms.terminal
        x = X[:, 0]
        Q = _interp(x, self.centres, self.continuation[k])  # (M, n)
        j = self.policy_index[k, self.cell_index(X)] if self.evaluated else None
        return _grid_value(prob, Q.T, terms, j)[0]


def _interp(x: np.ndarray, centres: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of the rows of ``q`` (M, cells) at ``x`` (n,).

    Between the first and last centre it is ordinary linear interpolation; in
    the outer half cells (up to the grid's ends) the end segments are
    extended linearly, so the error stays O(h^2) there too; beyond the grid
    the value at the grid's end is kept.
    """
    cells = centres.shape[0]
    h = centres[1] - centres[0]
    t = (x - centres[0]) / h
    i = np.clip(np.floor(t), 0, cells - 2).astype(np.int64)
    w = np.clip(t - i, -0.5, 1.5)
    return (1.0 - w) * q[:, i] + w * q[:, i + 1]


def _transition_matrices(
    means: list[np.ndarray], edges: np.ndarray, noise, clamp: bool
) -> list[np.ndarray | sparse.csr_array]:
    """Transition matrices of the grid chain, one per action.

    ``P[i, j] = cdf(e_{j+1} - f_i) - cdf(e_j - f_i)`` with ``e = edges``, and
    ``e_0 = -inf``, ``e_cells = +inf`` when ``clamp`` (mass leaving the grid
    goes to the end cells).  Only the band of columns the noise can reach is
    computed; the result is dense when that band is the whole grid and a CSR
    matrix otherwise.
    """
    cells = edges.shape[0] - 1
    width = edges[-1] - edges[0]
    h = width / cells
    e = edges.astype(float).copy()
    if clamp:
        e[0], e[-1] = -np.inf, np.inf
    lo_w, hi_w = _noise_window(noise)
    bands = []
    for f in means:
        if not np.isfinite(hi_w - lo_w):
            bands.append((f, cells, np.zeros(cells, dtype=np.int64)))
            continue
        ja = np.floor((f + lo_w - edges[0]) / h)
        jb = np.floor((f + hi_w - edges[0]) / h)
        K = int(min(cells, np.max(jb - ja) + 3))
        j0 = np.clip(ja - 1, 0, cells - K).astype(np.int64)
        bands.append((f, K, j0))
    total = sum(K for _, K, _ in bands) * cells * 8
    if total > _MAX_BYTES:
        raise InputError(
            f"grid_dp would need {total / 1024**3:.1f} GiB for the transition matrices; "
            "use fewer cells or a narrower grid"
        )
    out: list[np.ndarray | sparse.csr_array] = []
    for f, K, j0 in bands:
        band = np.empty((cells, K))
        offsets = np.arange(K + 1)
        rows = max(1, _CHUNK // (K + 1))
        for s in range(0, cells, rows):
            sl = slice(s, min(cells, s + rows))
            arg = e[j0[sl, None] + offsets[None, :]] - f[sl, None]
            C = np.asarray(noise.cdf(arg), dtype=float)
            band[sl] = np.diff(C, axis=1)
        if not np.all(np.isfinite(band)):
            raise NumericalError("the noise cdf returned a non-finite value")
        np.clip(band, 0.0, 1.0, out=band)
        if K == cells:
            out.append(band)  # j0 == 0 for every row: the full matrix
        else:
            cols = (j0[:, None] + np.arange(K)[None, :]).ravel()
            indptr = np.arange(0, cells * K + 1, K)
            out.append(sparse.csr_array((band.ravel(), cols, indptr), shape=(cells, cells)))
    return out


def _check_covered(problem, kind: str, lower: float, upper: float, h: float) -> None:
    """The safe set (and target) must lie inside [lower, upper]."""
    if kind == "cost":
        return
    tol = 1e-12 * max(1.0, abs(lower), abs(upper))
    names = [("safe set", problem.safe_set)]
    if kind == "reach-avoid":
        names.append(("target", problem.target))
    width = upper - lower
    for name, s in names:
        if isinstance(s, Box):
            if s.lower[0] < lower - tol or s.upper[0] > upper + tol:
                raise InputError(
                    f"the grid [{lower}, {upper}] does not cover the {name} "
                    f"[{s.lower[0]}, {s.upper[0]}]; widen the grid"
                )
            continue
        # a predicate: probe a few points outside the grid (cannot be exhaustive)
        offs = np.array(
            [0.5 * h, 1e-3 * width, 1e-2 * width, 0.1 * width, 0.5 * width, width, 10 * width]
        )
        probes = np.concatenate([lower - offs, upper + offs])[:, None]
        inside = s.contains(probes)
        if np.any(inside):
            x = float(probes[int(np.argmax(inside)), 0])
            raise InputError(
                f"the {name} contains x = {x}, outside the grid [{lower}, {upper}]; widen the grid"
            )


def _check_system_1d(system) -> Any:
    dim = getattr(system, "state_dim", None)
    if dim is None:
        raise InputError("grid_dp needs a system with state_dim, mean_next and noise")
    if dim != 1:
        raise InputError(
            f"grid_dp handles 1-D systems only (state_dim == 1); this system has state_dim={dim}. "
            "Use monte_carlo for higher-dimensional systems."
        )
    if not callable(getattr(system, "mean_next", None)):
        raise InputError("grid_dp needs an additive-noise system with mean_next(states, actions)")
    noise = getattr(system, "noise", None)
    if noise is None or not callable(getattr(noise, "cdf", None)):
        raise InputError(
            "grid_dp needs system.noise to be a scipy univariate distribution with cdf"
        )
    return noise


def grid_dp(
    system,
    problem: SafetyProblem | ReachAvoidProblem | CostProblem,
    lower: float,
    upper: float,
    cells: int = 4000,
    policy: Policy | None = None,
    *,
    expectation: Callable[[list, np.ndarray], np.ndarray] | None = None,
) -> GridDPResult:
    """Dynamic programming on a grid with the exact transition of a 1-D system.

    The interval ``[lower, upper]`` is cut into ``cells`` equal cells with
    boundaries ``b_0, ..., b_cells``; the state is represented by its cell
    centre ``x_i`` and the probability of moving from cell i to cell j under
    action ``a`` is ``cdf(b_{j+1} - f(x_i, a)) - cdf(b_j - f(x_i, a))``, the
    exact integral of the noise density over cell j (the only
    approximation is the cell-centre one; it is O(h^2) wherever the value
    is smooth, like the midpoint rule).  Then the recursion of the module
    docstring runs on this finite chain.

    Safety and reach-avoid: the grid must cover the safe set (and target);
    cells whose centre lies outside S carry value 0 and mass that leaves
    the grid is lost (it has left S).  For the best accuracy choose ``lower``
    and ``upper`` on the boundary of S (and T's boundary on cell edges), so
    that S is exactly a union of cells.

    Cost: ``[lower, upper]`` is the domain the user chooses; mass that would
    leave it is clamped to the boundary cell (``b_0 = -inf``,
    ``b_cells = +inf`` in the formula above).  Choose the domain wide enough
    that this has no effect on the states of interest.

    Parameters
    ----------
    system : additive-noise system
        ``state_dim == 1``, ``mean_next(states (n, 1), actions (n, p)) -> (n, 1)``
        gives ``f(x, a)``, ``noise`` is a frozen scipy univariate distribution
        (normal, truncnorm, uniform, ... anything with ``cdf``).
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    lower, upper : float
        The grid interval.
    cells : int, default 4000
        Number of cells.  The transition matrix of each action is stored
        dense (``cells**2`` floats) when the noise reaches the whole grid and
        as a band otherwise (compact noise, or the ``1e-15`` quantiles of an
        unbounded one).
    policy : callable, optional
        ``policy(stage, states (cells, 1)) -> actions (cells, p)``.  When
        given, that policy is evaluated (the same recursion with the policy's
        action at each cell centre instead of the max / min); its actions must
        belong to the problem's action set.
    expectation : callable, optional
        ``expectation(P, v) -> (M, cells)``: the continuation values of every action
        from the transition matrices ``P`` (one per action, dense or CSR, as built
        above) and the next stage's values ``v`` (cells,).  Default ``P_a @ v``, the
        exact expectation; a robust backup (a worst case over laws near ``P_a``'s rows,
        as :func:`kdrc.control.solve_additive` takes) plugs in here without another
        recursion.

    Returns
    -------
    GridDPResult

    Raises
    ------
    InputError
        For a system that is not 1-D, a grid that does not cover the safe
        set, bad ``lower``/``upper``/``cells``, a policy action outside the
        action set, or transition matrices that would exceed 2 GiB (dense
        matrices for more than ~11500 cells and two actions).
    """
    kind = _kind(problem)
    noise = _check_system_1d(system)
    action_dim = int(getattr(system, "action_dim", problem.action_array.shape[1]))
    _check_problem_dims(problem, 1, action_dim)
    lo, hi = float(lower), float(upper)
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo >= hi:
        raise InputError(f"grid needs finite lower < upper, got [{lower}, {upper}]")
    if isinstance(cells, bool) or int(cells) != cells or int(cells) < 2:
        raise InputError(f"cells must be an integer >= 2, got {cells!r}")
    cells = int(cells)
    edges = np.linspace(lo, hi, cells + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    h = (hi - lo) / cells
    _check_covered(problem, kind, lo, hi, h)

    X = centres[:, None]
    acts = problem.action_array
    M, N = acts.shape[0], problem.horizon
    means = []
    for a in acts:
        f = np.asarray(system.mean_next(X, a[None, :]), dtype=float).reshape(-1)
        if f.shape[0] != cells:
            raise ShapeError(f"system.mean_next returned {f.shape[0]} values for {cells} states")
        check_finite(f, "system.mean_next")
        means.append(f)
    P = _transition_matrices(means, edges, noise, clamp=(kind == "cost"))

    terms = _checked_terms(problem, X)
    v = terms.terminal

    values = np.empty((N + 1, cells))
    pol = np.empty((N, cells), dtype=np.int64)
    conts = np.empty((N, M, cells))
    values[N] = v
    for k in range(N - 1, -1, -1):
        if expectation is None:
            Q = np.stack([Pa @ v for Pa in P])  # (M, cells)
        else:
            Q = np.asarray(expectation(P, v), dtype=float)
            if Q.shape != (M, cells):
                raise ShapeError(f"expectation returned shape {Q.shape}, expected {(M, cells)}")
        conts[k] = Q
        v, j = _backup(problem, Q.T, terms, policy, k, X, acts)
        values[k] = v
        pol[k] = j

    return GridDPResult(
        kind=kind,
        horizon=N,
        edges=_frozen(edges),
        centres=_frozen(centres),
        values=_frozen(values),
        policy_index=_frozen(pol),
        continuation=_frozen(conts),
        actions=_frozen(acts.copy()),
        evaluated=policy is not None,
        problem=problem,
    )
