"""Cross-fitting: the data split into folds, one embedding per fold.

Two uses, both built on the DP's step function (:func:`~kdrc.control.backup.bellman_step`),
without changing the recursion of :func:`kdrc.control.dp.solve`:

- :func:`solve_crossfit`, the cross-fitted ("double") DP for the nominal value
  (issue 14): at every stage each fold's Q-values choose the action, the other folds'
  Q-values evaluate it, and the evaluations are averaged over the folds.  The max over
  actions of one fold's noisy Q-values is biased upward (the optimiser's curse); the
  other folds' noise is independent of that choice, so their value of it is not.
- :func:`evaluate_policy`, the value of a *given* Markov policy under an ambiguity set
  (the max over actions restricted to the policy's action): a policy chosen on one part
  of the data can be certified on another (issue 16).

:func:`split_folds` draws the folds (seeded).  Measured in docs/accuracy.md
("Cross-fitted DP") and docs/certificates.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from kdrc.ambiguity.base import AmbiguitySet
from kdrc.ambiguity.nominal import Nominal
from kdrc.control.backup import bellman_step
from kdrc.control.dp import _check_compatible
from kdrc.control.result import DPResult
from kdrc.core.errors import InputError, ShapeError
from kdrc.core.problems import CostProblem, Problem, ReachAvoidProblem, SafetyProblem
from kdrc.core.provenance import run_metadata
from kdrc.core.transitions import Transitions
from kdrc.core.validation import as_matrix, check_is_fitted
from kdrc.embedding.base import clone
from kdrc.embedding.cme import ConditionalMeanEmbedding

__all__ = [
    "CrossFitResult",
    "PolicyValue",
    "evaluate_policy",
    "solve_crossfit",
    "split_folds",
]

Policy = Callable[[int, np.ndarray], np.ndarray]


def split_folds(m: int, folds: int = 2, seed: int = 0) -> list[np.ndarray]:
    """A seeded random partition of ``range(m)`` into ``folds`` parts of near-equal size.

    Returns
    -------
    list of (m_f,) int arrays, each sorted
    """
    if isinstance(folds, bool) or not isinstance(folds, int | np.integer) or folds < 2:
        raise InputError(f"folds must be an integer >= 2, got {folds!r}")
    if folds > m:
        raise InputError(f"folds = {folds} is more than the {m} transitions")
    perm = np.random.default_rng(seed).permutation(m)
    return [np.sort(p) for p in np.array_split(perm, int(folds))]


def _fold_indices(folds, m: int, seed: int) -> list[np.ndarray]:
    if isinstance(folds, int | np.integer) and not isinstance(folds, bool):
        return split_folds(m, int(folds), seed)
    out = []
    for i, f in enumerate(folds):
        idx = np.asarray(f)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(f"fold {i} must be a nonempty 1-D integer index array")
        if idx.min() < 0 or idx.max() >= m:
            raise InputError(f"fold {i} has indices outside 0..{m - 1}")
        out.append(idx.astype(np.int64))
    if len(out) < 2:
        raise InputError(f"give at least 2 folds, got {len(out)}")
    return out


def _double_step(
    problem: Problem, folds, v_rows: np.ndarray, grams, terms, actions, rule: str = "double"
):
    """The cross-fitted backup at a batch of queries: values (n,) and policy (n,).

    ``folds``: (bound, rows) per fold, ``rows`` the positions of that fold's next states
    in ``v_rows`` (the next stage's values).  ``rule = "double"``: fold f's Q-values choose
    ``a_f = argbest_a Q_f``; the mean of the other folds' Q-values evaluates it; the value
    is the mean over f.  ``rule = "mean"``: the best of the folds' mean Q-values (the same
    embeddings without the cross: the control).  The policy is the best action of the
    folds' mean Q-values.
    """
    qs = []
    for (bound, rows), gram in zip(folds, grams, strict=True):
        step = bellman_step(problem, bound, v_rows[rows][:, None], gram, actions, terms)
        qs.append(step.q[:, :, 0])
    Q = np.stack(qs)  # (F, n, M)
    F = Q.shape[0]
    total = Q.sum(axis=0)
    best_mean, policy = problem.best(total / F)
    if rule == "mean":
        return problem.stage_values(best_mean[:, None], terms)[:, 0], policy
    value = np.zeros(Q.shape[1])
    for f in range(F):
        _, a_f = problem.best(Q[f])
        others = (total - Q[f]) / (F - 1)
        value += np.take_along_axis(others, a_f[:, None], 1)[:, 0]
    value /= F
    return problem.stage_values(value[:, None], terms)[:, 0], policy


class _OwnBackup(DPResult):
    """A result whose :meth:`evaluate` applies its own backup (cross-fitted, or a fixed
    policy): :meth:`evaluate_stages` stacks that ``evaluate`` at each stage, because the
    base class's shared-Gram route would apply the plain max-over-actions backup."""

    def evaluate_stages(self, states, stages=None, *, max_bytes: int = 256 * 2**20):
        """What :meth:`evaluate` gives at each of ``stages`` (default 0..N-1), stacked:
        values and policy indices, (len(stages), n, R) each."""
        stages = tuple(range(self.horizon)) if stages is None else tuple(stages)
        X = as_matrix(states, "states", self.cme.transitions_.state_dim)
        if not stages:
            R = len(self.radii)
            return np.empty((0, X.shape[0], R)), np.empty((0, X.shape[0], R), dtype=np.int64)
        parts = [self.evaluate(X, k, max_bytes=max_bytes) for k in stages]
        return np.stack([p[0] for p in parts]), np.stack([p[1] for p in parts])


