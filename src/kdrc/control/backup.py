"""One robust Bellman backup at a batch of query states: the DP's step function.

:func:`bellman_step` maps the next stage's values at the data's next states to
this stage's values and decisions at some query states, through an ambiguity
set's worst case; :func:`kdrc.control.dp.solve` calls it once per stage and
:meth:`kdrc.control.result.DPResult.evaluate` at any states afterwards.  What
the values mean (terminal values, Q-values, masks, clipping) is the problem's
(:mod:`kdrc.core.problems`); what the adversary can do is the bound set's
(:mod:`kdrc.ambiguity.base`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kdrc.ambiguity.base import BoundAmbiguity
from kdrc.ambiguity.nominal import Nominal
from kdrc.core.errors import InputError
from kdrc.core.problems import Problem, StageTerms
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.embedding.gram import QueryGram

__all__ = ["Backup", "bellman_step", "other_side"]


@dataclass(frozen=True, eq=False)
class Backup:
    """The outcome of one Bellman backup at n query states.

    Attributes
    ----------
    values : (n, R) array
        The stage's values, one column per radius.
    policy : (n, R) int array
        Index into the actions of the decision at each query.
    q : (n, M, R) array
        The Q-values the decision was taken on (the conservative side; unclipped).
    other_q : (n, M, R) array or None
        The other side of the worst case (sets with ``keeps_other_side``), before
        the problem's stage terms are applied: see :func:`other_side`.
    nominal : (n,) array or None
        With ``nominal_next``: the nominal recursion's values at this stage.
    """

    values: np.ndarray
    policy: np.ndarray
    q: np.ndarray
    other_q: np.ndarray | None = None
    nominal: np.ndarray | None = None


def bellman_step(
    problem: Problem,
    bound: BoundAmbiguity,
    v_next: np.ndarray,
    gram: QueryGram | np.ndarray,
    actions: np.ndarray,
    terms: StageTerms,
    *,
    support_values: np.ndarray | None = None,
    tiebreak: np.ndarray | None = None,
    nominal_next: np.ndarray | None = None,
    cme: ConditionalMeanEmbedding | None = None,
) -> Backup:
    """One robust Bellman backup at a batch of query states.

    Parameters
    ----------
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    bound : BoundAmbiguity
        The ambiguity set bound to the embedding.
    v_next : (m, R) array
        Next-stage values at the data's next states, one column per radius.
    gram : QueryGram or (n, m) array
        ``cme.query_gram(query states)``, wrapped to be reused across stages.
    actions : (M, p) array
    terms : StageTerms
        ``problem.terms(query states)``.
    support_values : (k, R) array, optional
        Next-stage values at the bound set's own ``support_points``.
    tiebreak : (n, M) array, optional
        A secondary key: among the actions whose robust Q-value is optimal (to a
        relative 1e-9, or to the set's certified gap), the one with the best
        ``tiebreak`` (the nominal Q-value) is taken.  Without it, ties go to the
        first action.
    nominal_next : (m,) array, optional
        The nominal recursion's next values: the tie-break is then their nominal
        Q-value (replacing ``tiebreak``) and ``Backup.nominal`` this stage's nominal
        values.  A set that ``gives_nominal`` computes the expectations with its own
        weights in the same pass; otherwise a nominal backup with ``cme`` does
        (:func:`nominal_q`).
    cme : ConditionalMeanEmbedding, optional
        The embedding, for that nominal backup.

    Returns
    -------
    Backup
    """
    needed = problem.continues(terms) if bound.skips_rows else None
    extra = {}
    if nominal_next is not None and getattr(bound, "gives_nominal", False):
        extra["nominal_values"] = np.asarray(nominal_next, dtype=float).reshape(-1)
    wc = bound.worst_case(
        v_next, gram, actions, problem.sense, support_values=support_values, needed=needed, **extra
    )
    nominal = None
    if nominal_next is not None:
        if wc.nominal is not None:
            nominal, tiebreak = _nominal_from(problem, wc.nominal, terms)
        elif cme is None:
            raise InputError("bellman_step: nominal_next needs the embedding (cme)")
        else:
            nominal, tiebreak = nominal_q(problem, cme, nominal_next, gram, actions, terms)
    # Decide on the unclipped Q-values and clip only the value: clipping is monotone, so
    # the value is the same, but bounds below 0 for every action still rank them.
    q = problem.q_values(wc.values, terms)
    # bounds certified only to a gap cannot rank actions closer than that gap
    slack = 0.0
    if bound.gap_tol > 0 and tiebreak is not None:
        vals_next = np.asarray(v_next if support_values is None else support_values, dtype=float)
        slack = bound.gap_tol * (float(np.ptp(vals_next)) if vals_next.size else 0.0)
    idx = _choose(q, tiebreak, maximize=problem.maximize, slack=slack)
    best = np.take_along_axis(q, idx[:, None, :], 1)[:, 0, :]
    return Backup(problem.stage_values(best, terms), idx, q, wc.other, nominal)


def other_side(
    problem: Problem, other_q: np.ndarray, terms: StageTerms, carried: np.ndarray | float = 0.0
) -> np.ndarray:
    """The non-conservative side of a Bellman backup from the other side of its worst cases.

    ``carried`` (R,) is added to every worst case first (the largest gap of the next
    stage's values, signed towards the problem's optimum: the backup is monotone and
    nonexpansive, so the bracket carries over).  Safety / reach-avoid: an upper bound
    ``max_a`` (clipped and masked like the values); cost: a lower bound ``min_a``.
    """
    best, _ = problem.best(problem.q_values(other_q + carried, terms))
    return problem.stage_values(best, terms)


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


def nominal_q(
    problem: Problem,
    cme: ConditionalMeanEmbedding,
    v_nominal_next: np.ndarray,
    gram: QueryGram | np.ndarray,
    actions: np.ndarray,
    terms: StageTerms,
) -> tuple[np.ndarray, np.ndarray]:
    """Nominal values (n,) and Q-values (n, M) at the queries: the tie-break of robust
    decisions (e.g. when every robust bound is 0)."""
    step = bellman_step(problem, Nominal().bind(cme), v_nominal_next[:, None], gram, actions, terms)
    return step.values[:, 0], step.q[:, :, 0]


def _nominal_from(
    problem: Problem, expectations: np.ndarray, terms: StageTerms
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nominal_q` from the nominal expectations (n, M) a set computed itself."""
    q = problem.q_values(np.asarray(expectations, dtype=float)[:, :, None], terms)
    best, _ = problem.best(q)
    return problem.stage_values(best, terms)[:, 0], q[:, :, 0]
