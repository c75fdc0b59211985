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

import numpy as np

from kdrc.ambiguity.sets import AmbiguitySet, Nominal
from kdrc.control.backup import (
    _nominal_q,
    _other_side,
    _release,
    bellman_step,
    stage_terms,
    terminal_values,
)
from kdrc.control.result import DPResult
from kdrc.core.errors import InputError, ShapeError
from kdrc.core.problems import CostProblem, Problem, ReachAvoidProblem, SafetyProblem
from kdrc.core.provenance import run_metadata
from kdrc.core.validation import as_matrix, check_is_fitted
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import row_blocks

__all__ = ["DEFAULT_CACHE_BYTES", "DPResult", "solve"]

#: Largest query Gram matrix kept in memory across stages (bytes); larger
#: query sets are evaluated block by block at every stage instead.
DEFAULT_CACHE_BYTES = 1536 * 2**20


def _check_compatible(problem: Problem, cme: ConditionalMeanEmbedding) -> None:
    check_is_fitted(cme)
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
        Default :class:`~kdrc.ambiguity.sets.Nominal`.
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
            **run_metadata(),
            "solve_seconds": round(time.perf_counter() - t0, 6),
        },
    )
