"""Robust dynamic programming over the CME ambiguity sets (mesh-free).

The recursion only needs the value function at the data's next states
``x_i^+`` (that is where the CME integrates), so values are computed at those
m points and, alongside, at any output points (a grid).  The query Gram matrix
and the embedding's Cholesky factor are computed once and reused across all
stages and radii; all radii run in one pass (one column each).

Conventions: ``horizon = N`` transitions; stage 0 is the initial stage; the
value at stage N is the terminal value; decisions are taken at stages
0..N-1.  Safety: ``v_N = 1_S``, ``v_k = 1_S · max_a inf_P E_P[v_{k+1}]``
(clipped to [0, 1]).  Reach-avoid: ``v_N = 1_T``,
``v_k = 1_T + 1_{S∖T} · max_a inf_P E_P[v_{k+1}]``.  Cost:
``v_N = g``, ``v_k = min_a c(x, a) + sup_P E_P[v_{k+1}]``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from . import __version__
from ._validation import as_matrix
from .ambiguity import AmbiguitySet, BoundAmbiguity, Nominal
from .embedding import ConditionalMeanEmbedding, QueryGram
from .errors import InputError, NotFittedError, ShapeError
from .kernels import row_blocks
from .problems import CostProblem, Problem, ReachAvoidProblem, SafetyProblem

#: Largest query Gram matrix kept in memory across stages (bytes); larger
#: query sets are evaluated block by block at every stage instead.
DEFAULT_CACHE_BYTES = 1536 * 2**20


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


def _check_compatible(problem: Problem, cme: ConditionalMeanEmbedding) -> None:
    if getattr(cme, "_factor", None) is None:
        raise NotFittedError("the embedding is not fitted: call cme.fit(transitions) first")
    tr = cme.transitions_
    if problem.action_array.shape[1] != tr.action_dim:
        raise ShapeError(
            f"problem actions have dimension {problem.action_array.shape[1]}, the data's actions "
            f"have dimension {tr.action_dim}"
        )
    for name in ("safe_set", "target"):
        s = getattr(problem, name, None)
        if s is not None and s.dim != tr.state_dim:
            raise ShapeError(
                f"the {name} has dimension {s.dim}, the data's states have dimension {tr.state_dim}"
            )


@dataclass(frozen=True, eq=False)
class DPResult:
    """Values and policy of a robust DP, at the data's next states and output points.

    Attributes
    ----------
    problem, ambiguity, cme
        What was solved (specifications and the fitted embedding).
    radii : tuple of float
    sample_values : (N + 1, m, R) array
        Values at the data's next states for each stage and radius.
    points : (G, d) array
        Output points (may be empty).
    values : (R, N + 1, G) array
        Values at the output points.
    policy_index : (R, N, G) int array
        Index into ``problem.actions`` of the policy at the output points.
    support_values : (N + 1, k, R) array or None
        Values at an ambiguity set's own support points (an mmd-support grid).
    tiebreak_values : (N + 1, m) array or None
        Nominal values at the data's next states; robust decisions that tie are
        broken by the nominal Q-value (robust sets only).
    """

    problem: Problem
    ambiguity: AmbiguitySet
    cme: ConditionalMeanEmbedding
    radii: tuple[float, ...]
    sample_values: np.ndarray
    points: np.ndarray
    values: np.ndarray
    policy_index: np.ndarray
    bound: BoundAmbiguity
    metadata: dict = field(default_factory=dict)
    support_values: np.ndarray | None = None
    tiebreak_values: np.ndarray | None = None

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    def _radius_index(self, radius: float | None, index: int | None) -> int:
        if index is not None:
            if not 0 <= index < len(self.radii):
                raise InputError(f"radius index {index} out of range 0..{len(self.radii) - 1}")
            return index
        if radius is None:
            return 0
        hits = [i for i, r in enumerate(self.radii) if np.isclose(r, radius)]
        if not hits:
            raise InputError(f"radius {radius} was not solved; solved radii: {list(self.radii)}")
        return hits[0]

    def evaluate(
        self, states, stage: int = 0, *, max_bytes: int = 256 * 2**20
    ) -> tuple[np.ndarray, np.ndarray]:
        """Values and policy indices at ``states`` and ``stage``, all radii at once.

        The query Gram is built in row blocks of at most ``max_bytes``, so any
        number of states can be evaluated in bounded memory.

        Returns
        -------
        values : (n, R) array
        policy_index : (n, R) int array (zeros at the terminal stage)
        """
        N = self.horizon
        if isinstance(stage, bool) or int(stage) != stage or not 0 <= stage <= N:
            raise InputError(f"stage must be an integer in 0..{N}, got {stage!r}")
        X = as_matrix(states, "states", self.cme.transitions_.state_dim)
        terms = stage_terms(self.problem, X)
        R = len(self.radii)
        if stage == N:
            v = terminal_values(self.problem, X, terms)
            return np.repeat(v[:, None], R, 1), np.zeros((X.shape[0], R), dtype=np.int64)
        vals = np.empty((X.shape[0], R))
        idx = np.empty((X.shape[0], R), dtype=np.int64)
        per_row = max(1, self.cme.query_bytes(1))
        step = max(1, int(max_bytes // per_row))
        try:
            for start in range(0, X.shape[0], step):
                sl = slice(start, min(start + step, X.shape[0]))
                sub_terms = terms.rows(sl)
                gram = self.cme.query_gram(X[sl])
                qn = None
                if self.tiebreak_values is not None:
                    _, qn = _nominal_q(
                        self.problem,
                        self.cme,
                        self.tiebreak_values[stage + 1],
                        gram,
                        self.problem.action_array,
                        sub_terms,
                    )
                vals[sl], idx[sl] = bellman_step(
                    self.problem,
                    self.bound,
                    self.sample_values[stage + 1],
                    gram,
                    self.problem.action_array,
                    sub_terms,
                    extra_values=None
                    if self.support_values is None
                    else self.support_values[stage + 1],
                    tiebreak=qn,
                )
        finally:
            _release(self.bound)
        return vals, idx

    def value(self, states, stage: int = 0, *, radius: float | None = None) -> np.ndarray:
        """Value at ``states`` and ``stage``: (n, R), or (n,) for one ``radius``."""
        vals, _ = self.evaluate(states, stage)
        return vals if radius is None else vals[:, self._radius_index(radius, None)]

    def policy(
        self, stage: int, states, *, radius: float | None = None, radius_index: int | None = None
    ) -> np.ndarray:
        """Actions of the Markov deterministic policy at ``stage`` (0..N-1): (n, p)."""
        if not 0 <= int(stage) < self.horizon:
            raise InputError(f"policy stage must be in 0..{self.horizon - 1}, got {stage!r}")
        _, idx = self.evaluate(states, stage)
        return self.problem.action_array[idx[:, self._radius_index(radius, radius_index)]]

    # -- persistence and figures (implemented in kdrc.results and kdrc.plots)
    def save(self, directory, *, force: bool = False, **kwargs):
        """Write this result to ``directory`` atomically (see :func:`kdrc.results.save_result`)."""
        from .results import save_result

        return save_result(self, directory, force=force, **kwargs)

    def plot(self, ax=None, **kwargs):
        """Value function at the output points, one curve per radius (see :mod:`kdrc.plots`)."""
        from .plots import plot_values

        return plot_values(self, ax=ax, **kwargs)

    def plot_policy(self, ax=None, **kwargs):
        """Policy at the output points over stages (see :mod:`kdrc.plots`)."""
        from .plots import plot_policy

        return plot_policy(self, ax=ax, **kwargs)

    def __eq__(self, other: object) -> bool:
        from .results import results_equal

        return isinstance(other, DPResult) and results_equal(self, other)

    __hash__ = None  # type: ignore[assignment]

    def policy_fn(self, radius: float | None = None) -> Callable[[int, np.ndarray], np.ndarray]:
        """The policy as a callable ``(stage, states) -> actions`` (for rollouts)."""
        r = self._radius_index(radius, None)
        return lambda stage, states: self.policy(stage, states, radius_index=r)


def solve(
    problem: Problem,
    cme: ConditionalMeanEmbedding,
    ambiguity: AmbiguitySet | None = None,
    *,
    points=None,
    progress: Callable[[int, int], None] | None = None,
    max_cache_bytes: int = DEFAULT_CACHE_BYTES,
) -> DPResult:
    """Robust value iteration for a safety, reach-avoid or cost problem.

    Parameters
    ----------
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    cme : ConditionalMeanEmbedding
        A fitted embedding.
    ambiguity : AmbiguitySet, optional
        Default :class:`~kdrc.ambiguity.Nominal`.
    points : (G, d) array, optional
        Output points where values and policy are reported (e.g. a grid).
    progress : callable, optional
        Called as ``progress(stages_done, horizon)`` after each stage.
    max_cache_bytes : int
        The query Gram matrix (m + G rows, m columns) is kept across stages when
        it fits; otherwise it is rebuilt block by block at every stage.

    Returns
    -------
    DPResult
    """
    t0 = time.perf_counter()
    if not isinstance(problem, SafetyProblem | ReachAvoidProblem | CostProblem):
        raise InputError(f"unknown problem type {type(problem).__name__}")
    _check_compatible(problem, cme)
    ambiguity = ambiguity or Nominal()
    bound = ambiguity.bind(cme, problem.action_array)
    tr = cme.transitions_
    m, N, R = tr.m, problem.horizon, len(bound.radii)
    P = np.empty((0, tr.state_dim)) if points is None else as_matrix(points, "points", tr.state_dim)
    extra = getattr(bound, "extra_points", None)
    E = np.empty((0, tr.state_dim)) if extra is None else np.asarray(extra, dtype=float)
    Q = np.vstack([tr.next_states, P, E])
    n = Q.shape[0]
    G = P.shape[0]
    actions = problem.action_array
    terms_all = stage_terms(problem, Q)

    cache = cme.query_gram(Q) if cme.query_bytes(n) <= max_cache_bytes else None
    blocks = (
        [slice(0, n)]
        if cache is not None
        else list(row_blocks(n, m, max(2**26, max_cache_bytes // 4)))
    )

    V = np.empty((N + 1, n, R))
    pol = np.empty((N, G, R), dtype=np.int64)  # kept at the output points only
    V[N] = terminal_values(problem, Q, terms_all)[:, None]
    # sets that keep both bounds (mmd-support with report_bounds): the other side of each step
    # and of the DP value itself: exact value <= other side of the backup + the largest
    # gap carried from the next stage, on the rows the next backup integrates over
    other_side = value_other = sup_gap = None
    cost = isinstance(problem, CostProblem)
    if getattr(getattr(bound, "spec", None), "report_bounds", False):
        other_side = np.empty((N + 1, G, R))
        other_side[N] = V[N, m : m + G]
        value_other = other_side.copy()
        sup_gap = np.zeros((N + 1, R))
        support_rows = slice(m + G, n) if extra is not None else slice(0, m)
    # Robust decisions that tie (e.g. every bound 0) are broken by the nominal Q-value.
    track = not isinstance(ambiguity, Nominal)
    Vn = np.empty((N + 1, n)) if track else None
    if track:
        Vn[N] = V[N, :, 0]
    try:
        for k in range(N - 1, -1, -1):
            v_next = V[k + 1, :m]
            rows_other = None if other_side is None else np.empty((n, R))
            for sl in blocks:
                gram = cache if cache is not None else cme.query_gram(Q[sl])
                ev = None if extra is None else V[k + 1, m + G :]
                terms = terms_all.rows(sl)
                qn = None
                if track:
                    Vn[k, sl], qn = _nominal_q(problem, cme, Vn[k + 1, :m], gram, actions, terms)
                V[k, sl], idx = bellman_step(
                    problem, bound, v_next, gram, actions, terms, extra_values=ev, tiebreak=qn
                )
                lo, hi = min(max(sl.start, m), m + G), min(max(sl.stop, m), m + G)
                pol[k, lo - m : hi - m] = idx[lo - sl.start : hi - sl.start]
                if other_side is not None:
                    W_other = bound.last_other
                    pts = slice(lo - sl.start, hi - sl.start)
                    other_side[k, lo - m : hi - m] = _other_side(
                        problem, W_other[pts], terms.rows(pts)
                    )
                    carried = (-1.0 if cost else 1.0) * sup_gap[k + 1]
                    rows_other[sl] = _other_side(problem, W_other + carried[None, None, :], terms)
            if other_side is not None:
                value_other[k] = rows_other[m : m + G]
                diff = rows_other[support_rows] - V[k, support_rows]
                sup_gap[k] = np.maximum((-diff if cost else diff).max(axis=0, initial=0.0), 0.0)
            if progress is not None:
                progress(N - k, N)
    finally:
        _release(bound)
    return DPResult(
        problem=problem,
        ambiguity=ambiguity,
        cme=cme,
        radii=tuple(bound.radii),
        sample_values=V[:, :m].copy(),
        points=P,
        values=np.ascontiguousarray(V[:, m : m + G].transpose(2, 0, 1)),
        support_values=None if extra is None else V[:, m + G :].copy(),
        tiebreak_values=None if Vn is None else Vn[:, :m].copy(),
        policy_index=np.ascontiguousarray(pol.transpose(2, 0, 1)),
        bound=bound,
        metadata={
            **(
                {"ambiguity_diagnostics": dict(bound.diagnostics)}
                if getattr(bound, "diagnostics", None) is not None
                else {}
            ),
            **(
                {
                    "bellman_bounds": {
                        "side": "lower" if cost else "upper",
                        "values": np.round(other_side.transpose(2, 0, 1), 12).tolist(),
                        "note": "other side of each stage's Bellman backup of the stored "
                        "next-stage values at the output points, (R, N+1, G); minus "
                        "result.values it is that step's certified gap",
                    },
                    "value_bounds": {
                        "side": "lower" if cost else "upper",
                        "values": np.round(value_other.transpose(2, 0, 1), 12).tolist(),
                        "sup_gap": np.round(sup_gap.T, 12).tolist(),
                        "note": "other side of the exact robust value (the inner problems "
                        "solved exactly) at the output points, (R, N+1, G): result.values "
                        "and these bracket it. sup_gap (R, N+1): the largest such gap on "
                        "the support each stage's values are integrated over",
                    },
                }
                if other_side is not None
                else {}
            ),
            **(
                {"radius_calibration": bound.calibration.to_dict()}
                if getattr(bound, "calibration", None) is not None
                else {}
            ),
            "kdrc_version": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "solve_seconds": round(time.perf_counter() - t0, 6),
        },
    )
