"""Worst case over a Clopper–Pearson band on the law of a value: closed forms over arrays.

The set.  A query has a weighted empirical law of a scalar ``u >= 0`` (the next-stage
value, shifted so that its known lower bound is 0) with effective sample size ``n``.
At thresholds ``0 = t_0 < t_1 < … < t_L`` the band bounds the law's CDF from above,

    Q(u < t_j) <= U_j = CP⁺(n, n F̂_j; α),     F̂_j = Σ_i w_i 1[u_i < t_j],

where ``CP⁺(n, s; α)`` is the one-sided upper Clopper–Pearson bound of a binomial
proportion with ``s`` successes in ``n`` trials (the ``(1 − α)`` quantile of
Beta(s + 1, n − s); 1 when ``s >= n``).  ``Q`` ranges over *all* laws on ``[0, ∞)``,
not only those on the sample's values: the ``j = 1`` term with zero successes below
the smallest value (``U_1 ≈ ln(1/α) / n``) is mass that may sit at ``u = 0``, where no
sample fell (outside the safe set, for safety).

The worst case.  For ``u`` rounded down to the thresholds (``ũ = max{t_j : t_j <= u}``,
so ``ũ <= u`` and every bound below holds for ``u``),

    inf_Q E_Q[ũ] = Σ_{j=1}^{L} (t_j − t_{j−1}) (1 − U_j)

when ``U`` is nondecreasing in ``j`` (it is: ``F̂`` is made monotone first and CP⁺
increases in ``s``); the minimiser puts mass ``U_j − U_{j−1}`` at ``t_{j−1}``.  With
thresholds at every distinct sample value the rounding is exact, and the value is
the infimum over the set (checked against a linear programme in the tests).

``cp_upper`` evaluates CP⁺ directly; :class:`CPTable` tabulates it once per level on
a grid (``n`` rounded *down* to a geometric grid, ``F̂`` rounded *up* to a uniform
one: both make the bound larger, so the table is conservative) so that a DP stage
costs a lookup, not a beta quantile per query and threshold.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from scipy.special import betaincinv

__all__ = [
    "CPTable",
    "band_lower",
    "band_worst_case",
    "cp_upper",
    "kish",
    "monotone_cdf",
]


def cp_upper(n, frac, alpha: float) -> np.ndarray:
    """One-sided upper Clopper–Pearson bound for ``n · frac`` successes in ``n`` trials.

    Parameters
    ----------
    n : array_like
        Trials (> 0; real values allowed: the Beta quantile is continuous in them).
    frac : array_like
        Observed proportion in [0, 1].
    alpha : float
        Miss probability in (0, 1): the bound holds with probability >= 1 − α.

    Returns
    -------
    ndarray
        ``Beta(s + 1, n − s)`` quantile at 1 − α with ``s = n · frac``; 1 where ``s >= n``.
    """
    n = np.asarray(n, dtype=float)
    f = np.clip(np.asarray(frac, dtype=float), 0.0, 1.0)
    s = n * f
    b = n - s
    full = b <= 1e-12
    with np.errstate(all="ignore"):
        u = betaincinv(s + 1.0, np.where(full, 1.0, b), 1.0 - alpha)
    return np.where(full, 1.0, np.clip(u, f, 1.0))


def kish(weights: np.ndarray, axis: int = -1) -> np.ndarray:
    """Kish effective sample size ``(Σ w)² / Σ w²`` along ``axis`` (0 where all w are 0)."""
    w = np.asarray(weights, dtype=float)
    s1 = w.sum(axis=axis)
    s2 = np.square(w).sum(axis=axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s2 > 0, s1 * s1 / np.where(s2 > 0, s2, 1.0), 0.0)


def monotone_cdf(F: np.ndarray) -> np.ndarray:
    """``F`` along its last axis clipped to [0, 1] and made nondecreasing (running max).

    Signed CME weights can give an estimated CDF that dips or leaves [0, 1]; the
    running max is the smallest nondecreasing function above it (a larger CDF is the
    conservative side for a lower bound).
    """
    return np.maximum.accumulate(np.clip(F, 0.0, 1.0), axis=-1)


def band_lower(thresholds: np.ndarray, upper_cdf: np.ndarray) -> np.ndarray:
    """``Σ_j (t_j − t_{j−1}) (1 − U_j)`` with ``t_0 = 0``: the band's worst case.

    Parameters
    ----------
    thresholds : (L,) array
        ``0 < t_1 < … < t_L``.
    upper_cdf : (..., L) array
        ``U_j``, nondecreasing along the last axis.
    """
    t = np.asarray(thresholds, dtype=float)
    gaps = np.diff(t, prepend=0.0)
    return (1.0 - np.asarray(upper_cdf)) @ gaps


def band_worst_case(weights: np.ndarray, values: np.ndarray, n_eff, alpha: float) -> np.ndarray:
    """Exact worst case at every sample value (the reference, without tables or rounding).

    Parameters
    ----------
    weights : (q, m) array
        Nonnegative weights per query (normalised here).
    values : (m,) array
        ``u >= 0`` at the sample points.
    n_eff : (q,) array
        Effective sample size per query.
    alpha : float

    Returns
    -------
    (q,) array
        ``inf E_Q[u]`` over the laws ``Q`` on ``[0, ∞)`` with ``Q(u < t) <= U(t)`` at
        every distinct sample value ``t > 0``.
    """
    w = np.asarray(weights, dtype=float)
    w = w / w.sum(axis=1, keepdims=True)
    u = np.asarray(values, dtype=float)
    t = np.unique(u[u > 0])
    if t.size == 0:
        return np.zeros(w.shape[0])
    below = (u[:, None] < t[None, :]).astype(float)  # (m, L)
    F = monotone_cdf(w @ below)
    U = cp_upper(np.asarray(n_eff, dtype=float)[:, None], F, alpha)
    return band_lower(t, np.maximum.accumulate(U, axis=1))


class CPTable:
    """CP⁺ tabulated for one level α: ``n`` on a geometric grid, ``F`` on a uniform one.

    Lookups round ``n`` down and ``F`` up to the grid, so a looked-up bound is at
    least the exact one.  Rows (one per ``n``) are computed when first needed and
    kept, so a table serves every stage and every solve at that level.

    Parameters
    ----------
    alpha : float
    ratio : float
        Ratio between consecutive ``n`` of the grid (n rounded down by at most that).
    cells : int
        ``F`` grid of ``cells + 1`` points on [0, 1] (``F`` rounded up by at most 1/cells).
    """

    def __init__(self, alpha: float, ratio: float = 1.03, cells: int = 2048):
        self.alpha = float(alpha)
        self.ratio = float(ratio)
        self.cells = int(cells)
        self._rows: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()
        self._grid = np.linspace(0.0, 1.0, self.cells + 1)

    def n_index(self, n: np.ndarray) -> np.ndarray:
        """Grid index of ``n`` rounded down (``n >= 1``; smaller n count as 1)."""
        n = np.maximum(np.asarray(n, dtype=float), 1.0)
        return np.floor(np.log(n) / math.log(self.ratio) + 1e-9).astype(np.int64)

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """The table's rows for the grid indices ``idx`` (unique, computed as needed)."""
        need = [int(i) for i in np.unique(idx) if int(i) not in self._rows]
        if need:
            n = self.ratio ** np.asarray(need, dtype=float)
            block = cp_upper(n[:, None], self._grid[None, :], self.alpha)
            block = np.maximum.accumulate(block, axis=1)
            with self._lock:
                for i, row in zip(need, block, strict=True):
                    self._rows[i] = row
        return np.stack([self._rows[int(i)] for i in np.unique(idx)]) if len(idx) else None

    def prepare(self, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What :meth:`lookup` needs of ``n`` (...,), to reuse for many ``F`` at the same n.

        Returns the stacked rows of the distinct grid indices of ``n`` (flat) and, per
        entry of ``n``, the offset of its row in them.
        """
        idx = self.n_index(n)
        uniq, inv = np.unique(idx, return_inverse=True)
        rows = self.rows(uniq)
        table = np.zeros(0) if rows is None else rows.ravel()
        return table, inv.reshape(idx.shape) * (self.cells + 1)

    def lookup(self, n: np.ndarray, F: np.ndarray) -> np.ndarray:
        """CP⁺ at (n (...,), F (..., L)), conservatively from the table."""
        table, offsets = self.prepare(n)
        return self.lookup_prepared(table, offsets, np.clip(F, 0.0, 1.0))

    def lookup_prepared(self, table: np.ndarray, offsets: np.ndarray, F: np.ndarray) -> np.ndarray:
        """:meth:`lookup` from :meth:`prepare`'s ``(table, offsets)`` (...,) and ``F`` (..., L)
        already in [0, 1] (e.g. from :func:`monotone_cdf`)."""
        # flat index into the (rows, cells + 1) table: one take, no 2-D fancy indexing;
        # F in [0, 1] gives ceil(F cells - 1e-9) in [0, cells]
        col = F * self.cells
        col -= 1e-9
        np.ceil(col, out=col)
        flat = col.astype(np.int64)
        flat += offsets[..., None]
        return np.take(table, flat)


_TABLES: dict[tuple[float, float, int], CPTable] = {}


def cp_table(alpha: float, ratio: float = 1.03, cells: int = 2048) -> CPTable:
    """The shared :class:`CPTable` of a level (kept for the process)."""
    key = (float(alpha), float(ratio), int(cells))
    if key not in _TABLES:
        _TABLES[key] = CPTable(*key)
    return _TABLES[key]