@dataclass(frozen=True, eq=False)
class CrossFitResult(_OwnBackup):
    """The result of :func:`solve_crossfit`: a :class:`DPResult` whose backups are the
    cross-fitted ones.

    ``cme`` is the first fold's embedding; ``fold_cmes`` holds all of them and
    ``fold_index`` the data indices of each fold (into the transitions given).
    ``sample_values`` (N + 1, u, 1) are the values at the next states of the
    transitions ``sample_index`` (every transition some fold holds, sorted).
    :meth:`evaluate` (and so :meth:`policy`, :meth:`policy_fn`) applies the
    cross-fitted backup at any states.  It cannot be saved (:meth:`save` refuses).
    """

    fold_cmes: tuple[ConditionalMeanEmbedding, ...] = ()
    fold_index: tuple[np.ndarray, ...] = ()
    sample_index: np.ndarray | None = None
    rule: str = "double"

    def _fold_rows(self):
        return [
            (Nominal().bind(c), np.searchsorted(self.sample_index, idx))
            for c, idx in zip(self.fold_cmes, self.fold_index, strict=True)
        ]

    def evaluate(self, states, stage: int = 0, *, max_bytes: int = 256 * 2**20):
        """Values and policy indices at ``states`` and ``stage``: (n, 1) each."""
        N = self.horizon
        if isinstance(stage, bool) or int(stage) != stage or not 0 <= stage <= N:
            raise InputError(f"stage must be an integer in 0..{N}, got {stage!r}")
        X = as_matrix(states, "states", self.cme.transitions_.state_dim)
        terms = self.problem.terms(X)
        if stage == N:
            return terms.terminal[:, None].copy(), np.zeros((X.shape[0], 1), dtype=np.int64)
        folds = self._fold_rows()
        vals = np.empty((X.shape[0], 1))
        idx = np.empty((X.shape[0], 1), dtype=np.int64)
        per_row = max(c.query_bytes(1) for c in self.fold_cmes)
        block = max(1, int(max_bytes // per_row))
        for start in range(0, X.shape[0], block):
            sl = slice(start, min(start + block, X.shape[0]))
            grams = [c.query_gram(X[sl]) for c in self.fold_cmes]
            v, p = _double_step(
                self.problem,
                folds,
                self.sample_values[stage + 1, :, 0],
                grams,
                terms.rows(sl),
                self.problem.action_array,
                self.rule,
            )
            vals[sl, 0], idx[sl, 0] = v, p
        return vals, idx

    def save(self, directory, *, force: bool = False, **kwargs):
        raise InputError(
            "a cross-fitted result cannot be saved (its values need every fold's embedding); "
            "save the folds' own results instead"
        )


def solve_crossfit(
    problem: Problem,
    transitions: Transitions,
    estimator: ConditionalMeanEmbedding | None = None,
    *,
    folds: int | Sequence[np.ndarray] = 2,
    seed: int = 0,
    points=None,
    rule: str = "double",
) -> CrossFitResult:
    """The cross-fitted ("double") nominal DP.

    The transitions are split into ``folds`` parts (:func:`split_folds`, seeded), and a
    clone of ``estimator`` (default :class:`~kdrc.embedding.cme.ConditionalMeanEmbedding`,
    whose automatic kernel and λ selection then runs on each fold) is fitted to each.
    The values are kept at the next states of all the transitions; at every stage, at
    every query,

        v_k(x) = mean_f  Q_{-f}(x, a_f(x)),   a_f(x) = argmax_a Q_f(x, a),

    with ``Q_f`` fold f's nominal Q-values of ``v_{k+1}`` and ``Q_{-f}`` the mean of the
    other folds' (for two folds: choose with one, evaluate with the other, swap,
    average); then the problem's terms (the safe-set mask, clipping; for a cost the
    argmin).  The policy returned is the best action of the folds' mean Q-values.  With
    every fold the same data this is :func:`kdrc.solve`'s nominal DP.

    Parameters
    ----------
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    transitions : Transitions
    estimator : ConditionalMeanEmbedding, optional
        The unfitted template (its parameters are cloned per fold).
    folds : int or sequence of index arrays
        The number of folds (≥ 2), or the folds themselves (indices into
        ``transitions``; they may overlap).
    seed : int
        Seed of the split.
    points : (G, d) array, optional
        Output points.
    rule : {"double", "mean"}
        ``"double"`` (the default): the cross-fitted backup above.  ``"mean"``:
        ``max_a mean_f Q_f`` (the folds' embeddings averaged, no cross; a control that
        separates the max's bias from the folds' smaller data).  At each stage, from the
        same next values, the double value is at most the mean one.

    Returns
    -------
    CrossFitResult

    Notes
    -----
    Memory: each fold's query Gram (m + G rows, m_f columns) is kept across stages:
    together the size of one full-data solve's query Gram.
    """
    t0 = time.perf_counter()
    if not isinstance(problem, SafetyProblem | ReachAvoidProblem | CostProblem):
        raise InputError(f"unknown problem type {type(problem).__name__}")
    if not isinstance(transitions, Transitions):
        raise InputError("solve_crossfit expects a kdrc.Transitions object")
    if rule not in ("double", "mean"):
        raise InputError(f"rule must be 'double' or 'mean', got {rule!r}")
    template = estimator if estimator is not None else ConditionalMeanEmbedding()
    index = _fold_indices(folds, transitions.m, seed)
    actions = problem.action_array
    cmes = [clone(template).fit(transitions.subset(i), actions=actions) for i in index]
    for c in cmes:
        _check_compatible(problem, c, points)
    used = np.unique(np.concatenate(index))
    d = transitions.state_dim
    P = np.empty((0, d)) if points is None else as_matrix(points, "points", d)
    u, G = used.size, P.shape[0]
    Q = np.vstack([transitions.next_states[used], P])
    terms = problem.terms(Q)
    grams = [c.query_gram(Q) for c in cmes]
    fold_rows = [
        (Nominal().bind(c), np.searchsorted(used, i)) for c, i in zip(cmes, index, strict=True)
    ]
    N = problem.horizon
    V = np.empty((N + 1, u + G))
    pol = np.empty((N, G), dtype=np.int64)
    V[N] = terms.terminal
    for k in range(N - 1, -1, -1):
        V[k], p = _double_step(problem, fold_rows, V[k + 1, :u], grams, terms, actions, rule)
        pol[k] = p[u:]
    return CrossFitResult(
        problem=problem,
        ambiguity=Nominal(),
        cme=cmes[0],
        radii=(0.0,),
        sample_values=V[:, :u, None].copy(),
        points=P,
        values=V[None, :, u:].copy(),
        policy_index=pol[None],
        bound=fold_rows[0][0],
        fold_cmes=tuple(cmes),
        fold_index=tuple(index),
        sample_index=used,
        rule=rule,
        metadata={
            **run_metadata(),
            "solve_seconds": round(time.perf_counter() - t0, 6),
            "crossfit": {
                "rule": rule,
                "folds": len(index),
                "seed": int(seed),
                "fold_sizes": [int(i.size) for i in index],
                "length_scales": [c.length_scales() for c in cmes],
            },
        },
    )


def _policy_index(policy: Policy, stage: int, X: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Indices into ``actions`` of ``policy(stage, X)``; refuses actions not in the set."""
    A = np.asarray(policy(stage, X), dtype=float)
    if A.ndim == 1:
        A = A[:, None]
    if A.shape != (X.shape[0], actions.shape[1]):
        raise ShapeError(
            f"the policy returned actions of shape {A.shape} at stage {stage}, expected "
            f"({X.shape[0]}, {actions.shape[1]})"
        )
    hit = np.all(np.isclose(A[:, None, :], actions[None, :, :], rtol=0.0, atol=1e-12), axis=2)
    bad = ~hit.any(axis=1)
    if bad.any():
        raise InputError(
            f"the policy's action {A[np.flatnonzero(bad)[0]].tolist()} at stage {stage} is not "
            f"one of the problem's actions {actions.tolist()}"
        )
    return np.argmax(hit, axis=1)


def _fixed_step(problem, bound, v_next, gram, actions, terms, index):
    step = bellman_step(problem, bound, v_next, gram, actions, terms)
    q = np.take_along_axis(step.q, index[:, None, None], 1)[:, 0, :]  # (n, R)
    return problem.stage_values(q, terms)


@dataclass(frozen=True, eq=False)
class PolicyValue(_OwnBackup):
    """The result of :func:`evaluate_policy`: a :class:`DPResult` whose values are those
    of the fixed ``fixed_policy`` (``policy_index``: its action at the output points), and
    whose :meth:`evaluate` applies that policy, not the max over actions."""

    fixed_policy: Policy | None = None

    def evaluate(self, states, stage: int = 0, *, max_bytes: int = 256 * 2**20):
        """Values (n, R) and the policy's action indices (n, R) at ``states`` and ``stage``."""
        N = self.horizon
        if isinstance(stage, bool) or int(stage) != stage or not 0 <= stage <= N:
            raise InputError(f"stage must be an integer in 0..{N}, got {stage!r}")
        X = as_matrix(states, "states", self.cme.transitions_.state_dim)
        terms = self.problem.terms(X)
        R = len(self.radii)
        if stage == N:
            v = terms.terminal
            return np.repeat(v[:, None], R, 1), np.zeros((X.shape[0], R), dtype=np.int64)
        acts = self.problem.action_array
        j = _policy_index(self.fixed_policy, stage, X, acts)
        vals = np.empty((X.shape[0], R))
        block = max(1, int(max_bytes // max(1, self.cme.query_bytes(1))))
        try:
            for start in range(0, X.shape[0], block):
                sl = slice(start, min(start + block, X.shape[0]))
                vals[sl] = _fixed_step(
                    self.problem,
                    self.bound,
                    self.sample_values[stage + 1],
                    self.cme.query_gram(X[sl]),
                    acts,
                    terms.rows(sl),
                    j[sl],
                )
        finally:
            self.bound.release()
        return vals, np.repeat(j[:, None], R, 1)

    def save(self, directory, *, force: bool = False, **kwargs):
        raise InputError(
            "a policy evaluation cannot be saved (it holds the policy as a function); "
            "save its values (to_dataframe) instead"
        )


def evaluate_policy(
    problem: Problem,
    cme: ConditionalMeanEmbedding,
    policy: Policy,
    ambiguity: AmbiguitySet | None = None,
    *,
    points=None,
) -> PolicyValue:
    """The (robust) value of a given Markov policy: the DP with the max over actions
    replaced by the policy's action.

    ``v_k(x) = inf_P E_P[v_{k+1}] at a = π_k(x)`` (safety; the problem's terms as in
    :func:`kdrc.solve`; for a cost the sup plus the stage cost), computed at the data's
    next states and at ``points``.  A policy chosen on other data (e.g.
    ``kdrc.solve(problem, cme_a).policy_fn()`` on one half) is so certified on
    ``cme``'s data, which did not choose it.

    Parameters
    ----------
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    cme : ConditionalMeanEmbedding
        A fitted embedding.
    policy : callable
        ``policy(stage, states (n, d)) -> actions (n, p)``, each row one of the
        problem's actions (e.g. :meth:`DPResult.policy_fn`).
    ambiguity : AmbiguitySet, optional
        Default :class:`~kdrc.ambiguity.Nominal`.  Sets with their own support points
        (``mmd-support``) are not supported.
    points : (G, d) array, optional

    Returns
    -------
    PolicyValue

    Notes
    -----
    Each stage computes the worst case at every action and keeps the policy's (M times
    the work of one action; the same work as a :func:`kdrc.solve` stage).
    """
    t0 = time.perf_counter()
    if not isinstance(problem, SafetyProblem | ReachAvoidProblem | CostProblem):
        raise InputError(f"unknown problem type {type(problem).__name__}")
    if not callable(policy):
        raise InputError(f"policy must be a callable (stage, states) -> actions, got {policy!r}")
    check_is_fitted(cme)
    _check_compatible(problem, cme, points)
    ambiguity = ambiguity or Nominal()
    actions = problem.action_array
    bound = ambiguity.bind(cme, actions)
    try:
        if bound.support_points is not None:
            raise InputError(
                f"evaluate_policy does not support {type(ambiguity).__name__} (a set with its "
                "own support points)"
            )
        tr = cme.transitions_
        m, N, R = tr.m, problem.horizon, len(bound.radii)
        P = (
            np.empty((0, tr.state_dim))
            if points is None
            else as_matrix(points, "points", tr.state_dim)
        )
        Q = np.vstack([tr.next_states, P])
        terms = problem.terms(Q)
        gram = cme.query_gram(Q)
        V = np.empty((N + 1, Q.shape[0], R))
        pol = np.empty((N, P.shape[0]), dtype=np.int64)
        V[N] = terms.terminal[:, None]
        for k in range(N - 1, -1, -1):
            j = _policy_index(policy, k, Q, actions)
            V[k] = _fixed_step(problem, bound, V[k + 1, :m], gram, actions, terms, j)
            pol[k] = j[m:]
    finally:
        bound.release()
    return PolicyValue(
        problem=problem,
        ambiguity=ambiguity,
        cme=cme,
        radii=tuple(bound.radii),
        sample_values=V[:, :m].copy(),
        points=P,
        values=np.ascontiguousarray(V[:, m:].transpose(2, 0, 1)),
        policy_index=np.repeat(pol[None], R, 0),
        bound=bound,
        diagnostics=bound.diagnostics(),
        calibration=bound.calibration,
        fixed_policy=policy,
        metadata={
            **run_metadata(),
            "solve_seconds": round(time.perf_counter() - t0, 6),
            "fixed_policy": True,
        },
    )
