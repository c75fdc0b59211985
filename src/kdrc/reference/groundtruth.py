"""Independent ground truth for systems with a known model.

Two references that do not use kernels, data or embeddings at all, so that the
estimators of kdrc can be judged against them:

* :func:`grid_dp` -- dynamic programming on a fine grid with the exact
  transition probabilities of a 1-D additive-noise system
  ``x+ = f(x, a) + w`` (``w`` a frozen scipy univariate distribution);
* :func:`grid_dp_nd` -- the same on a tensor grid for an N-D system whose
  noise has independent coordinates (2-D at 200 × 200 cells in seconds);
* :func:`monte_carlo` -- seeded Monte Carlo rollouts of any system with a
  ``step`` method under any policy, with confidence intervals;
* :func:`embedding_error` -- the exact RKHS distance between a fitted
  conditional mean embedding and the true one (Gaussian output kernel,
  normal additive noise), the quantity an MMD radius is meant to bound.

Conventions (as everywhere in kdrc): ``horizon = N`` counts transitions, stage
0 is the initial stage and decisions are taken at stages ``0, ..., N - 1``.

* Safety: ``v_N = 1_S``, ``v_k(x) = 1_S(x) max_a E[v_{k+1}(x+) | x, a]``;
  ``v_0(x) = P(x_0, ..., x_N all in S)``.
* Reach-avoid: ``v_N = 1_T``,
  ``v_k = 1_T + 1_{S \\ T} max_a E[v_{k+1}(x+) | x, a]``.
* Cost: ``v_N = g``, ``v_k(x) = min_a [c(x, a) + E[v_{k+1}(x+) | x, a]]``.

A policy is any callable ``policy(stage, states (n, d)) -> actions (n, p)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import sparse, special, stats

from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.core.problems import Box, CostProblem, ReachAvoidProblem, SafetyProblem
from kdrc.core.validation import as_matrix, check_finite, check_is_fitted

Policy = Callable[[int, np.ndarray], Any]

__all__ = [
    "GridDPNDResult",
    "GridDPResult",
    "MonteCarloResult",
    "embedding_error",
    "grid_dp",
    "grid_dp_nd",
    "monte_carlo",
    "tensor_grid",
]

#: Tail mass cut off on each side of a noise with unbounded support when the
#: transition matrix is stored as a band (the dropped mass is at most
#: ``2 * _TAIL`` per row and step, far below any tolerance of interest).
_TAIL = 1e-15
#: Largest transition storage (all actions together) grid_dp will allocate.
_MAX_BYTES = 2 * 1024**3
#: Number of matrix entries computed at once while building the matrices.
_CHUNK = 1 << 20


# ---------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr)
    arr.setflags(write=False)
    return arr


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
        if k == self.horizon:
            if self.kind == "safety":
                return prob.safe_set.contains(X).astype(float)
            if self.kind == "reach-avoid":
                return prob.target.contains(X).astype(float)
            return prob.terminal(X)
        x = X[:, 0]
        Q = _interp(x, self.centres, self.continuation[k])  # (M, n)
        if self.kind == "cost":
            Q = Q + np.stack([prob.stage(X, a) for a in self.actions])
        if self.evaluated:
            j = self.policy_index[k, self.cell_index(X)]
            best = Q[j, np.arange(x.shape[0])]
        elif self.kind == "cost":
            best = Q.min(axis=0)
        else:
            best = Q.max(axis=0)
        if self.kind == "cost":
            return best
        in_s = prob.safe_set.contains(X)
        if self.kind == "safety":
            out = np.where(in_s, best, 0.0)
        else:
            in_t = prob.target.contains(X)
            out = np.where(in_t, 1.0, np.where(in_s, best, 0.0))
        return np.clip(out, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class MonteCarloResult:
    """Monte Carlo estimates with confidence intervals, one per initial state.

    Attributes
    ----------
    kind : {"safety", "reach-avoid", "cost"}
    horizon : int
    initial_states : (n0, d) array
    estimate : (n0,) array
        Fraction of successful rollouts (safety / reach-avoid) or the mean
        total cost.
    lower, upper : (n0,) arrays
        Confidence interval: Wilson score interval for probabilities, normal
        interval ``mean ± z s / sqrt(n)`` (sample standard deviation ``s``)
        for costs.
    std_error : (n0,) array
        ``sqrt(p (1 - p) / n)`` for probabilities, ``s / sqrt(n)`` for costs.
    rollouts : int
        Rollouts per initial state.
    seed : int or None
    confidence : float
    """

    kind: str
    horizon: int
    initial_states: np.ndarray
    estimate: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    std_error: np.ndarray
    rollouts: int
    seed: int | None
    confidence: float

    def covers(self, values, slack: float = 0.0) -> np.ndarray:
        """Which ``values`` lie in ``[lower - slack, upper + slack]`` (boolean (n0,))."""
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.shape != self.estimate.shape:
            raise ShapeError(f"{v.shape[0]} values for {self.estimate.shape[0]} initial states")
        return (v >= self.lower - slack) & (v <= self.upper + slack)


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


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


def _kind(problem) -> str:
    if isinstance(problem, SafetyProblem):
        return "safety"
    if isinstance(problem, ReachAvoidProblem):
        return "reach-avoid"
    if isinstance(problem, CostProblem):
        return "cost"
    raise InputError(
        "problem must be a SafetyProblem, ReachAvoidProblem or CostProblem, "
        f"got {type(problem).__name__}"
    )


def _check_problem_dims(problem, state_dim: int, action_dim: int) -> None:
    for name in ("safe_set", "target"):
        s = getattr(problem, name, None)
        if s is not None and s.dim != state_dim:
            raise ShapeError(
                f"problem {name} has dimension {s.dim}, system state_dim is {state_dim}"
            )
    p = problem.action_array.shape[1]
    if p != action_dim:
        raise ShapeError(f"problem actions have dimension {p}, system action_dim is {action_dim}")


def _z(confidence: float) -> float:
    c = float(confidence)
    if not 0.0 < c < 1.0:
        raise InputError(f"confidence must lie strictly between 0 and 1, got {confidence!r}")
    return float(stats.norm.ppf(0.5 + 0.5 * c))


def _wilson(successes: np.ndarray, n: int, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval for ``successes`` out of ``n`` trials."""
    p = np.asarray(successes, dtype=float) / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half = z / denom * np.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    lo = np.where(p <= 0.0, 0.0, np.clip(centre - half, 0.0, 1.0))  # exact ends (no rounding)
    hi = np.where(p >= 1.0, 1.0, np.clip(centre + half, 0.0, 1.0))
    return lo, hi


