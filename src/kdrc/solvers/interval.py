"""Interval transition probabilities: Clopper–Pearson intervals and O-maximisation.

An interval MDP gives, for every (cell, action), lower and upper bounds ``l ≤ p ≤ u`` on
the probability of each successor cell; the set of laws is the polytope
``P = {p : l ≤ p ≤ u, Σ p = 1}`` (nonempty when ``Σ l ≤ 1 ≤ Σ u``).  The pessimistic
expectation of a value vector ``v`` over it,

    min_{p ∈ P} Σ_j p_j v_j,

is *O-maximisation* (Givan, Leach & Dean 2000; the kernel of IntervalMDP.jl): sort the
successors by value, ascending; give every successor its ``l_j``; hand the remaining
mass ``1 − Σ l`` to the lowest-valued successors first, each up to its ``u_j``.  It is
exact (an LP over P whose optimum is this greedy vertex) and costs one sort per value
vector, shared by every row that uses it.  For a cost (``sense = "sup"``) the order is
descending.  The tests check it against a linear programme (HiGHS).

Everything here is a pure function over arrays, vectorised over rows.
"""

from __future__ import annotations

import numpy as np

from kdrc.core.errors import InputError
from kdrc.solvers.band import cp_upper

__all__ = ["cp_interval", "omax", "omax_distribution"]


def cp_interval(n, frac, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided Clopper–Pearson interval ``[l, u]`` for ``n · frac`` successes in ``n``.

    Each side misses with probability at most ``α / 2``:
    ``l`` is the ``α/2`` quantile of Beta(s, n − s + 1) (0 at ``s = 0``) and ``u`` the
    ``1 − α/2`` quantile of Beta(s + 1, n − s) (1 at ``s = n``), with ``s = n · frac``
    and real ``n`` allowed (a Kish effective size).  ``n <= 0`` gives ``[0, 1]``.

    Parameters
    ----------
    n : array_like
        Trials, broadcast against ``frac``.
    frac : array_like
        Observed proportion(s) in [0, 1].
    alpha : float
        Two-sided miss probability in (0, 1).

    Returns
    -------
    lower, upper : arrays of the broadcast shape, ``lower <= frac <= upper``
    """
    n = np.asarray(n, dtype=float)
    f = np.clip(np.asarray(frac, dtype=float), 0.0, 1.0)
    n, f = np.broadcast_arrays(n, f)
    empty = n <= 0
    nn = np.where(empty, 1.0, n)
    upper = cp_upper(nn, f, alpha / 2.0)
    lower = 1.0 - cp_upper(nn, 1.0 - f, alpha / 2.0)
    lower = np.where(empty, 0.0, np.clip(lower, 0.0, f))
    upper = np.where(empty, 1.0, np.clip(upper, f, 1.0))
    return lower, upper


def _check(lower: np.ndarray, upper: np.ndarray, tol: float) -> None:
    if lower.shape != upper.shape:
        raise InputError(f"interval bounds of shapes {lower.shape} and {upper.shape}")
    if np.any(lower > upper + tol):
        raise InputError("interval bounds with lower > upper")
    s_lo, s_hi = lower.sum(axis=-1), upper.sum(axis=-1)
    if np.any(s_lo > 1.0 + tol) or np.any(s_hi < 1.0 - tol):
        raise InputError(
            "empty interval set: need Σ lower <= 1 <= Σ upper in every row, got Σ lower up "
            f"to {s_lo.max():.6g} and Σ upper down to {s_hi.min():.6g}"
        )


def omax_distribution(lower, upper, values, sense: str = "inf", *, tol: float = 1e-9) -> np.ndarray:
    """The worst-case law of O-maximisation in every row: (..., n).

    Parameters
    ----------
    lower, upper : (..., n) arrays
        Interval bounds per row (``Σ lower ≤ 1 ≤ Σ upper``, checked to ``tol``).
    values : (n,) or (..., n) array
        The value of each successor (one vector for all rows, or one per row).
    sense : {"inf", "sup"}
        ``"inf"``: the law minimising the expectation; ``"sup"``: maximising it.

    Returns
    -------
    (..., n) array
        ``p`` with ``lower ≤ p ≤ upper`` and ``Σ p = 1`` that attains the extreme
        expectation (ties in ``values`` broken by index).
    """
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    _check(lo, hi, tol)
    v = np.asarray(values, dtype=float)
    if sense not in ("inf", "sup"):
        raise InputError(f"sense must be 'inf' or 'sup', got {sense!r}")
    key = v if sense == "inf" else -v
    order = np.argsort(key, axis=-1, kind="stable")
    if order.ndim == 1:
        order = np.broadcast_to(order, lo.shape)
    gap = np.take_along_axis(np.maximum(hi - lo, 0.0), order, axis=-1)
    budget = 1.0 - lo.sum(axis=-1, keepdims=True)
    before = np.cumsum(gap, axis=-1) - gap  # mass handed to the successors before
    add = np.clip(budget - before, 0.0, gap)
    p = lo.copy()
    np.put_along_axis(p, order, np.take_along_axis(p, order, axis=-1) + add, axis=-1)
    return p


def omax(lower, upper, values, sense: str = "inf", *, tol: float = 1e-9) -> np.ndarray:
    """The extreme expectation ``min`` (or ``max``) over ``{l ≤ p ≤ u, Σp = 1}``: (...,).

    See :func:`omax_distribution` for the parameters; this is ``Σ_j p_j v_j`` of its law.
    """
    p = omax_distribution(lower, upper, values, sense, tol=tol)
    v = np.asarray(values, dtype=float)
    return np.einsum("...n,...n->...", p, np.broadcast_to(v, p.shape))
