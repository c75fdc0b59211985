"""A calibrated, tail-adaptive ambiguity set: a Clopper–Pearson band on the law of V(X⁺).

``calibrated`` (:class:`Calibrated`) is the set a user who wants a value to act on
should take: no radius to choose, only a confidence.  At each query (x, a) and
stage, the embedding's weights β(x, a) over the data's next states give an estimated
law of the next-stage value ``V(X⁺)``; the set is every law whose CDF lies below an
upper Clopper–Pearson band around it (:mod:`kdrc.solvers.band`), with

- the band's sample size the Kish effective size of the weights,
  ``n_eff = (Σβ)² / Σβ²`` (computed once per query and action);
- an extra atom at the values' lower bound (0 for safety and reach-avoid) that may
  carry the zero-success mass ``≈ ln(1/α)/n_eff``: the mass that may leave the safe
  set where no sample did.  A uniform ball (MMD, TV) spends its slack everywhere;
  this band spends it in the tails, where safety is lost;
- for cost (``sense = "sup"``) the mirrored band, whose extra atom takes the largest
  next-stage value seen (the cost-to-go at unseen next states is assumed to be at
  most that);
- per-backup level α (the band's miss probability at one query) chosen from the
  confidence of the *final* value, not equal to it (see :func:`backup_level`).

The estimated CDF at the thresholds is ``Σ_i β_i 1[v_i < t_j]`` with the signed,
normalised weights (from the explicit weights kept per query Gram, one binned pass a
stage, :func:`binned_cdf`; else one embedding solve for all thresholds), clipped to [0, 1]
and made nondecreasing; unnormalised weights that sum to less than one
(``normalize=False``) put the missing mass at the lower bound.  Values are rounded
down to at most ``levels`` thresholds (every distinct value when there are fewer;
else quantiles of the values), which only lowers the bound.

What is guaranteed, and what is not: see ``docs/certificates.md``.  In short, the
coverage of the true value of the returned policy is *measured* (on systems with a
known law, ``benchmarks/coverage.py``), not proved: the band treats the weighted
sample as ``n_eff`` independent draws from the conditional law, which the kernel
smoother only approximates, and it does not see the smoother's bias.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from scipy import sparse

from kdrc.ambiguity.base import (
    Bound,
    Sense,
    WorstCase,
    check_values,
    per_gram,
    register,
    row_block,
)
from kdrc.ambiguity.calibration import check_confidence, check_level
from kdrc.core.errors import InputError
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import Delta
from kdrc.solvers.band import band_lower, cp_table, monotone_cdf

__all__ = ["Calibrated", "backup_level", "min_transitions"]

#: Construction recorded in a result's diagnostics.
#: Default :attr:`_BoundCalibrated.max_weight_bytes` (the DP's query-Gram cache size).
WEIGHT_BYTES = 1536 * 2**20

#: dtype of the explicit weights the DP keeps: float32 halves their memory and each
#: stage's pass over them; the rounding is bounded and added to the CDF (:data:`CHUNK`).
WEIGHT_DTYPE = np.float32

#: Samples per float32 partial sum.  A weight stored in float32 and a recursive float32
#: sum of at most CHUNK of them err by at most (CHUNK + 1) u Σ|β_i| (the unit roundoff
#: u = 2⁻²⁴; Higham, *Accuracy and Stability*, §4.2), the float64 sums after that by
#: far less.  A CDF value is a ratio of two such sums near 1 (or, unnormalised, a
#: difference), so it errs by at most about twice that: each one is raised by
#: 2.5 (CHUNK + 2) u ‖β‖₁ (2.7e-6 ‖β‖₁ at 16), which keeps it at or above the float64
#: one (an exact 0, a sum with no sample in it, is left as it is).
CHUNK = 16

#: Query rows of the CDF, the Clopper–Pearson lookup and the worst case taken at a time.
ROWS = 512

CONSTRUCTION = "clopper-pearson band on the law of V(X+) under the CME weights (Kish n_eff)"


def backup_level(confidence: float) -> float:
    """The per-backup miss probability α for a final confidence (the ``level = None`` rule).

    ``α = min(0.5, 4 (1 − confidence))``: 0.2 at 0.95, 0.04 at 0.99, 0.4 at 0.9, 0.5 at
    0.8.  The rule is calibrated, not derived: per-backup misses at different states
    point different ways and mostly cancel over the horizon, so a per-backup level
    equal to the final one is far too strict (a study of the TCL found per-backup
    misses of 4.5 % at α = 0.2 with a final coverage of 1.000).  Its coverage is
    measured by ``benchmarks/coverage.py`` (docs/certificates.md), where it meets
    the stated confidence on the systems measured; it is not a theorem.
    """
    c = check_confidence(confidence)
    return float(min(0.5, 4.0 * (1.0 - c)))


def min_transitions(alpha: float) -> int:
    """Fewest transitions of an action for a backup to certify at least 1/2.

    With ``n`` transitions, all of whose next states keep the value 1, the band still
    puts ``1 − α^(1/n)`` on the lower bound: the certified value is ``α^(1/n)``, at
    least 1/2 from ``n >= ln(1/α) / ln 2`` on.
    """
    return max(1, math.ceil(math.log(1.0 / alpha) / math.log(2.0) - 1e-12))


@register
@dataclass(frozen=True)
class Calibrated:
    """Calibrated, tail-adaptive ambiguity set (the recommended one; see the module).

    Parameters
    ----------
    confidence : float
        The stated confidence in (0, 1) that the robust value lies below (cost: above)
        the true value of the returned policy.
    level : float, optional
        Per-backup miss probability α in (0, 1) of the band; None (default): from the
        confidence by :func:`backup_level`.
    levels : int
        Most value thresholds per backup (>= 2); values between them are rounded to
        the conservative side.
    calibration : str, optional
        How ``level`` was chosen, in words (written by
        :func:`kdrc.control.calibrate.calibrate_level`; recorded in the result).
    """

    confidence: float = 0.95
    level: float | None = None
    levels: int = 64
    calibration: str | None = None
    name: str = field(default="calibrated", init=False)

    #: Problem-file message for ``radii`` given with this set (see AmbiguityConfig).
    radii_refused: ClassVar[str] = (
        "type = 'calibrated' chooses its own band from the data and takes no radii; "
        "remove 'radii' and set 'confidence' (e.g. 0.95), or pick a set with radii "
        "such as 'mmd-ball'"
    )

    def __post_init__(self) -> None:
        check_confidence(self.confidence)
        if self.level is not None:
            check_level(self.level, "per-backup")
        if isinstance(self.levels, bool) or int(self.levels) != self.levels or self.levels < 2:
            raise InputError(f"levels must be an integer >= 2, got {self.levels!r}")

    @property
    def radii(self) -> tuple[float, ...]:
        return (0.0,)

    @property
    def alpha(self) -> float:
        """The per-backup level α used."""
        return float(self.level) if self.level is not None else backup_level(self.confidence)

    def stage_bytes(self, *, m: int, queries: int, actions: int, blocked: bool) -> int:
        """Bytes of the explicit weights the DP keeps (:func:`kdrc.ambiguity.base.stage_bytes`).

        ``4 n m`` (float32, :data:`WEIGHT_DTYPE`) with a delta action kernel (half the
        query Gram), ``4 n M m`` otherwise; 0 above :data:`WEIGHT_BYTES`, where each
        stage solves instead.
        """
        size = np.dtype(WEIGHT_DTYPE).itemsize
        w = size * int(queries) * int(m) * (1 if blocked else int(actions))
        return w if w <= WEIGHT_BYTES else 0

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundCalibrated:
        alpha = self.alpha
        if actions is not None:
            _check_counts(cme, np.asarray(actions, dtype=float), alpha)
        return _BoundCalibrated(cme, alpha, int(self.levels), self)


def _check_counts(cme: ConditionalMeanEmbedding, actions: np.ndarray, alpha: float) -> None:
    """Refuse an action with too few transitions to certify anything (delta action kernel)."""
    kernel = cme.kernel_
    if not (kernel.combine == "product" and isinstance(kernel.action, Delta)):
        return
    need = min_transitions(alpha)
    data = cme.transitions_.actions
    for a in actions.reshape(actions.shape[0], -1):
        count = int(np.all(data == a[None, :], axis=1).sum())
        if count < need:
            raise InputError(
                f"calibrated: action {a.tolist()} has {count} transition(s) in the data; "
                f"the band at per-backup level α = {alpha:.3g} needs at least {need} for a "
                "backup to certify any value above 1/2 (record more transitions that take "
                "it, or remove it from the problem's actions)"
            )


def _bin_matrix(k: np.ndarray, L: int, dtype, chunk: int | None):
    """The sparse 0/1 (sub-)bin matrix of samples in bins ``k`` (0..L), and ``ends``.

    Row ``r`` of ``S`` sums the samples of one (sub-)bin; ``ends[j]`` is the number of
    (sub-)bins through bin ``j``, so that the cumulative sum of ``S @ B`` over its rows,
    with a leading zero row, taken at ``ends`` is the sum over the samples with
    ``k_i <= j``.  ``chunk``: each bin is split into sub-bins of at most that many samples.
    """
    size = k.size
    if chunk is None:
        rows, ends = k, np.arange(1, L + 2)
    else:
        order = np.argsort(k, kind="stable")
        counts = np.bincount(k, minlength=L + 1)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        ends = np.cumsum(-(-counts // chunk))  # sub-bins through bin k
        rank = np.empty(size, dtype=np.int64)
        rank[order] = np.arange(size) - first[k[order]]
        rows = (ends - (-(-counts // chunk)))[k] + rank // chunk
    S = sparse.csr_matrix(
        (np.ones(size, dtype=dtype), (rows, np.arange(size))),
        shape=(int(ends[-1]), size),
    )
    return S, ends


def _bin_sums(S, ends: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``Σ_{k_i <= j} B_i`` (L + 1, columns of B): the (sub-)bins' sums in B's dtype, then
    their cumulative sum in float64 (row by row: ``np.cumsum`` along the first axis of a
    C-ordered array, and ``np.add.reduceat`` over the rows, each took 1.2-1.8 times as
    long; the sums are the same, sequential, in the same order)."""
    P = S @ B
    Z = np.empty((P.shape[0] + 1, B.shape[1]))
    Z[0] = 0.0
    for r in range(P.shape[0]):
        np.add(Z[r], P[r], out=Z[r + 1])
    return Z[ends]