def _backup(kind, Q, costs, policy, k, X, acts, cont, in_t, rows):
    """One Bellman backup on the grid from the continuation values ``Q`` (M, cells):
    the optimal action (or the given policy's) and the new values."""
    if kind == "cost":
        Q = Q + costs
    if policy is not None:
        j = _action_indices(policy, k, X, acts)
    elif kind == "cost":
        j = Q.argmin(axis=0)
    else:
        j = Q.argmax(axis=0)
    best = Q[j, rows]
    if kind == "safety":
        return np.where(cont, np.clip(best, 0.0, 1.0), 0.0), j
    if kind == "reach-avoid":
        return np.where(in_t, 1.0, np.where(cont, np.clip(best, 0.0, 1.0), 0.0)), j
    return best, j


def _action_indices(
    policy: Policy, stage: int, states: np.ndarray, actions: np.ndarray
) -> np.ndarray:
    """Indices into ``actions`` of ``policy(stage, states)``; error if not in the set."""
    A = as_matrix(policy(stage, states), "policy actions", actions.shape[1])
    if A.shape[0] != states.shape[0]:
        raise ShapeError(f"policy returned {A.shape[0]} actions for {states.shape[0]} states")
    dist = np.abs(A[:, None, :] - actions[None, :, :]).max(axis=2)  # (n, M)
    idx = dist.argmin(axis=1)
    tol = 1e-9 * (1.0 + np.abs(actions).max())
    bad = dist[np.arange(A.shape[0]), idx] > tol
    if np.any(bad):
        i = int(np.argmax(bad))
        raise InputError(
            f"policy returned action {A[i].tolist()} at stage {stage}, state {states[i].tolist()}, "
            f"which is not in the problem's action set {actions.tolist()}"
        )
    return idx


