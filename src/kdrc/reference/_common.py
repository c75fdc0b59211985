"""What the ground-truth solvers share (:mod:`kdrc.reference.groundtruth`).

The problem's kind and dimension checks, the Bellman backup on a grid (1-D and
N-D), the indices of a policy's actions, the mass window of a noise law and
the read-only arrays of the results.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.problems import CostProblem, ReachAvoidProblem, SafetyProblem
from kdrc.core.validation import as_matrix, check_finite

Policy = Callable[[int, np.ndarray], Any]

#: Tail mass cut off on each side of a noise with unbounded support when the
#: transition matrix is stored as a band (the dropped mass is at most
#: ``2 * _TAIL`` per row and step, far below any tolerance of interest).
_TAIL = 1e-15


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr)
    arr.setflags(write=False)
    return arr


def _kind(problem) -> str:
    """The problem's kind, after checking it is one of kdrc's problems."""
    if isinstance(problem, SafetyProblem | ReachAvoidProblem | CostProblem):
        return problem.kind
    raise InputError(
        "problem must be a SafetyProblem, ReachAvoidProblem or CostProblem, "
        f"got {type(problem).__name__}"
    )


def _check_problem_dims(problem, state_dim: int, action_dim: int) -> None:
    for name, s in problem.state_sets.items():
        if s.dim != state_dim:
            raise ShapeError(
                f"problem {name} has dimension {s.dim}, system state_dim is {state_dim}"
            )
    p = problem.action_array.shape[1]
    if p != action_dim:
        raise ShapeError(f"problem actions have dimension {p}, system action_dim is {action_dim}")


def _backup(problem, cont_values, terms, policy, k, X, acts):
    """One Bellman backup on the grid from the continuation values (cells, M): the
    new values and the optimal action (or the given policy's)."""
    j = None if policy is None else _action_indices(policy, k, X, acts)
    return _grid_value(problem, cont_values, terms, j)


def _checked_terms(problem, X: np.ndarray):
    """``problem.terms(X)`` on the grid's cells, with finite stage and terminal values."""
    terms = problem.terms(X)
    if terms.stage_cost is not None:
        check_finite(terms.stage_cost, "stage cost")
    check_finite(terms.terminal, "terminal cost" if problem.kind == "cost" else "terminal value")
    return terms


def _grid_value(problem, cont_values, terms, j=None) -> tuple[np.ndarray, np.ndarray]:
    """Values at states from their continuation values (n, M), by the problem's own
    semantics (:mod:`kdrc.core.problems`), and the action index (n,) they take: the best
    action's, or the given ``j`` (an evaluated policy's)."""
    q = problem.q_values(cont_values, terms)
    if j is None:
        best, j = problem.best(q)
    else:
        best = q[np.arange(q.shape[0]), j]
    return problem.stage_values(best, terms), j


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
