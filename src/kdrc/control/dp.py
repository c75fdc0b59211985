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
import warnings
from collections.abc import Callable

import numpy as np

from kdrc.ambiguity.base import AmbiguitySet, stage_bytes, stage_flops
from kdrc.ambiguity.nominal import Nominal
from kdrc.control.backup import bellman_step, other_side
from kdrc.control.result import DPResult, ValueBounds
from kdrc.core import resources
from kdrc.core.errors import InputError, KdrcSupportWarning, ShapeError
from kdrc.core.problems import CostProblem, Problem, ReachAvoidProblem, SafetyProblem
from kdrc.core.provenance import run_metadata
from kdrc.core.validation import as_matrix, check_is_fitted, check_magnitude
from kdrc.embedding.actions import ActionSupport, check_action_support
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.embedding.gram import QueryGram
from kdrc.kernels.base import Delta, row_blocks

__all__ = ["DEFAULT_CACHE_BYTES", "MIN_EFFECTIVE_SAMPLES", "DPResult", "solve"]

#: Smallest query-Gram cache (bytes): a solve keeps its query Gram across the stages
#: when it fits :func:`kdrc.core.resources.cache_budget` (this, or up to 40 % of the
#: available memory where there is more); larger query sets are evaluated block by
#: block at every stage instead.
DEFAULT_CACHE_BYTES = 1536 * 2**20

#: Output points whose weights' Kish effective sample size (of the action the
#: stage-0 policy takes there) is below this get a :class:`~kdrc.core.errors.KdrcSupportWarning`.
#: Measured (docs/accuracy.md): on the paper's TCL example (m = 7000, 35 points on
#: [18, 23]) it is 120-150 at the edges of S and 300-390 inside; 1 °C outside the
#: data it is 1.2-2.6; on the double integrator (m = 10⁴) 8.8 at the corners of the
#: data box and 1.1-3.5 at 0.2-0.5 outside it.
MIN_EFFECTIVE_SAMPLES = 5.0

#: At most this many output points are checked (an even subsample beyond it).
MAX_SUPPORT_POINTS = 4096


def _check_support(problem, cme, P: np.ndarray, gram, chosen) -> dict | None:
    """Warn once when output points lie outside the data's support (low effective sample
    size of their weights, :data:`MIN_EFFECTIVE_SAMPLES`); the summary for the metadata.

    The weights are those of the action the stage-0 policy takes at each point
    (``chosen``, an index per point, of the first radius): the stage-0 value is
    computed from them.  Only points whose value depends on the data are checked
    (inside S for safety, in S∖T for reach-avoid, every point for a cost).  ``gram`` is
    the query Gram of ``P``'s rows, or None to build it.
    """
    if P.shape[0] == 0 or chosen is None:
        return None
    live = problem.continues(problem.terms(P))
    idx = np.arange(P.shape[0]) if live is None else np.flatnonzero(live)
    if idx.size == 0:
        return None
    checked = idx
    if idx.size > MAX_SUPPORT_POINTS:
        checked = idx[np.linspace(0, idx.size - 1, MAX_SUPPORT_POINTS).round().astype(int)]
    sub = None
    if gram is not None and gram.matrix is not None:
        sub = gram.matrix[checked]
    elif gram is not None:
        sub = QueryGram(None, gram.features[checked], cme.m)
    with np.errstate(all="ignore"):
        ess_all = cme.effective_sample_size(P[checked], problem.action_array, gram=sub)
    ess = ess_all[np.arange(checked.size), np.asarray(chosen)[checked]]
    low = np.flatnonzero(ess < MIN_EFFECTIVE_SAMPLES)
    summary = {
        "threshold": MIN_EFFECTIVE_SAMPLES,
        "checked_points": int(checked.size),
        "below_threshold": int(low.size),
        "min_effective_samples": float(ess.min()),
    }
    if low.size:
        worst = low[np.argsort(ess[low])[:3]]
        pts = "; ".join(
            f"{np.array2string(P[checked[i]], precision=4, separator=', ')} (ESS {ess[i]:.2g})"
            for i in worst
        )
        sampled = "" if checked.size == idx.size else f" (an even sample of {idx.size})"
        warnings.warn(
            f"{low.size} of {checked.size} output points{sampled} rest on too few data: the "
            f"effective sample size of their weights is below {MIN_EFFECTIVE_SAMPLES:g} "
            "transitions (outside the data's support, or data too sparse there), so their "
            f"values extrapolate; worst: {pts}",
            KdrcSupportWarning,
            stacklevel=3,
        )
    return summary