def _noise_window(noise) -> tuple[float, float]:
    """An interval holding all (or all but ``2 * _TAIL``) of the noise's mass.

    Infinite ends when the support cannot be determined (then the whole grid
    is used).
    """
    lo, hi = -np.inf, np.inf
    support = getattr(noise, "support", None)
    if callable(support):
        try:
            lo, hi = (float(v) for v in support())
        except (TypeError, ValueError):
            lo, hi = -np.inf, np.inf
    if not np.isfinite(lo) and hasattr(noise, "ppf"):
        lo = float(noise.ppf(_TAIL))
    if not np.isfinite(hi) and hasattr(noise, "isf"):
        hi = float(noise.isf(_TAIL))
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
        return -np.inf, np.inf
    return lo, hi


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


# ---------------------------------------------------------------------------
# grid dynamic programming
# ---------------------------------------------------------------------------


def grid_dp(
    system,
    problem: SafetyProblem | ReachAvoidProblem | CostProblem,
    lower: float,
    upper: float,
    cells: int = 4000,
    policy: Policy | None = None,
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

    costs = cont = in_t = None  # what the backup of this kind does not use
    if kind == "cost":
        costs = np.stack([problem.stage(X, a) for a in acts])  # (M, cells)
        check_finite(costs, "stage cost")
        v = problem.terminal(X)
        check_finite(v, "terminal cost")
    else:
        in_s = problem.safe_set.contains(X)
        in_t = problem.target.contains(X) if kind == "reach-avoid" else np.zeros(cells, bool)
        cont = in_s & ~in_t  # where the recursion continues
        v = (in_t if kind == "reach-avoid" else in_s).astype(float)

    values = np.empty((N + 1, cells))
    pol = np.empty((N, cells), dtype=np.int64)
    conts = np.empty((N, M, cells))
    values[N] = v
    rows = np.arange(cells)
    for k in range(N - 1, -1, -1):
        Q = np.stack([Pa @ v for Pa in P])  # (M, cells)
        conts[k] = Q
        v, j = _backup(kind, Q, costs, policy, k, X, acts, cont, in_t, rows)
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


# ---------------------------------------------------------------------------
# Monte Carlo
# ---------------------------------------------------------------------------


def monte_carlo(
    system,
    problem: SafetyProblem | ReachAvoidProblem | CostProblem,
    policy: Policy,
    initial_states,
    rollouts: int = 1000,
    seed: int | None = 0,
    confidence: float = 0.95,
    batch: int = 200_000,
) -> MonteCarloResult:
    """Monte Carlo estimate of a policy's safety, reach-avoid probability or cost.

    ``rollouts`` trajectories of ``horizon`` transitions are simulated from
    each initial state with ``system.step(states, actions, rng)``, all
    (initial state, rollout) pairs at once, ``batch`` trajectories at a time.
    For safety a rollout succeeds when ``x_0, ..., x_N`` all lie in S; for
    reach-avoid when some ``x_k`` (k <= N) lies in T and ``x_0, ..., x_{k-1}``
    lie in S \\ T.  A trajectory whose outcome is decided (left S, or reached
    T) is not simulated further, so the policy is only called on live
    states.  For cost the total ``sum_{k<N} c(x_k, a_k) + g(x_N)`` is averaged.

    Parameters
    ----------
    system : object with ``step(states (n, d), actions (n, p), rng) -> (n, d)``
        and ``state_dim``.
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    policy : callable
        ``policy(stage, states (n, d)) -> actions (n, p)``.
    initial_states : (n0, d) array
    rollouts : int, default 1000
        Rollouts per initial state (at least 2 for a cost).
    seed : int or None, default 0
        Seed of the one generator used for all draws; the same seed, inputs
        and ``batch`` give the same result.
    confidence : float, default 0.95
        Level of the intervals: Wilson score interval for probabilities,
        normal interval with the sample standard deviation for costs.
    batch : int, default 200000
        Trajectories simulated together (bounds the memory).

    Returns
    -------
    MonteCarloResult
    """
    kind = _kind(problem)
    step = getattr(system, "step", None)
    if not callable(step):
        raise InputError("monte_carlo needs a system with step(states, actions, rng)")
    d = getattr(system, "state_dim", None)
    X0 = as_matrix(initial_states, "initial_states", d)
    d = X0.shape[1]
    acts = problem.action_array
    p = int(getattr(system, "action_dim", acts.shape[1]))
    _check_problem_dims(problem, d, p)
    if isinstance(rollouts, bool) or int(rollouts) != rollouts or int(rollouts) < 1:
        raise InputError(f"rollouts must be an integer >= 1, got {rollouts!r}")
    rollouts = int(rollouts)
    if kind == "cost" and rollouts < 2:
        raise InputError("a cost confidence interval needs rollouts >= 2")
    if isinstance(batch, bool) or int(batch) != batch or int(batch) < 1:
        raise InputError(f"batch must be an integer >= 1, got {batch!r}")
    batch = int(batch)
    z = _z(confidence)
    rng = np.random.default_rng(seed)
    N = problem.horizon
    n0 = X0.shape[0]
    total = n0 * rollouts
    outcome = np.empty(total)

    def act(k: int, X: np.ndarray) -> np.ndarray:
        A = as_matrix(policy(k, X), "policy actions", p)
        if A.shape[0] != X.shape[0]:
            raise ShapeError(f"policy returned {A.shape[0]} actions for {X.shape[0]} states")
        return A

    def advance(X: np.ndarray, A: np.ndarray) -> np.ndarray:
        Xn = np.asarray(step(X, A, rng), dtype=float).reshape(X.shape)
        check_finite(Xn, "system.step")
        return Xn

    for s in range(0, total, batch):
        owner = np.arange(s, min(total, s + batch)) // rollouts
        X = X0[owner]
        if kind == "cost":
            acc = np.zeros(X.shape[0])
            for k in range(N):
                A = act(k, X)
                acc += np.asarray(problem.stage_cost(X, A), dtype=float).reshape(-1)
                X = advance(X, A)
            acc += problem.terminal(X)
            check_finite(acc, "cost")
            outcome[s : s + X.shape[0]] = acc
            continue
        res = np.zeros(X.shape[0])
        live = np.arange(X.shape[0])
        for k in range(N + 1):
            in_s = problem.safe_set.contains(X)
            if kind == "safety":
                if k == N:
                    res[live[in_s]] = 1.0
                keep = in_s
            else:
                in_t = problem.target.contains(X)
                res[live[in_t]] = 1.0
                keep = in_s & ~in_t
            live, X = live[keep], X[keep]
            if k == N or live.size == 0:
                break
            X = advance(X, act(k, X))
        outcome[s : s + res.shape[0]] = res

    out = outcome.reshape(n0, rollouts)
    est = out.mean(axis=1)
    if kind == "cost":
        sd = out.std(axis=1, ddof=1)
        se = sd / np.sqrt(rollouts)
        lo, hi = est - z * se, est + z * se
    else:
        se = np.sqrt(est * (1.0 - est) / rollouts)
        lo, hi = _wilson(out.sum(axis=1), rollouts, z)
    return MonteCarloResult(
        kind=kind,
        horizon=N,
        initial_states=_frozen(X0.copy()),
        estimate=_frozen(est),
        lower=_frozen(lo),
        upper=_frozen(hi),
        std_error=_frozen(se),
        rollouts=rollouts,
        seed=seed,
        confidence=float(confidence),
    )


# ---------------------------------------------------------------------------
# N-D grid dynamic programming (independent noise coordinates)
# ---------------------------------------------------------------------------

#: Bytes of the per-action cell-probability factors grid_dp_nd keeps across stages.
_ND_CACHE_BYTES = 512 * 1024**2
#: Bytes of the temporaries of one chunk of source cells.
_ND_CHUNK_BYTES = 32 * 1024**2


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


def _marginals(system, dim: int) -> tuple[Any, ...]:
    """The 1-D noise laws of the coordinates of an additive-noise system."""
    noise = getattr(system, "noise", None)
    marg = getattr(noise, "marginals", None)
    if marg is not None:
        marg = tuple(marg)
        if len(marg) != dim:
            raise ShapeError(f"the noise has {len(marg)} coordinates, the state {dim}")
    elif noise is not None and callable(getattr(noise, "cdf", None)):
        marg = (noise,) * dim  # one univariate law applied to every coordinate
    else:
        raise InputError(
            "grid_dp_nd needs noise with independent coordinates: system.noise.marginals "
            "(a sequence of scipy univariate laws) or a univariate law with cdf"
        )
    for m in marg:
        if not callable(getattr(m, "cdf", None)):
            raise InputError("every noise marginal needs a cdf")
    return marg


def _means(system, X: np.ndarray, action: np.ndarray) -> np.ndarray:
    f = np.asarray(system.mean_next(X, action[None, :]), dtype=float)
    if f.shape != X.shape:
        raise ShapeError(f"system.mean_next returned shape {f.shape} for states {X.shape}")
    check_finite(f, "system.mean_next")
    return f


def _cdf_fn(marginal) -> Callable[[np.ndarray], np.ndarray]:
    """The marginal's cdf; ``scipy.special.ndtr`` directly for a frozen normal (2x faster)."""
    dist = getattr(marginal, "dist", None)
    if getattr(dist, "name", None) == "norm":
        loc, scale = float(marginal.mean()), float(marginal.std())
        return lambda z: special.ndtr((z - loc) / scale)
    return lambda z: np.asarray(marginal.cdf(z), dtype=float)


@dataclass(frozen=True, eq=False)
class _Axis:
    """One coordinate of the grid: edges, noise cdf and the noise's mass window."""

    edges: np.ndarray
    cdf: Callable[[np.ndarray], np.ndarray]
    window: tuple[float, float]
    clamp: bool

    @property
    def cells(self) -> int:
        return self.edges.shape[0] - 1

    def band(self, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell probabilities on the band of cells the noise reaches from each mean.

        ``P[s, k] = cdf(e_{j0_s + k + 1} - mu_s) - cdf(e_{j0_s + k} - mu_s)``; outside
        the band the mass is below ``2 * _TAIL`` (zero for a compact noise).

        Returns
        -------
        band : (n, K) array
        j0 : (n,) int array
            First cell of each row's band.
        """
        cells = self.cells
        e = self.edges.astype(float).copy()
        if self.clamp:
            e[0], e[-1] = -np.inf, np.inf
        lo_w, hi_w = self.window
        if np.isfinite(hi_w - lo_w) and mu.size:
            h = (self.edges[-1] - self.edges[0]) / cells
            ja = np.floor((mu + lo_w - self.edges[0]) / h)
            jb = np.floor((mu + hi_w - self.edges[0]) / h)
            K = int(min(cells, np.max(jb - ja) + 3))
            j0 = np.clip(ja - 1, 0, cells - K).astype(np.int64)
        else:
            K, j0 = cells, np.zeros(mu.shape[0], dtype=np.int64)
        C = self.cdf(e[j0[:, None] + np.arange(K + 1)[None, :]] - mu[:, None])
        P = np.diff(C, axis=1)
        if not np.all(np.isfinite(P)):
            raise NumericalError("the noise cdf returned a non-finite value")
        return np.clip(P, 0.0, 1.0, out=P), j0

    def dense(self, mu: np.ndarray) -> np.ndarray:
        """Cell probabilities (n, cells)."""
        P, j0 = self.band(mu)
        if P.shape[1] == self.cells:
            return P
        out = np.zeros((mu.shape[0], self.cells))
        np.put_along_axis(out, j0[:, None] + np.arange(P.shape[1])[None, :], P, axis=1)
        return out

    def width(self) -> int:
        """Number of cells of a row's band (``cells`` for a noise of unbounded window)."""
        lo_w, hi_w = self.window
        if not np.isfinite(hi_w - lo_w):
            return self.cells
        h = (self.edges[-1] - self.edges[0]) / self.cells
        return int(min(self.cells, np.ceil((hi_w - lo_w) / h) + 3))

    def first(self, mu: np.ndarray) -> np.ndarray | _Banded:
        """Cell probabilities for the first (matrix-product) contraction: banded rows
        grouped by their first cell when the band is narrow, else dense."""
        P, j0 = self.band(mu)
        if 2 * P.shape[1] > self.cells:
            return self.dense(mu)
        order = np.argsort(j0, kind="stable")
        js = j0[order]
        cut = np.flatnonzero(np.diff(js)) + 1
        starts = np.concatenate([[0], cut, [js.size]])
        return _Banded(P[order], order, starts, js[starts[:-1]], (mu.shape[0], self.cells))


@dataclass(frozen=True, eq=False)
class _Banded:
    """Rows whose probabilities lie on ``K`` consecutive cells, grouped by the first cell.

    ``self @ V`` is then one small matrix product per group, ``P_g (n_g, K) @
    V[j0_g : j0_g + K]``: ``K / cells`` of the dense work.
    """

    P: np.ndarray  # (n, K), rows sorted by first cell
    order: np.ndarray  # (n,) original row of each sorted row
    starts: np.ndarray  # (g + 1,) group boundaries in the sorted rows
    j0: np.ndarray  # (g,) first cell of each group
    shape: tuple[int, int]

    @property
    def nbytes(self) -> int:
        return self.P.nbytes + self.order.nbytes + self.starts.nbytes + self.j0.nbytes

    def __matmul__(self, V: np.ndarray) -> np.ndarray:
        out = np.empty((self.shape[0], V.shape[1]))
        K = self.P.shape[1]
        for a, b, j in zip(self.starts[:-1], self.starts[1:], self.j0, strict=True):
            out[self.order[a:b]] = self.P[a:b] @ V[j : j + K]
        return out


def _axes(system, edges: tuple[np.ndarray, ...], clamp: bool) -> tuple[_Axis, ...]:
    marg = _marginals(system, len(edges))
    return tuple(
        _Axis(e, _cdf_fn(m), _noise_window(m), clamp) for e, m in zip(edges, marg, strict=True)
    )


def _axis_order(axes: tuple[_Axis, ...]) -> tuple[int, ...]:
    """Contraction order: the axis with the narrowest relative band first."""
    first = int(np.argmin([ax.width() / ax.cells for ax in axes]))
    return (first, *[i for i in range(len(axes)) if i != first])


def _factors(axes: tuple[_Axis, ...], mu: np.ndarray, order: tuple[int, ...]) -> list:
    """Cell-probability factors of the rows of ``mu``, in contraction ``order``."""
    return [axes[order[0]].first(mu[:, order[0]])] + [axes[i].dense(mu[:, i]) for i in order[1:]]


def _contract(factors: list, V: np.ndarray) -> np.ndarray:
    """``sum_{j1..jd} V[j1, ..., jd] prod_i factors[i][s, j_i]`` for each row s.

    ``V`` has its axes in the factors' order.  The first contraction is one
    (banded or dense) matrix product; the rest are batched row-wise
    contractions (the cell probabilities of independent noise coordinates form
    a rank-1 tensor per source cell).
    """
    s = factors[0].shape[0]
    T = factors[0] @ V.reshape(V.shape[0], -1)  # (s, n2 * ... * nd)
    for P in factors[1:-1]:
        T = np.einsum("sjr,sj->sr", T.reshape(s, P.shape[1], -1), P)
    if len(factors) > 1:
        return np.einsum("sj,sj->s", T, factors[-1])
    return T.reshape(s)


def _chunk_rows(shape: tuple[int, ...]) -> int:
    per_row = 8 * (int(np.prod(shape[1:])) + sum(shape) + 2 * len(shape))
    return max(1, _ND_CHUNK_BYTES // per_row)


def _expect_nd(mu: np.ndarray, axes: tuple[_Axis, ...], V: np.ndarray) -> np.ndarray:
    """``E[V(cell of x+)]`` for next-state means ``mu`` (n, d), in row chunks."""
    order = _axis_order(axes)
    Vp = np.ascontiguousarray(np.transpose(V, order))
    out = np.empty(mu.shape[0])
    step = _chunk_rows(Vp.shape)
    for s in range(0, mu.shape[0], step):
        sl = slice(s, min(s + step, mu.shape[0]))
        out[sl] = _contract(_factors(axes, mu[sl], order), Vp)
    return out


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
        if k == self.horizon:
            if self.kind == "safety":
                return prob.safe_set.contains(X).astype(float)
            if self.kind == "reach-avoid":
                return prob.target.contains(X).astype(float)
            return prob.terminal(X)
        Q = self.continuation(X, k)
        if self.kind == "cost":
            Q = Q + np.stack([prob.stage(X, a) for a in self.actions], axis=1)
        if self.evaluated:
            j = self.policy_index[k].reshape(-1)[self.cell_index(X)]
            best = Q[np.arange(X.shape[0]), j]
        else:
            best = Q.min(axis=1) if self.kind == "cost" else Q.max(axis=1)
        if self.kind == "cost":
            return best
        in_s = prob.safe_set.contains(X)
        if self.kind == "safety":
            out = np.where(in_s, best, 0.0)
        else:
            out = np.where(prob.target.contains(X), 1.0, np.where(in_s, best, 0.0))
        return np.clip(out, 0.0, 1.0)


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

    costs = cont = in_t = None  # what the backup of this kind does not use
    if kind == "cost":
        costs = np.stack([problem.stage(X, a) for a in acts])  # (M, G)
        check_finite(costs, "stage cost")
        v = problem.terminal(X)
        check_finite(v, "terminal cost")
    else:
        in_s = problem.safe_set.contains(X)
        in_t = problem.target.contains(X) if kind == "reach-avoid" else np.zeros(G, bool)
        cont = in_s & ~in_t
        v = (in_t if kind == "reach-avoid" else in_s).astype(float)

    values = np.empty((N + 1, G))
    pol = np.empty((N, G), dtype=np.int64)
    values[N] = v
    rows = np.arange(G)
    for k in range(N - 1, -1, -1):
        Vg = v.reshape(shape)
        Q = np.stack([expectation(j, Vg) for j in range(M)])  # (M, G)
        v, j = _backup(kind, Q, costs, policy, k, X, acts, cont, in_t, rows)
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


# ---------------------------------------------------------------------------
# the embedding's own error
# ---------------------------------------------------------------------------


def embedding_error(cme, system, states, actions, *, block: int = 2048) -> np.ndarray:
    """Exact RKHS distance between the estimated and the true conditional mean embedding.

    ``‖ψ̂(x, a) − ψ(x, a)‖_H`` for every query state ``x`` and action ``a``, where
    ``ψ̂(x, a) = Σ_i β_i(x, a) φ(x⁺_i)`` is the fitted embedding and ``ψ(x, a) =
    E[φ(X⁺) | x, a]`` the true one.  This is the quantity the MMD radius is meant to
    bound (the true law lies in the ball exactly when it is at most ε).  In closed
    form for a Gaussian output kernel ``exp(−Σ_d γ_d (x_d − y_d)²)`` and an
    additive noise with independent normal coordinates ``N(μ_d, σ_d²)``,
    ``X⁺ = f(x, a) + w``:

        ‖ψ̂ − ψ‖² = βᵀ L β − 2 βᵀ g + c,
        g_i = Π_d (1 + 2γ_dσ_d²)^{−1/2} exp(−γ_d (x⁺_{i,d} − f_d − μ_d)² / (1 + 2γ_dσ_d²)),
        c = Π_d (1 + 4γ_dσ_d²)^{−1/2},

    with ``L`` the output Gram of the next states (evaluated in blocks of
    ``block`` columns, never stored whole).

    Parameters
    ----------
    cme : ConditionalMeanEmbedding
        Fitted, with a :class:`~kdrc.kernels.base.Gaussian` output kernel.
    system
        Additive-noise system with ``mean_next`` and normal noise coordinates
        (``system.noise`` a frozen ``scipy.stats.norm``, or ``noise.marginals``).
    states : (n, d) array
    actions : (M, p) array

    Returns
    -------
    (n, M) array
    """
    from kdrc.kernels.base import Gaussian

    check_is_fitted(cme)
    kernel = cme.output_kernel_
    if not isinstance(kernel, Gaussian):
        raise InputError(
            f"embedding_error needs a Gaussian output kernel, got {type(kernel).__name__}"
        )
    tr = cme.transitions_
    d = tr.state_dim
    X = as_matrix(states, "states", d)
    A = as_matrix(actions, "actions", tr.action_dim)
    marg = _marginals(system, d)
    for k, mg in enumerate(marg):
        if getattr(getattr(mg, "dist", None), "name", None) != "norm":
            raise InputError(f"embedding_error needs normal noise; coordinate {k} is not")
    loc = np.array([float(mg.mean()) for mg in marg])
    var = np.array([float(mg.var()) for mg in marg])
    gamma = np.broadcast_to(np.asarray(kernel.gamma, dtype=float), (d,))
    Xn = tr.next_states
    B = cme.weights(X, A)  # (n, M, m)
    n, M, m = B.shape
    Bf = B.reshape(n * M, m)
    quad = np.zeros(n * M)
    for start in range(0, m, int(block)):
        sl = slice(start, min(start + int(block), m))
        L = kernel.matrix(Xn, Xn[sl])  # (m, b)
        quad += np.einsum("qb,qb->q", Bf @ L, Bf[:, sl])
    # g is a Gaussian kernel with γ_d / (1 + 2γ_dσ_d²) between the means and the next states
    s2 = 1.0 + 2.0 * gamma * var
    smoothed = Gaussian(tuple((gamma / s2).tolist()))
    cross = np.empty((n, M))
    for j in range(M):
        mu = _means(system, X, A[j]) + loc  # (n, d)
        for start in range(0, n, int(block)):
            sl = slice(start, min(start + int(block), n))
            cross[sl, j] = np.einsum("bm,bm->b", B[sl, j], smoothed.matrix(mu[sl], Xn))
    cross /= np.sqrt(np.prod(s2))
    c = 1.0 / np.sqrt(np.prod(1.0 + 4.0 * gamma * var))
    err2 = quad.reshape(n, M) - 2.0 * cross + c
    return np.sqrt(np.maximum(err2, 0.0))