def binned_cdf(
    blocks: list[tuple[np.ndarray, np.ndarray]],
    u: np.ndarray,
    t: np.ndarray,
    n: int,
    chunk: int | None = None,
    below: np.ndarray | None = None,
) -> np.ndarray:
    """``Σ_i β_i 1[u_i < t_j]`` at every threshold and, last, ``Σ_i β_i``: (n, M, L + 1).

    From explicit weights (:meth:`ConditionalMeanEmbedding.weight_blocks`): each sample
    falls in the bin of the thresholds it lies between; one pass over the weights sums
    each bin (a sparse 0/1 matrix times the sample-major weights, in the weights'
    dtype), and a cumulative sum over the bins in float64 gives the CDF.  O(n m) per
    call whatever L is, against O(n m L) for the same columns through
    :meth:`ConditionalMeanEmbedding.expect`.  ``chunk``: bins are split into sums of at
    most that many samples (bounding the rounding of a float32 sum: :data:`CHUNK`).
    ``below`` (M, L + 1), if given, receives the number of samples in each sum (0: the
    sum is an exact 0, with no rounding).  (The DP's backups do the same, a block of
    queries at a time: :meth:`_BoundCalibrated.worst_case`.)
    """
    L = t.size
    E = np.zeros((n, len(blocks), L + 1))
    for j, (idx, B) in enumerate(blocks):
        if not idx.size:
            continue
        k = np.searchsorted(t, u[idx], side="right")  # u_i < t_j  <=>  k_i <= j
        if below is not None:
            below[j] = np.cumsum(np.bincount(k, minlength=L + 1))
        S, ends = _bin_matrix(k, L, B.dtype, chunk)
        E[:, j, :] = _bin_sums(S, ends, B).T
    return E


