"""Specifications of control problems: safe sets, safety, reach-avoid and cost.

Horizon convention (used everywhere in kdrc): ``horizon = N`` counts
*transitions*.  A safety problem with horizon N asks that the N + 1 states
``x_0, ..., x_N`` all lie in the safe set; a policy has decisions at stages
``0, ..., N - 1``; stage 0 is the initial stage.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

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


def _horizon(h) -> int:
    if isinstance(h, bool) or int(h) != h or int(h) < 1:
        raise InputError(f"horizon must be an integer >= 1 (number of transitions), got {h!r}")
    return int(h)


@dataclass(frozen=True, eq=False)
class _Problem:
    horizon: int
    actions: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizon", _horizon(self.horizon))
        object.__setattr__(self, "actions", _actions(self.actions))

    @property
    def action_array(self) -> np.ndarray:
        """The finite action set as an (M, p) array."""
        return np.asarray(self.actions, dtype=float)


@dataclass(frozen=True, eq=False)
class SafetyProblem(_Problem):
    """Maximise the probability that ``x_0, ..., x_horizon`` all lie in ``safe_set``."""

    safe_set: StateSet = None  # type: ignore[assignment]
    kind: Literal["safety"] = "safety"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.safe_set is None:
            raise InputError("a safety problem needs a safe_set")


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


Problem = SafetyProblem | ReachAvoidProblem | CostProblem
