"""One robust Bellman backup at a batch of query states: the DP's step function.

:func:`bellman_step` maps the next stage's values at the data's next states to
this stage's values and decisions at some query states, through an ambiguity
set's worst case; :func:`kdrc.control.dp.solve` calls it once per stage and
:meth:`kdrc.control.result.DPResult.evaluate` at any states afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kdrc.ambiguity.sets import BoundAmbiguity, Nominal
from kdrc.core.problems import CostProblem, Problem, ReachAvoidProblem
from kdrc.embedding.cme import QueryGram


@dataclass(frozen=True, eq=False)
class StageTerms:
    """What a Bellman step needs about its query states besides the values."""

    inside: np.ndarray | None = None  # safe-set membership (n,)
    target: np.ndarray | None = None  # target membership (n,) for reach-avoid
    stage_cost: np.ndarray | None = None  # (n, M) for cost problems

    def rows(self, sl: slice) -> StageTerms:
        """The terms of the queries ``sl``."""
        return StageTerms(
            *(None if a is None else a[sl] for a in (self.inside, self.target, self.stage_cost))
        )


def stage_terms(problem: Problem, states: np.ndarray) -> StageTerms:
    """Evaluate safe set, target and stage costs at ``states``."""
    if isinstance(problem, CostProblem):
        cost = np.stack([problem.stage(states, a) for a in problem.actions], axis=1)
        return StageTerms(stage_cost=cost)
    inside = problem.safe_set.contains(states)
    target = problem.target.contains(states) if isinstance(problem, ReachAvoidProblem) else None
    return StageTerms(inside=inside, target=target)


def terminal_values(problem: Problem, states: np.ndarray, terms: StageTerms) -> np.ndarray:
    """``v_N`` at ``states`` (n,)."""
    if isinstance(problem, CostProblem):
        return problem.terminal(states)
    if isinstance(problem, ReachAvoidProblem):
        return terms.target.astype(float)
    return terms.inside.astype(float)


def bellman_step(
    problem: Problem,
    bound: BoundAmbiguity,
    v_next: np.ndarray,
    gram: QueryGram | np.ndarray,
    actions: np.ndarray,
    terms: StageTerms,
    extra_values: np.ndarray | None = None,
    tiebreak: np.ndarray | None = None,
    return_q: bool = False,
):
    """One robust Bellman step at a batch of query states.

    Parameters
    ----------
    v_next : (m, R) array
        Next-stage values at the data's next states, one column per radius.
    gram : QueryGram or (n, m) array
        ``cme.query_gram(query states)``, wrapped to be reused across stages.
    extra_values : (k, R) array, optional
        Next-stage values at the ambiguity set's own support points, for sets
        that declare ``extra_points`` (e.g. an mmd-support grid).
    tiebreak : (n, M) array, optional
        A secondary key: among the actions whose robust bound is optimal (to a
        relative 1e-9), the one with the best ``tiebreak`` (the nominal Q-value)
        is taken.  Without it, ties go to the first action.
    return_q : bool
        Also return the (unclipped) Q-values ``(n, M, R)``.

    Returns
    -------
    values : (n, R) array
    policy : (n, R) int array, index into ``actions``
    q : (n, M, R) array, only with ``return_q``
    """
    kw = {} if extra_values is None else {"extra_values": extra_values}
    cost = isinstance(problem, CostProblem)
    if getattr(bound, "skips_rows", False) and not cost:
        kw["needed"] = _kept(problem, terms)
    if cost:
        W = terms.stage_cost[:, :, None] + bound.worst_case(v_next, gram, actions, "sup", **kw)
    else:
        # Decide on the unclipped bound and clip only the value: clipping is monotone, so
        # the value is the same, but bounds below 0 for every action still rank them.
        W = bound.worst_case(v_next, gram, actions, "inf", **kw)
    # bounds certified only to a gap cannot rank actions closer than that gap
    slack = 0.0
    gap_tol = getattr(bound, "gap_tol", 0.0)
    if gap_tol > 0 and tiebreak is not None:
        vals_next = np.asarray(v_next if extra_values is None else extra_values, dtype=float)
        slack = gap_tol * (float(np.ptp(vals_next)) if vals_next.size else 0.0)
    idx = _choose(W, tiebreak, maximize=not cost, slack=slack)
    best = np.take_along_axis(W, idx[:, None, :], 1)[:, 0, :]
    vals = best if cost else _stage_values(problem, best, terms)
    return (vals, idx, W) if return_q else (vals, idx)


def _kept(problem: Problem, terms: StageTerms) -> np.ndarray:
    """Rows whose backed-up value a safety / reach-avoid DP keeps: inside the safe set
    (and, for reach-avoid, not in the target, where the value is 1)."""
    if isinstance(problem, ReachAvoidProblem):
        return terms.inside & ~terms.target
    return terms.inside


def _stage_values(problem: Problem, best: np.ndarray, terms: StageTerms) -> np.ndarray:
    """Values of a safety / reach-avoid stage from the best bound per row (n, R)."""
    vals = np.where(_kept(problem, terms)[:, None], np.clip(best, 0.0, 1.0), 0.0)
    if isinstance(problem, ReachAvoidProblem):
        vals = np.where(terms.target[:, None], 1.0, vals)
    return vals


def _other_side(problem: Problem, W_other: np.ndarray, terms: StageTerms) -> np.ndarray:
    """The non-conservative side of a Bellman step from the primal bounds (n, M, R).

    Safety / reach-avoid: an upper bound ``max_a`` of the primal values (clipped,
    and masked like the values); cost: a lower bound ``min_a (cost + primal)``.
    """
    if isinstance(problem, CostProblem):
        return (terms.stage_cost[:, :, None] + W_other).min(axis=1)
    return _stage_values(problem, W_other.max(axis=1), terms)


def _choose(
    W: np.ndarray, tiebreak: np.ndarray | None, maximize: bool, slack: float = 0.0
) -> np.ndarray:
    """Optimal action per query and radius, ties broken by ``tiebreak`` (n, M).

    Bounds within ``max(1e-9 · max(1, |best|), slack)`` of the best tie (``slack``: the
    certified gap of sets whose worst cases are bounds, not exact values).
    """
    sign = 1.0 if maximize else -1.0
    if tiebreak is None:
        return np.argmax(sign * W, axis=1)
    best = np.max(sign * W, axis=1, keepdims=True)
    tied = sign * W >= best - np.maximum(1e-9 * np.maximum(1.0, np.abs(best)), slack)
    key = np.where(tied, sign * tiebreak[:, :, None], -np.inf)
    return np.argmax(key, axis=1)


def _nominal_q(problem, cme, v_nom_next, gram, actions, terms) -> tuple[np.ndarray, np.ndarray]:
    """Nominal values and Q-values at the queries: the tie-break of robust decisions."""
    vals, _, q = bellman_step(
        problem, Nominal().bind(cme), v_nom_next[:, None], gram, actions, terms, return_q=True
    )
    return vals[:, 0], q[:, :, 0]


def _release(bound) -> None:
    """Stop what a bound set up for one solve (e.g. the support path's worker processes)."""
    release = getattr(bound, "release", None)
    if release is not None:
        release()
