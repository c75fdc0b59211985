"""Specifications of control problems: safe sets, safety, reach-avoid and cost.

A problem also says what its dynamic programme means, in one place: its
terminal value, how a worst-case expectation becomes a Q-value, which action is
best, and how the best Q-value becomes the stage's value.  Both the robust DP
(:mod:`kdrc.control`) and the exact grid DP (:mod:`kdrc.reference`) call these
methods; neither branches on the problem's type.

Safety: ``v_N = 1_S``, ``v_k = 1_S · clip(max_a inf_P E_P[v_{k+1}], 0, 1)``.
Reach-avoid: ``v_N = 1_T``, ``v_k = 1_T + 1_{S∖T} · clip(max_a inf_P E_P[v_{k+1}], 0, 1)``.
Cost: ``v_N = g``, ``v_k = min_a c(x, a) + sup_P E_P[v_{k+1}]``.

Horizon convention (used everywhere in kdrc): ``horizon = N`` counts
*transitions*.  A safety problem with horizon N asks that the N + 1 states
``x_0, ..., x_N`` all lie in the safe set; a policy has decisions at stages
``0, ..., N - 1``; stage 0 is the initial stage.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.validation import as_matrix


def _vector(v, name: str) -> tuple[float, ...]:
    arr = np.asarray(v, dtype=float).reshape(-1)
    if arr.size == 0:
        raise InputError(f"{name} is empty")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} has a non-finite entry: {arr.tolist()}")
    return tuple(arr.tolist())


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``{x : lower <= x <= upper}`` (closed)."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def __post_init__(self) -> None:
        lo, hi = _vector(self.lower, "lower"), _vector(self.upper, "upper")
        if len(lo) != len(hi):
            raise ShapeError(f"box lower has {len(lo)} entries, upper has {len(hi)}")
        bad = [i for i in range(len(lo)) if lo[i] > hi[i]]
        if bad:
            i = bad[0]
            raise InputError(f"empty box: lower[{i}] = {lo[i]} > upper[{i}] = {hi[i]}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:
        return len(self.lower)

    def contains(self, states) -> np.ndarray:
        """Boolean array: which rows of ``states`` lie in the box."""
        X = as_matrix(states, "states", self.dim)
        return np.all((X >= np.asarray(self.lower)) & (X <= np.asarray(self.upper)), axis=1)


@dataclass(frozen=True, eq=False)
class Predicate:
    """A set given by a predicate ``fn(states (n, d)) -> bool (n,)``."""

    fn: Callable[[np.ndarray], np.ndarray]
    dim: int

    def contains(self, states) -> np.ndarray:
        X = as_matrix(states, "states", self.dim)
        out = np.asarray(self.fn(X), dtype=bool).reshape(-1)
        if out.shape[0] != X.shape[0]:
            raise ShapeError("predicate returned the wrong number of values")
        return out


StateSet = Box | Predicate


def _actions(actions) -> tuple[tuple[float, ...], ...]:
    arr = np.asarray(actions, dtype=float)
    if arr.size == 0:
        raise InputError("empty action set: give at least one action")
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ShapeError(f"actions must be a list of action vectors, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError("actions contain a non-finite value")
    if len({tuple(r) for r in arr.tolist()}) != arr.shape[0]:
        raise InputError("actions contain duplicates")
    return tuple(tuple(r) for r in arr.tolist())


#: Most actions :func:`action_grid` makes (the DP's work grows with their number).
MAX_GRID_ACTIONS = 100_000


def action_grid(lower, upper, points) -> tuple[tuple[float, ...], ...]:
    """A finite action set that discretises the box ``[lower, upper]`` as a tensor grid.

    ``points[d]`` values evenly spaced on ``[lower[d], upper[d]]`` (ends included) in
    each dimension, the last dimension varying fastest; what the problem file's
    ``actions = { lower = [...], upper = [...], points = [...] }`` gives.

    Parameters
    ----------
    lower, upper : sequence of float
        The box, one bound per action dimension, ``lower[d] < upper[d]``; equal bounds
        are allowed only with ``points[d] = 1`` (a fixed coordinate).
    points : int or sequence of int
        Values per dimension (>= 1); one integer serves every dimension.

    Returns
    -------
    tuple of tuple of float
        The actions, ``prod(points)`` of them.

    Raises
    ------
    InputError
        Bounds that are not finite numbers, of other lengths, or not increasing;
        counts that are not integers >= 1; more than :data:`MAX_GRID_ACTIONS` actions.

    Examples
    --------
    >>> action_grid([0.0], [1.0], [5])
    ((0.0,), (0.25,), (0.5,), (0.75,), (1.0,))
    """

    def numbers(v, name: str) -> list[float]:
        vals = [v] if isinstance(v, int | float | np.number) else v
        if (
            isinstance(vals, str)
            or not isinstance(vals, list | tuple | np.ndarray)
            or not len(vals)
        ):
            raise InputError(f"action grid: {name} must be a non-empty list of numbers, got {v!r}")
        out = []
        for i, x in enumerate(vals):
            if isinstance(x, bool) or not isinstance(x, int | float | np.number):
                raise InputError(f"action grid: {name}[{i}] must be a number, got {x!r}")
            if not math.isfinite(float(x)):
                raise InputError(f"action grid: {name}[{i}] must be finite, got {x!r}")
            out.append(float(x))
        return out

    lo, hi = numbers(lower, "lower"), numbers(upper, "upper")
    if len(lo) != len(hi):
        raise InputError(
            f"action grid: lower has {len(lo)} entries, upper {len(hi)} (one per action dimension)"
        )
    pts = [points] * len(lo) if isinstance(points, int | np.integer) else points
    if isinstance(pts, str) or not isinstance(pts, list | tuple | np.ndarray) or not len(pts):
        raise InputError(
            f"action grid: points must be an integer or a list of them, got {points!r}"
        )
    if len(pts) != len(lo):
        raise InputError(
            f"action grid: points has {len(pts)} entries, lower and upper {len(lo)} (one per "
            "action dimension, or one integer for all)"
        )
    counts = []
    for i, k in enumerate(pts):
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
            raise InputError(f"action grid: points[{i}] must be an integer >= 1, got {k!r}")
        counts.append(int(k))
    for i, (a, b, k) in enumerate(zip(lo, hi, counts, strict=True)):
        if not (a < b or (a == b and k == 1)):
            raise InputError(
                f"action grid: lower[{i}] = {a:g} must be < upper[{i}] = {b:g}"
                + (" (equal bounds need points = 1)" if a == b else "")
            )
    total = math.prod(counts)
    if total > MAX_GRID_ACTIONS:
        raise InputError(
            f"action grid: {' × '.join(map(str, counts))} = {total} actions; at most "
            f"{MAX_GRID_ACTIONS} (use fewer points)"
        )
    axes = [np.linspace(a, b, k) for a, b, k in zip(lo, hi, counts, strict=True)]
    mesh = np.meshgrid(*axes, indexing="ij")
    grid = np.column_stack([g.ravel() for g in mesh])
    return tuple(tuple(r) for r in grid.tolist())


def _horizon(h) -> int:
    ok = isinstance(h, int | np.integer | float | np.floating) and not isinstance(h, bool)
    if ok and isinstance(h, float | np.floating):
        ok = math.isfinite(h)
    if not ok or int(h) != h or int(h) < 1:
        raise InputError(f"horizon must be an integer >= 1 (number of transitions), got {h!r}")
    return int(h)


@dataclass(frozen=True, eq=False)
class StageTerms:
    """What a Bellman backup needs to know about its query states besides the values.

    Made by :meth:`SafetyProblem.terms` (and the other problems' ``terms``); the
    arrays are indexed by query state.
    """

    inside: np.ndarray | None = None  # safe-set membership (n,)
    target: np.ndarray | None = None  # target membership (n,), reach-avoid only
    stage_cost: np.ndarray | None = None  # c(x, a) (n, M), cost problems only
    terminal: np.ndarray | None = None  # v_N (n,)

    def rows(self, sl: slice | np.ndarray) -> StageTerms:
        """The terms of the queries ``sl``."""
        return StageTerms(
            *(
                None if a is None else a[sl]
                for a in (self.inside, self.target, self.stage_cost, self.terminal)
            )
        )


@dataclass(frozen=True, eq=False)
class _Problem:
    horizon: int
    actions: tuple[tuple[float, ...], ...]

    #: True: the best action maximises (a probability); False: it minimises (a cost)
    maximize: ClassVar[bool] = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizon", _horizon(self.horizon))
        object.__setattr__(self, "actions", _actions(self.actions))

    @property
    def action_array(self) -> np.ndarray:
        """The finite action set as an (M, p) array."""
        return np.asarray(self.actions, dtype=float)

    @property
    def sense(self) -> Literal["inf", "sup"]:
        """The adversary's side: ``"inf"`` lowers a probability, ``"sup"`` raises a cost."""
        return "inf" if self.maximize else "sup"

    @property
    def state_sets(self) -> dict[str, StateSet]:
        """The problem's state sets by name (their dimensions must match the data's)."""
        return {}

    # -- the dynamic programme (see the module docstring)
    def terms(self, states: np.ndarray) -> StageTerms:
        """Everything a backup at ``states`` (n, d) needs besides the values."""
        raise NotImplementedError

    def q_values(self, expectations: np.ndarray, terms: StageTerms) -> np.ndarray:
        """Q-values from the (worst-case) expectations of the next values, (n, M, ...)."""
        return expectations

    def best(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The best Q-value over the actions (axis 1) and its index: ``(best, index)``."""
        idx = np.argmax(q, axis=1) if self.maximize else np.argmin(q, axis=1)
        return np.take_along_axis(q, np.expand_dims(idx, 1), 1).squeeze(1), idx

    def continues(self, terms: StageTerms) -> np.ndarray | None:
        """Rows whose backed-up value the recursion keeps (None: every row)."""
        return None

    def stage_values(self, best: np.ndarray, terms: StageTerms) -> np.ndarray:
        """The stage's values from the best Q-value per row, (n, ...)."""
        return best


@dataclass(frozen=True, eq=False)
class SafetyProblem(_Problem):
    """Maximise the probability that ``x_0, ..., x_horizon`` all lie in ``safe_set``."""

    safe_set: StateSet = None  # type: ignore[assignment]
    kind: Literal["safety"] = "safety"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.safe_set is None:
            raise InputError("a safety problem needs a safe_set")

    @property
    def state_sets(self) -> dict[str, StateSet]:
        return {"safe_set": self.safe_set}

    def terms(self, states: np.ndarray) -> StageTerms:
        inside = self.safe_set.contains(states)
        return StageTerms(inside=inside, terminal=inside.astype(float))

    def continues(self, terms: StageTerms) -> np.ndarray:
        return terms.inside

    def stage_values(self, best: np.ndarray, terms: StageTerms) -> np.ndarray:
        keep = _expand(self.continues(terms), best.ndim)
        return np.where(keep, np.clip(best, 0.0, 1.0), 0.0)


@dataclass(frozen=True, eq=False)
class ReachAvoidProblem(_Problem):
    """Maximise the probability of reaching ``target`` within ``horizon`` transitions
    while staying in ``safe_set`` until then (``target`` should lie inside ``safe_set``)."""

    safe_set: StateSet = None  # type: ignore[assignment]
    target: StateSet = None  # type: ignore[assignment]
    kind: Literal["reach-avoid"] = "reach-avoid"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.safe_set is None or self.target is None:
            raise InputError("a reach-avoid problem needs a safe_set and a target")

    @property
    def state_sets(self) -> dict[str, StateSet]:
        return {"safe_set": self.safe_set, "target": self.target}

    def terms(self, states: np.ndarray) -> StageTerms:
        target = self.target.contains(states)
        inside = self.safe_set.contains(states)
        return StageTerms(inside=inside, target=target, terminal=target.astype(float))

    def continues(self, terms: StageTerms) -> np.ndarray:
        return terms.inside & ~terms.target

    def stage_values(self, best: np.ndarray, terms: StageTerms) -> np.ndarray:
        keep = _expand(self.continues(terms), best.ndim)
        vals = np.where(keep, np.clip(best, 0.0, 1.0), 0.0)
        return np.where(_expand(terms.target, best.ndim), 1.0, vals)


@dataclass(frozen=True, eq=False)
class QuadraticCost:
    """``(x - x_ref)^T Q (x - x_ref) + a^T R a`` (R may be omitted for a terminal cost)."""

    x_ref: tuple[float, ...]
    Q: tuple[tuple[float, ...], ...]
    R: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        xr = _vector(self.x_ref, "x_ref")
        Q = np.atleast_2d(np.asarray(self.Q, dtype=float))
        if Q.shape != (len(xr), len(xr)):
            raise ShapeError(f"Q must be {len(xr)}x{len(xr)}, got {Q.shape}")
        object.__setattr__(self, "x_ref", xr)
        object.__setattr__(self, "Q", tuple(map(tuple, Q.tolist())))
        if self.R is not None:
            R = np.atleast_2d(np.asarray(self.R, dtype=float))
            if R.shape[0] != R.shape[1]:
                raise ShapeError(f"R must be square, got {R.shape}")
            object.__setattr__(self, "R", tuple(map(tuple, R.tolist())))

    def __call__(self, states, actions=None) -> np.ndarray:
        X = as_matrix(states, "states", len(self.x_ref)) - np.asarray(self.x_ref)
        out = np.einsum("ni,ij,nj->n", X, np.asarray(self.Q), X)
        if actions is not None and self.R is not None:
            A = as_matrix(actions, "actions", len(self.R))
            if A.shape[0] == 1 and X.shape[0] > 1:
                A = np.repeat(A, X.shape[0], 0)
            out = out + np.einsum("ni,ij,nj->n", A, np.asarray(self.R), A)
        return out


@dataclass(frozen=True, eq=False)
class CostProblem(_Problem):
    """Minimise ``sum_{k<N} c(x_k, a_k) + g(x_N)``.

    ``stage_cost(states (n, d), actions (n, p)) -> (n,)``;
    ``terminal_cost(states (n, d)) -> (n,)`` (default zero).
    """

    stage_cost: Callable[[np.ndarray, np.ndarray], np.ndarray] = None  # type: ignore[assignment]
    terminal_cost: Callable[[np.ndarray], np.ndarray] | None = None
    kind: Literal["cost"] = "cost"

    maximize: ClassVar[bool] = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.stage_cost is None:
            raise InputError("a cost problem needs a stage_cost")

    def terminal(self, states: np.ndarray) -> np.ndarray:
        if self.terminal_cost is None:
            return np.zeros(states.shape[0])
        return np.asarray(self.terminal_cost(states), dtype=float).reshape(-1)

    def stage(self, states: np.ndarray, action: Sequence[float]) -> np.ndarray:
        A = np.repeat(np.asarray(action, dtype=float)[None, :], states.shape[0], 0)
        return np.asarray(self.stage_cost(states, A), dtype=float).reshape(-1)

    def terms(self, states: np.ndarray) -> StageTerms:
        cost = np.stack([self.stage(states, a) for a in self.actions], axis=1)
        return StageTerms(stage_cost=cost, terminal=self.terminal(states))

    def q_values(self, expectations: np.ndarray, terms: StageTerms) -> np.ndarray:
        return _expand(terms.stage_cost, expectations.ndim) + expectations


def _expand(a: np.ndarray, ndim: int) -> np.ndarray:
    """``a`` with trailing axes added up to ``ndim`` (rows and actions lead; radii follow)."""
    return a.reshape(a.shape + (1,) * (ndim - a.ndim))


Problem = SafetyProblem | ReachAvoidProblem | CostProblem