def _cdf(E: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """The estimated CDF at the thresholds from ``E`` (..., L + 1) of :func:`binned_cdf`.

    Weights that sum to less than one (normalize=False: ridge shrinkage) leave mass
    unaccounted for; it is put at the lower bound (the conservative side), so the
    robust value stays below the nominal one.  A sum above one is normalised.  The
    result is clipped to [0, 1] and made nondecreasing (:func:`monotone_cdf`); ``up``, a
    bound on the rounding of ``E``, is added before that (so that a sum below ``-up``
    still clips to an exact 0).
    """
    total = E[..., -1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        F = np.where(
            total >= 1.0,
            E[..., :-1] / np.where(total >= 1.0, total, 1.0),
            E[..., :-1] + (1.0 - total),
        )
    if up is not None:
        F += up
    return monotone_cdf(F)


def _thresholds(u: np.ndarray, levels: int) -> np.ndarray:
    """Positive thresholds: every distinct positive value, or ``levels`` quantiles of them.

    Quantiles put the thresholds where the values crowd, so that rounding down (by at
    most the gap to the next threshold) moves little mass far; the largest value is
    always one.  (Spacing them as the quantiles of a density ∝ sqrt(p), which minimises
    gap × mass, measured no better on the TCL.)
    """
    pos = np.unique(u[u > 0])
    if pos.size <= levels:
        return pos
    q = np.quantile(pos, np.linspace(0.0, 1.0, levels), method="inverted_cdf")
    return np.unique(q)


def _rows(sl: slice | np.ndarray) -> int:
    """Queries in a block of :meth:`_BoundCalibrated._weights`: a slice or an index array."""
    return sl.stop - sl.start if isinstance(sl, slice) else int(sl.size)


@dataclass(eq=False)
class _BoundCalibrated(Bound):
    cme: ConditionalMeanEmbedding
    alpha: float
    levels: int
    spec: Calibrated
    radii: tuple[float, ...] = (0.0,)

    def __post_init__(self) -> None:
        self._warm: dict = {}
        self._neff_stats: list[np.ndarray] = []

    #: Largest explicit weights (:meth:`ConditionalMeanEmbedding.weight_blocks`) kept per
    #: query Gram, in bytes; above it each stage takes the CDF by one embedding solve.
    max_weight_bytes: ClassVar[int] = WEIGHT_BYTES
    #: dtype they are kept in (:data:`WEIGHT_DTYPE`).
    weight_dtype: ClassVar[type] = WEIGHT_DTYPE
    #: ``worst_case`` takes ``needed``: the queries whose values the DP keeps (inside S,
    #: outside the target).  The others get the anchor for every action (a tie, which
    #: the nominal Q-value breaks); their explicit weights are never built.
    skips_rows: ClassVar[bool] = True

    def _weights(self, gram, actions: np.ndarray, needed: np.ndarray | None = None):
        """The explicit weights at ``gram`` (kept with it), or None: the per-stage solve.

        Kept when they fit :attr:`max_weight_bytes` (for a delta action kernel they are
        the size of the query Gram), a block of :data:`ROWS` queries at a time:
        ``[(rows, [(idx, B) per action]) per block]``, so that each stage's pass over
        them works on one block (its bins, CDF, lookups and worst case) while it is in
        cache.  They cost one solve per action block, the one the effective sizes need
        anyway, and they give those sizes too.  With ``needed`` (n,) bool only those
        queries' weights are built (a block is then an index array, not a slice); the
        others' effective sizes are set to 1 (their rows are never looked up).
        """
        store = per_gram(self, gram)
        rows_kept = None if needed is None else np.flatnonzero(needed)
        key = ("weights", actions.tobytes(), None if rows_kept is None else rows_kept.tobytes())
        if key not in store:
            blocks = None
            dt = np.dtype(self.weight_dtype)
            n, M = gram.shape[0], actions.shape[0]
            kept = n if rows_kept is None else rows_kept.size
            size = self.cme.weight_bytes(kept, M) // 8 * dt.itemsize
            if size <= self.max_weight_bytes:
                blocks = []
                ne = np.zeros((n, M)) if rows_kept is None else np.ones((n, M))
                slack = np.zeros((n, M))
                for lo in range(0, kept, ROWS):
                    if rows_kept is None:
                        sl: slice | np.ndarray = slice(lo, min(n, lo + ROWS))
                    else:
                        sl = rows_kept[lo : lo + ROWS]
                    part = self.cme.weight_blocks(
                        actions, gram=row_block(gram, sl), block=ROWS, dtype=dt
                    )
                    for j, (_, B) in enumerate(part):
                        if B.shape[0]:  # Kish's n_eff and Σ|β| of the stored weights
                            # (float64 sums of the float32 weights, without a float64 copy)
                            s1 = B.sum(axis=0, dtype=np.float64)
                            s2 = np.einsum("ij,ij->j", B, B, dtype=np.float64)
                            with np.errstate(divide="ignore", invalid="ignore"):
                                ne[sl, j] = np.where(s2 > 0, s1 * s1 / np.where(s2 > 0, s2, 1), 0)
                            slack[sl, j] = np.abs(B).sum(axis=0, dtype=np.float64)
                    blocks.append((sl, part))
                u32 = float(np.finfo(dt).eps) / 2.0  # unit roundoff
                eps = 0.0 if dt == np.float64 else 2.5 * (CHUNK + 2) * u32
                store[("n_eff", actions.tobytes())] = ne
                store[("slack", actions.tobytes())] = eps * slack
                self._neff_stats.append(ne.ravel() if rows_kept is None else ne[rows_kept].ravel())
            store[key] = blocks
        return store[key]

    def n_eff(self, gram, actions: np.ndarray, needed: np.ndarray | None = None) -> np.ndarray:
        """Kish effective sample size (n, M) of the signed, normalised weights at ``gram``
        (the diagnostics' statistics count the ``needed`` rows only, as with the explicit
        weights)."""
        store = per_gram(self, gram)
        key = ("n_eff", np.asarray(actions).tobytes())
        if key not in store:
            out = self.cme.effective_sizes(actions, gram=gram)
            store[key] = out
            self._neff_stats.append((out if needed is None else out[needed]).ravel())
        return store[key]

    def _table(
        self, gram, actions: np.ndarray, needed: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The Clopper–Pearson table's rows for the effective sizes at ``gram`` and the
        offset of each query's row (:meth:`CPTable.prepare`): n_eff does not change from
        stage to stage, so neither do they."""
        store = per_gram(self, gram)
        key = ("cp", self.alpha, actions.tobytes())
        if key not in store:
            store[key] = cp_table(self.alpha).prepare(self.n_eff(gram, actions, needed))
        return store[key]

    #: ``worst_case`` takes ``nominal_values`` and, from the explicit weights, returns
    #: their nominal expectations (the DP's tie-break) in the same pass over the weights.
    gives_nominal: ClassVar[bool] = True

    def worst_case(
        self,
        values,
        gram,
        actions,
        sense: Sense,
        *,
        support_values=None,
        needed=None,
        nominal_values=None,
    ) -> WorstCase:
        V = check_values(values, gram, 1)
        v = V[:, 0]
        actions = np.asarray(actions, dtype=float)
        if sense == "inf":
            anchor = min(0.0, float(v.min()))
            u = v - anchor
        else:
            anchor = float(v.max())
            u = anchor - v
        t = _thresholds(u, self.levels)
        n, M = gram.shape[0], actions.shape[0]
        if t.size == 0:  # every value at the anchor
            return WorstCase(np.full((n, M, 1), anchor))
        L = t.size
        nominal = None
        if needed is not None:
            needed = np.asarray(needed, dtype=bool).reshape(-1)
            if needed.shape != (n,):
                raise InputError(f"needed has {needed.size} entries for {n} queries")
            if needed.all():
                needed = None
        blocks = self._weights(gram, actions, needed)
        table, offsets = self._table(gram, actions, needed)
        gaps = np.diff(t, prepend=0.0)
        lower = np.empty((n, M)) if blocks is None or needed is None else np.zeros((n, M))
        if blocks is None:  # one embedding solve of the L + 1 indicator columns
            cols = np.empty((u.shape[0], L + 1))
            cols[:, :-1] = u[:, None] < t[None, :]
            cols[:, -1] = 1.0
            E = self.cme.expect(cols, gram=gram, actions=actions)  # (n, M, L + 1)
            for lo in range(0, n, ROWS):  # a few MB at a time, however many thresholds
                sl = slice(lo, min(n, lo + ROWS))
                F = _cdf(E[sl])
                U = cp_table(self.alpha).lookup_prepared(table, offsets[sl], F)
                lower[sl] = band_lower(t, U)
        else:
            single = any(B.dtype != np.float64 for _, B in blocks[0][1] if B.size)
            slack = per_gram(self, gram)[("slack", actions.tobytes())] if single else None
            # each action's bins at this stage (the same for every block of queries)
            bins, first = [], np.zeros(M, dtype=np.int64)
            for j, (idx, B) in enumerate(blocks[0][1]):
                if not idx.size:
                    bins.append(None)  # no data: E = 0, F = 1, the value's lower bound
                    continue
                k = np.searchsorted(t, u[idx], side="right")  # u_i < t_j  <=>  k_i <= j
                # the first k.min() thresholds have no sample below: an exact 0 there
                first[j] = int(k.min())
                bins.append(_bin_matrix(k, L, B.dtype, CHUNK if single else None))
            lookup = cp_table(self.alpha).lookup_prepared
            if nominal_values is not None:  # each action's nominal values, in B's dtype
                vn = np.asarray(nominal_values, dtype=float).reshape(-1)
                if vn.shape != (u.shape[0],):
                    raise InputError(
                        f"nominal_values has {vn.size} entries for {u.shape[0]} samples"
                    )
                nominal = np.zeros((n, M))
                vn_j = [vn[idx].astype(B.dtype) for idx, B in blocks[0][1]]
            for sl, part in blocks:
                E = np.zeros((_rows(sl), M, L + 1))
                for j, (_, B) in enumerate(part):
                    if bins[j] is not None:
                        E[:, j, :] = _bin_sums(*bins[j], B).T
                        if nominal_values is not None:  # float32: to about 1e-6 (a tie-break)
                            nominal[sl, j] = vn_j[j] @ B
                F = self._band_cdf(E, slack, sl, first)
                U = lookup(table, offsets[sl], F)
                np.subtract(1.0, U, out=U)
                lower[sl] = U @ gaps  # band_lower
        out = anchor + lower if sense == "inf" else anchor - lower
        return WorstCase(out[..., None], nominal=nominal)

    def _band_cdf(self, E: np.ndarray, slack, sl: slice, first: np.ndarray) -> np.ndarray:
        """The CDF (w, M, L) of a block of queries from its bin sums ``E`` (w, M, L + 1):
        :func:`_cdf`, with the float32 rounding ``slack`` (n, M) added on the conservative
        side except where the CDF is an exact 0 (below ``first`` (M,), every sample of the
        action above the threshold, with total weight at least 1)."""
        if slack is None:
            return _cdf(E)
        tot = E[..., -1]
        if self.cme.normalize:  # normalised weights sum to 1 but for float32 rounding
            tot[np.abs(tot - 1.0) <= 1e-4] = 1.0
        total = E[..., -1:]
        whole = total >= 1.0
        if np.all(whole):
            F = E[..., :-1] / total
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                F = np.where(
                    whole, E[..., :-1] / np.where(whole, total, 1.0), E[..., :-1] + (1.0 - total)
                )
        F += slack[sl][..., None]
        for j in np.flatnonzero(first):
            head = F[:, j, : first[j]]
            head[whole[:, j, 0]] = 0.0  # 0 / total: no rounding
        return monotone_cdf(F)

    def diagnostics(self) -> dict[str, Any] | None:
        d: dict[str, Any] = {
            "construction": CONSTRUCTION,
            "confidence": float(self.spec.confidence),
            "backup_level": self.alpha,
            "level_rule": (
                "min(0.5, 4(1-confidence))"
                if self.spec.level is None
                else (self.spec.calibration or "given")
            ),
            "levels": self.levels,
            "guarantee": "measured coverage (benchmarks/coverage.py), not a theorem; "
            "see docs/certificates.md",
        }
        if self._neff_stats:
            ne = np.concatenate(self._neff_stats)
            d["n_eff"] = {
                "min": float(ne.min()),
                "median": float(np.median(ne)),
                "max": float(ne.max()),
            }
        return d
