"""Dynamic programming on a tensor grid for N-D systems with independent noise coordinates.

:func:`grid_dp_nd` and its result, and :func:`tensor_grid`; see
:mod:`kdrc.reference.groundtruth` for the recursion and its conventions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.problems import Box, CostProblem, ReachAvoidProblem, SafetyProblem
from kdrc.core.validation import as_matrix
from kdrc.reference._axes import (
    _axes,
    _axis_order,
    _chunk_rows,
    _contract,
    _expect_nd,
    _factors,
    _means,
)
from kdrc.reference._common import (
    Policy,
    _backup,
    _check_problem_dims,
    _checked_terms,
    _frozen,
    _grid_value,
    _kind,
)

#: Bytes of the per-action cell-probability factors grid_dp_nd keeps across stages.
_ND_CACHE_BYTES = 512 * 1024**2


def tensor_grid(lower, upper, points) -> np.ndarray:
    """Tensor grid of ``points[d]`` evenly spaced values on ``[lower[d], upper[d]]``.

    Rows in C order: the last coordinate varies fastest (``np.meshgrid(...,
    indexing="ij")``), the order of kdrc's output grids, so
    ``values.reshape(points)`` is the value on the grid as an array.

    Parameters
    ----------
    lower, upper : sequence of float
    points : int or sequence of int
        Number of values per coordinate (>= 1; 1 gives ``lower[d]``).

    Returns
    -------
    (prod(points), d) array
    """
    lo = np.asarray(lower, dtype=float).reshape(-1)
    hi = np.asarray(upper, dtype=float).reshape(-1)
    if lo.shape != hi.shape or lo.size == 0:
        raise ShapeError(f"lower has {lo.size} entries, upper has {hi.size}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        raise InputError(
            f"tensor_grid needs finite lower <= upper, got {lo.tolist()}, {hi.tolist()}"
        )
    raw = np.asarray(points).reshape(-1)
    if raw.size not in (1, lo.size):
        raise ShapeError(f"points has {raw.size} entries for {lo.size} coordinates")
    pts = np.broadcast_to(raw, lo.shape).tolist()
    if any(isinstance(p, bool) or int(p) != p or int(p) < 1 for p in pts):
        raise InputError(f"points must be integers >= 1, got {raw.tolist()}")
    axes = [np.linspace(a, b, int(n)) for a, b, n in zip(lo, hi, pts, strict=True)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in mesh], axis=1)


@dataclass(frozen=True, eq=False)
class GridDPNDResult:
    """Value functions and policy of an N-D grid dynamic programme (:func:`grid_dp_nd`).

    Attributes
    ----------
    kind : {"safety", "reach-avoid", "cost"}
    horizon : int
    edges : tuple of arrays
        Cell boundaries per coordinate.
    centres : tuple of arrays
        Cell centres per coordinate.
    values : (N + 1, n_1, ..., n_d) array
        Value of the cell-centre chain at each stage and cell.
    policy_index : (N, n_1, ..., n_d) int array
        Index into ``actions`` at each stage and cell: the optimal one, or the
        evaluated policy's.
    actions : (M, p) array
    evaluated : bool
        True when a given policy was evaluated rather than optimised.
    problem, system
        What was solved.
    clamp : bool
        Whether mass leaving the grid was clamped to the boundary cells (cost).
    """

    kind: str
    horizon: int
    edges: tuple[np.ndarray, ...]
    centres: tuple[np.ndarray, ...]
    values: np.ndarray
    policy_index: np.ndarray
    actions: np.ndarray
    evaluated: bool
    problem: Any = field(repr=False)
    system: Any = field(repr=False)
    clamp: bool = False

    @property
    def shape(self) -> tuple[int, ...]:
        """Cells per coordinate."""
        return tuple(int(c.shape[0]) for c in self.centres)

    @property
    def dim(self) -> int:
        """State dimension."""
        return len(self.centres)

    @property
    def points(self) -> np.ndarray:
        """All cell centres (prod(shape), d), last coordinate fastest (as ``values``)."""
        mesh = np.meshgrid(*self.centres, indexing="ij")
        return np.stack([g.ravel() for g in mesh], axis=1)

    def _stage(self, stage: int, last: int) -> int:
        if isinstance(stage, bool) or int(stage) != stage or not 0 <= int(stage) <= last:
            raise InputError(f"stage must be an integer in [0, {last}], got {stage!r}")
        return int(stage)

    def cell_index(self, states) -> np.ndarray:
        """Flat (C-order) index of the cell holding each state, (n,); states outside the
        grid go to the nearest boundary cell."""
        X = as_matrix(states, "states", self.dim)
        idx = []
        for i, e in enumerate(self.edges):
            n = e.shape[0] - 1
            j = np.floor((X[:, i] - e[0]) / (e[-1] - e[0]) * n).astype(np.int64)
            idx.append(np.clip(j, 0, n - 1))
        return np.ravel_multi_index(tuple(idx), self.shape)

    def policy(self, stage: int, states) -> np.ndarray:
        """Action of the grid policy at ``stage`` (0..N-1) in each state's cell: (n, p)."""
        k = self._stage(stage, self.horizon - 1)
        return self.actions[self.policy_index[k].reshape(-1)[self.cell_index(states)]]

    def continuation(self, states, stage: int) -> np.ndarray:
        """``E[v_{k+1}(x+) | x, a]`` for each state and action, (n, M).

        The transition from ``x`` itself (not its cell centre) is integrated over
        the cells, with the grid's next-stage values.
        """
        k = self._stage(stage, self.horizon - 1)
        X = as_matrix(states, "states", self.dim)
        axes = _axes(self.system, self.edges, self.clamp)
        out = np.empty((X.shape[0], self.actions.shape[0]))
        for j, a in enumerate(self.actions):
            out[:, j] = _expect_nd(_means(self.system, X, a), axes, self.values[k + 1])
        return out

    def value(self, states, stage: int = 0) -> np.ndarray:
        """Value at arbitrary states, by one exact step onto the grid.

        ``v_k(x) = 1_S(x) max_a E[v_{k+1}(x+) | x, a]`` for safety (reach-avoid and
        cost as in the module docstring), with :meth:`continuation`: so the jump
        of an indicator at the boundary of S (or T) is exact at ``x``.  For an
        evaluated policy the action is the policy's in the state's cell.  At
        ``stage = horizon`` the terminal value is returned exactly.

        Returns
        -------
        (n,) array
        """
        k = self._stage(stage, self.horizon)
        X = as_matrix(states, "states", self.dim)
        prob = self.problem
        terms = prob.terms(X)
        if k == self.horizon:
            return terms.terminal
        Q = self.continuation(X, k)
        j = self.policy_index[k].reshape(-1)[self.cell_index(X)] if self.evaluated else None
        return _grid_value(prob, Q, terms, j)[0]