def _check_compatible(
    problem: Problem, cme: ConditionalMeanEmbedding, points=None
) -> ActionSupport:
    """Check that ``problem`` (and the output ``points``) can be solved with ``cme``'s data.

    Raises
    ------
    ShapeError
        The problem's actions or state sets have another dimension than the data.
    InputError
        A problem action or an output point beyond ±1e150
        (:data:`~kdrc.core.validation.MAX_MAGNITUDE`, the data's own limit):
        its squared distances to the data would overflow.
    InputError
        A problem action outside the data's support: its effective count under the
        action kernel is below the threshold (:mod:`kdrc.embedding.actions`; for the
        delta kernel, no transition took it), so its value would be computed from
        (almost) no data.  Sums ``k_X + k_A`` and non-stationary action kernels are not
        checked.

    Returns
    -------
    ActionSupport
        The effective counts (recorded in the result's metadata).
    """
    check_is_fitted(cme)
    tr = cme.transitions_
    if problem.action_array.shape[1] != tr.action_dim:
        raise ShapeError(
            f"problem actions have dimension {problem.action_array.shape[1]}, the data's actions "
            f"have dimension {tr.action_dim}"
        )
    for name, s in problem.state_sets.items():
        if s.dim != tr.state_dim:
            raise ShapeError(
                f"the {name} has dimension {s.dim}, the data's states have dimension {tr.state_dim}"
            )
    check_magnitude(problem.action_array, "problem actions", tr.action_names)
    if points is not None:
        check_magnitude(as_matrix(points, "points", tr.state_dim), "output points", tr.state_names)
    return check_action_support(cme.kernel_, tr.actions, problem.action_array, seed=cme.seed)


def _check_resources(problem, cme, bound, G: int, E: int, ambiguity, cache_bytes: int) -> None:
    """The DP's memory and time (:func:`kdrc.core.resources.dp_need`): refuse or warn."""
    k = cme.kernel_
    rank = cme.rank_
    width = cme.query_bytes(1) // 8
    blocked = k.combine == "product" and isinstance(k.action, Delta)
    m, M, R = cme.transitions_.m, problem.action_array.shape[0], len(bound.radii)
    sizes = dict(m=m, queries=m + G + E, actions=M)
    need = resources.dp_need(
        m,
        G,
        problem.horizon,
        M,
        R,
        extra=E,
        width=width,
        robust=not isinstance(ambiguity, Nominal),
        other_side=bool(bound.keeps_other_side),
        worst_case_flops=stage_flops(ambiguity, radii=R, **sizes),
        worst_case_bytes=stage_bytes(ambiguity, blocked=blocked and width == m, **sizes),
        blocked=blocked,
        solve_flops=None if rank is None else 4.0 * m * rank,
        cache_bytes=cache_bytes,
    )
    resources.check([need], stacklevel=3)