def _check_covered_nd(problem, kind: str, lo: np.ndarray, hi: np.ndarray) -> None:
    """The safe set (and target) must lie inside the grid box."""
    if kind == "cost":
        return
    names = [("safe set", problem.safe_set)]
    if kind == "reach-avoid":
        names.append(("target", problem.target))
    tol = 1e-12 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    for name, s in names:
        if isinstance(s, Box):
            if np.any(np.asarray(s.lower) < lo - tol) or np.any(np.asarray(s.upper) > hi + tol):
                raise InputError(
                    f"the grid box {lo.tolist()}..{hi.tolist()} does not cover the {name} "
                    f"{list(s.lower)}..{list(s.upper)}; widen the grid"
                )
            continue
        # a predicate: probe points just outside each face and far out (not exhaustive)
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        probes = []
        for i in range(lo.size):
            for sign in (-1.0, 1.0):
                for f in (1.001, 1.1, 2.0, 10.0):
                    p = mid.copy()
                    p[i] = mid[i] + sign * f * half[i]
                    probes.append(p)
        P = np.asarray(probes)
        inside = s.contains(P)
        if np.any(inside):
            x = P[int(np.argmax(inside))].tolist()
            raise InputError(f"the {name} contains {x}, outside the grid box; widen the grid")


def grid_dp_nd(
    system,
    problem: SafetyProblem | ReachAvoidProblem | CostProblem,
    lower,
    upper,
    cells,
    policy: Policy | None = None,
) -> GridDPNDResult:
    """Dynamic programming on a tensor grid for an N-D system with independent noise.

    For ``x+ = f(x, a) + w`` whose noise coordinates ``w_i`` are independent
    (laws ``F_i``), the probability that ``x+`` falls in the cell
    ``[b_{1,j1}, b_{1,j1+1}) × ... × [b_{d,jd}, b_{d,jd+1})`` factorises::

        P(j1, ..., jd | x, a) = Π_i [F_i(b_{i,ji+1} − f_i(x, a)) − F_i(b_{i,ji} − f_i(x, a))],

    a rank-1 tensor per source cell, although ``f`` couples the coordinates.
    The expectation of a grid value ``V`` is therefore ``p_1ᵀ V p_2`` in 2-D
    (``p_i`` the vector of 1-D CDF differences), computed for a batch of
    source cells as ``rowsum((P_1 @ V) * P_2)``: one matrix product per batch,
    no ``cells² × cells²`` transition matrix.  The noise is integrated over the
    cells exactly; the only approximation is the cell-centre one (the chain
    lives on cell centres), O(h²) where the value is smooth and O(h) at a jump
    of an indicator that does not lie on cell edges: choose the grid box equal
    to S, and cells such that T's faces fall on cell edges.

    Safety / reach-avoid: the grid box must cover S (and T); mass leaving the
    grid is lost (it has left S).  Cost: mass leaving the grid is clamped to
    the boundary cells (the convention of :func:`grid_dp`).

    Work and memory: with ``G = prod(cells)`` source cells, no ``G × G``
    transition matrix is formed; per action and stage the first contraction
    costs ``2 G · K · G / n_1`` flops, where ``K`` is the number of cells
    holding all but ``2e-15`` of the noise mass in the contracted coordinate
    (the one with the narrowest band is chosen; ``K = n_1`` for a wide noise,
    ``2 G²`` flops), done as one small matrix product per group of source
    cells whose bands start at the same cell; the other coordinates add
    ``O(G · n_2 ⋯)``.  The default double integrator on 200 × 200 cells, 3
    actions and 10 stages takes about 2 s on a 2-core machine.  The cell probabilities
    of all actions are kept across stages when they fit 512 MiB, else
    recomputed at every stage.

    Parameters
    ----------
    system : additive-noise system
        ``state_dim``, ``mean_next(states (n, d), actions (n, p)) -> (n, d)`` and
        ``noise`` with ``marginals`` (one scipy univariate law per coordinate, as
        :class:`kdrc.reference.systems.DiagonalGaussian`) or a univariate law with ``cdf``
        applied to every coordinate.
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    lower, upper : sequence of float
        The grid box.
    cells : int or sequence of int
        Cells per coordinate (>= 2).
    policy : callable, optional
        ``policy(stage, states (G, d)) -> actions (G, p)``, evaluated instead of
        optimised (its actions must belong to the problem's action set).

    Returns
    -------
    GridDPNDResult
    """
    kind = _kind(problem)
    d = getattr(system, "state_dim", None)
    if d is None or not callable(getattr(system, "mean_next", None)):
        raise InputError("grid_dp_nd needs an additive-noise system with state_dim and mean_next")
    d = int(d)
    action_dim = int(getattr(system, "action_dim", problem.action_array.shape[1]))
    _check_problem_dims(problem, d, action_dim)
    lo = np.asarray(lower, dtype=float).reshape(-1)
    hi = np.asarray(upper, dtype=float).reshape(-1)
    if lo.shape != (d,) or hi.shape != (d,):
        raise ShapeError(f"the grid box must have dimension {d}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo >= hi):
        raise InputError(f"grid needs finite lower < upper, got {lo.tolist()}, {hi.tolist()}")
    raw = np.asarray(cells).reshape(-1)
    if raw.size not in (1, d):
        raise ShapeError(f"cells has {raw.size} entries for {d} coordinates")
    n = np.broadcast_to(raw, (d,)).tolist()
    if any(isinstance(c, bool) or int(c) != c or int(c) < 2 for c in n):
        raise InputError(f"cells must be integers >= 2, got {raw.tolist()}")
    shape = tuple(int(c) for c in n)
    _check_covered_nd(problem, kind, lo, hi)
    edges = tuple(np.linspace(lo[i], hi[i], shape[i] + 1) for i in range(d))
    centres = tuple(0.5 * (e[:-1] + e[1:]) for e in edges)
    mesh = np.meshgrid(*centres, indexing="ij")
    X = np.stack([g.ravel() for g in mesh], axis=1)
    G = X.shape[0]
    acts = problem.action_array
    M, N = acts.shape[0], problem.horizon
    clamp = kind == "cost"
    axes = _axes(system, edges, clamp)
    means = [_means(system, X, a) for a in acts]

    # cell probabilities of every action and chunk of source cells, kept if they fit
    order = _axis_order(axes)
    step = _chunk_rows(tuple(shape[i] for i in order))
    chunks = [slice(s, min(s + step, G)) for s in range(0, G, step)]
    cache: list[list[list]] | None = []
    used = 0
    for mu in means:
        per_action = []
        for sl in chunks:
            f = _factors(axes, mu[sl], order)
            used += sum(x.nbytes for x in f)
            if used > _ND_CACHE_BYTES:
                break
            per_action.append(f)
        if used > _ND_CACHE_BYTES:
            cache = None
            break
        cache.append(per_action)

    def expectation(j: int, V: np.ndarray) -> np.ndarray:
        if cache is None:
            return _expect_nd(means[j], axes, V)
        Vp = np.ascontiguousarray(np.transpose(V, order))
        return np.concatenate([_contract(f, Vp) for f in cache[j]])

    terms = _checked_terms(problem, X)
    v = terms.terminal

    values = np.empty((N + 1, G))
    pol = np.empty((N, G), dtype=np.int64)
    values[N] = v
    for k in range(N - 1, -1, -1):
        Vg = v.reshape(shape)
        Q = np.stack([expectation(j, Vg) for j in range(M)])  # (M, G)
        v, j = _backup(problem, Q.T, terms, policy, k, X, acts)
        values[k] = v
        pol[k] = j

    return GridDPNDResult(
        kind=kind,
        horizon=N,
        edges=tuple(_frozen(e) for e in edges),
        centres=tuple(_frozen(c) for c in centres),
        values=_frozen(values.reshape((N + 1, *shape))),
        policy_index=_frozen(pol.reshape((N, *shape))),
        actions=_frozen(acts.copy()),
        evaluated=policy is not None,
        problem=problem,
        system=system,
        clamp=clamp,
    )