def solve(
    problem: Problem,
    cme: ConditionalMeanEmbedding,
    ambiguity: AmbiguitySet | None = None,
    *,
    points=None,
    progress: Callable[[int, int], None] | None = None,
    max_cache_bytes: int | None = None,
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
    max_cache_bytes : int, optional
        The query Gram matrix (m + G rows, m columns) is kept across stages when
        it fits; otherwise it is rebuilt block by block at every stage.  Default
        :func:`kdrc.core.resources.cache_budget`: 1.5 GiB, or up to 40 % of the
        available memory where there is more.

    Returns
    -------
    DPResult

    Raises
    ------
    ResourceError
        The value arrays and query Gram would need more memory than is available
        (:mod:`kdrc.core.resources`); refused before they are allocated.  A long
        solve gets a :class:`~kdrc.core.errors.KdrcResourceWarning`.

    Warns
    -----
    KdrcSupportWarning
        Once per solve, when output points whose value depends on the data (inside S
        for safety, in S∖T for reach-avoid, all for a cost) have weights whose Kish
        effective sample size ``(Σβ)²/Σβ²`` (of the action the stage-0 policy takes,
        :meth:`~kdrc.embedding.cme.ConditionalMeanEmbedding.effective_sample_size`) is
        below :data:`MIN_EFFECTIVE_SAMPLES`: they lie outside the data's support (or
        the data are too sparse there).  The message gives the count and the three
        worst points; ``metadata["state_support"]`` records the numbers.  At most
        :data:`MAX_SUPPORT_POINTS` points are checked (an even subsample beyond).
    """
    t0 = time.perf_counter()
    if not isinstance(problem, SafetyProblem | ReachAvoidProblem | CostProblem):
        raise InputError(f"unknown problem type {type(problem).__name__}")
    support = _check_compatible(problem, cme, points)
    ambiguity = ambiguity or Nominal()
    bound = ambiguity.bind(cme, problem.action_array)
    tr = cme.transitions_
    m, N, R = tr.m, problem.horizon, len(bound.radii)
    P = np.empty((0, tr.state_dim)) if points is None else as_matrix(points, "points", tr.state_dim)
    extra = bound.support_points
    E = np.empty((0, tr.state_dim)) if extra is None else np.asarray(extra, dtype=float)
    if max_cache_bytes is None:
        max_cache_bytes = resources.cache_budget()
    try:
        _check_resources(problem, cme, bound, P.shape[0], E.shape[0], ambiguity, max_cache_bytes)
    except BaseException:
        bound.release()
        raise
    Q = np.vstack([tr.next_states, P, E])
    n = Q.shape[0]
    G = P.shape[0]
    actions = problem.action_array
    terms_all = problem.terms(Q)

    cache = cme.query_gram(Q) if cme.query_bytes(n) <= max_cache_bytes else None
    blocks = (
        [slice(0, n)]
        if cache is not None
        else list(row_blocks(n, m, max(2**26, max_cache_bytes // 4)))
    )

    V = np.empty((N + 1, n, R))
    pol = np.empty((N, G, R), dtype=np.int64)  # kept at the output points only
    V[N] = terms_all.terminal[:, None]
    # sets that keep both sides: the other side of each step and of the DP value itself:
    # exact value <= other side of the backup + the largest gap carried from the next
    # stage, on the rows the next backup integrates over
    keep_other = bound.keeps_other_side
    sign = 1.0 if problem.maximize else -1.0
    if keep_other:
        step_other = np.empty((N + 1, G, R))
        step_other[N] = V[N, m : m + G]
        value_other = step_other.copy()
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
            rows_other = np.empty((n, R)) if keep_other else None
            for sl in blocks:
                gram = cache if cache is not None else cme.query_gram(Q[sl])
                sv = None if extra is None else V[k + 1, m + G :]
                terms = terms_all.rows(sl)
                step = bellman_step(
                    problem,
                    bound,
                    v_next,
                    gram,
                    actions,
                    terms,
                    support_values=sv,
                    nominal_next=Vn[k + 1, :m] if track else None,
                    cme=cme,
                )
                if track:
                    Vn[k, sl] = step.nominal
                V[k, sl] = step.values
                lo, hi = min(max(sl.start, m), m + G), min(max(sl.stop, m), m + G)
                pts = slice(lo - sl.start, hi - sl.start)
                pol[k, lo - m : hi - m] = step.policy[pts]
                if keep_other:
                    step_other[k, lo - m : hi - m] = other_side(
                        problem, step.other_q[pts], terms.rows(pts)
                    )
                    rows_other[sl] = other_side(problem, step.other_q, terms, sign * sup_gap[k + 1])
            if keep_other:
                value_other[k] = rows_other[m : m + G]
                diff = sign * (rows_other[support_rows] - V[k, support_rows])
                sup_gap[k] = np.maximum(diff.max(axis=0, initial=0.0), 0.0)
            if progress is not None:
                progress(N - k, N)
    finally:
        bound.release()
    out_gram = None
    if cache is not None:
        rows = slice(m, m + G)
        out_gram = (
            QueryGram(cache.matrix[rows])
            if cache.matrix is not None
            else QueryGram(None, cache.features[rows], m)
        )
    support_summary = _check_support(problem, cme, P, out_gram, pol[0, :, 0] if N else None)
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
        bounds=None
        if not keep_other
        else ValueBounds(
            side="upper" if problem.maximize else "lower",
            step=np.ascontiguousarray(step_other.transpose(2, 0, 1)),
            value=np.ascontiguousarray(value_other.transpose(2, 0, 1)),
            sup_gap=np.ascontiguousarray(sup_gap.T),
        ),
        diagnostics=bound.diagnostics(),
        calibration=bound.calibration,
        metadata={
            **run_metadata(),
            "solve_seconds": round(time.perf_counter() - t0, 6),
            "action_kernel": {**cme.action_summary(), "support": support.to_dict()},
            "length_scales": cme.length_scales(),
            "state_support": support_summary,
        },
    )
