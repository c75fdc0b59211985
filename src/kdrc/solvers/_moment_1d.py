"""The exact scalar (d = 1) moment LPs of all queries, certified (``batch="simplex"``).

:func:`_lp_1d` orders the queries by their nominal means, warm-starts each
from its nearest solved neighbour (or a :class:`MomentWarmStart`), runs the
column generation of :mod:`kdrc.solvers._moment_simplex`, certifies every
value by a feasible distribution and a dual bound, and re-solves by HiGHS the
queries it does not certify.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from kdrc.core.errors import InputError, NumericalError
from kdrc.solvers._moment_highs import _rows
from kdrc.solvers._moment_simplex import (
    _POOL_FAR,
    _POOL_NEAR,
    _cg_1d,
    _default_pool,
    _factor,
    _Line,
    _restoration_1d,
    _start_basis,
    _widen,
)

_STRIDES = (32, 4)  # neighbour warm start: every 32nd query (by m̂), every 4th, the rest


@dataclass
class MomentWarmStart:
    """Optimal bases of a previous scalar (d = 1) solve, to start the next one from.

    Pass the same object to successive :func:`moment_worst_case` calls whose
    support and means are the same (a dynamic programme's stages: only the
    values change); the previous optimal bases are primal feasible, so the
    next solve starts from them.  It is ignored when the support or the means
    differ, and only changes the speed, never the certified result.
    """

    z: np.ndarray | None = None
    means: np.ndarray | None = None
    bq: np.ndarray | None = None
    S: np.ndarray | None = None
    basis: np.ndarray | None = None

    def _usable(self, z, mh, bq, S) -> bool:
        return (
            self.basis is not None
            and self.z is not None
            and self.z.shape == z.shape
            and self.means.shape == mh.shape
            and np.array_equal(self.z, z)
            and np.array_equal(self.means, mh)
            and np.array_equal(self.bq, bq)
            and np.array_equal(self.S, S)
        )


def _certify(line, mh, S, bq, sig, basis, xB, bound, tol):
    """Values of the basic distributions and whether each is certified.

    Certified: the distribution is feasible (to 1e-9 relative) and its value
    is within ``tol`` (relative to the range of v) of the dual bound.
    """
    zs, vss, m = line.z, line.v, line.m
    pt = basis < m
    mu = np.where(pt, np.maximum(xB, 0.0), 0.0)
    val = (mu * np.where(pt, vss[np.minimum(basis, m - 1)], 0.0)).sum(axis=1)
    d = np.where(pt, zs[np.minimum(basis, m - 1)] - mh[:, None], 0.0)
    ftol = 1e-9
    good = (
        (np.abs(mu.sum(axis=1) - 1.0) <= ftol)
        & (np.abs((mu * d).sum(axis=1)) <= bq * (1 + ftol) + ftol * sig)
        & ((mu * d * d).sum(axis=1) <= S * (1 + ftol))
        & (val - bound <= max(tol * line.scale, 1e-15 * float(np.abs(vss).max())))
    )
    return val, good


def _levels(mh: np.ndarray, strides) -> list[np.ndarray]:
    """Queries in rounds: every ``strides[0]``-th by ``m̂``, then finer, then the rest."""
    order = np.argsort(mh, kind="stable")
    taken = np.zeros(mh.size, dtype=bool)
    out = []
    for s in (*strides, 1):
        sel = order[::s]
        sel = sel[~taken[sel]]
        if sel.size:
            out.append(np.sort(sel))
            taken[sel] = True
    return out


def _neighbour_bases(mh, done, sel, basis):
    """Bases of the nearest solved queries below and above (by ``m̂``) of each in ``sel``.

    Returns candidate bases (n, 2, 4), nearest first.
    """
    m_done = np.nonzero(done)[0]
    o = m_done[np.argsort(mh[m_done], kind="stable")]
    ms = mh[o]
    x = mh[sel]
    k = np.searchsorted(ms, x)
    lo = o[np.clip(k - 1, 0, o.size - 1)]
    hi = o[np.clip(k, 0, o.size - 1)]
    near_lo = np.abs(mh[lo] - x) <= np.abs(mh[hi] - x)
    first = np.where(near_lo, lo, hi)
    second = np.where(near_lo, hi, lo)
    return np.stack([basis[first], basis[second]], axis=1)


def _first_feasible(zs, mh, S, bq, cand, fallback):
    """The first candidate basis that is primal feasible for each query, else ``fallback``."""
    m = zs.size
    out = fallback.copy()
    found = np.zeros(mh.size, dtype=bool)
    rhs_scale = np.maximum(1.0, np.abs(np.stack([np.ones_like(S), bq, bq, S], axis=1)))
    for k in range(cand.shape[1]):
        B = cand[:, k]
        try_ = ~found
        if not try_.any():
            break
        Bk = B[try_]
        srt = np.sort(Bk, axis=1)
        _, xB, ok = _factor(Bk, zs, mh[try_], S[try_], bq[try_])
        ok &= ~(srt[:, 1:] == srt[:, :-1]).any(axis=1)  # no repeated column
        ok &= (xB >= -1e-12 * rhs_scale[try_]).all(axis=1) & (Bk < m).any(axis=1)
        ii = np.nonzero(try_)[0][ok]
        out[ii] = Bk[ok]
        found[ii] = True
    return out


def _lp_1d(vs, z, mh, var, b, c, on_infeasible, tol, warm, strides=None):
    """Exact scalar LPs of all queries.

    Every value is certified: it is the value of a feasible distribution (an
    upper bound of the infimum), and a dual point gives the bound
    ``D(α, κ) >= value − tol · range(v)`` (a lower bound); queries the
    vectorised simplex does not certify are re-solved by HiGHS.

    Returns values, atoms (q, 4) into ``z`` (−1: none), their weights, the
    dense weights of HiGHS re-solves {query: (m,) weights}, relax, dual bounds.
    """
    q = mh.size
    order = np.argsort(z, kind="stable")
    zs, vss = z[order], vs[order]
    m = zs.size
    sig = np.sqrt(var)
    t = _restoration_1d(zs, mh, sig, b, c)
    infeasible = t > 0
    if on_infeasible == "raise" and infeasible.any():
        i = int(np.nonzero(infeasible)[0][0])
        raise InputError(
            f"query {i}: no distribution on the support satisfies the moment "
            f"constraints (b={b!r}, c={c!r}, mean={[float(mh[i])]})"
        )
    restore = infeasible if on_infeasible == "restore" else np.zeros(q, dtype=bool)
    relax = np.where(restore, t * (1.0 + 1e-9) + 1e-12, 0.0)
    bq = b + relax * sig
    S = (c + relax) * var
    idx = np.nonzero(~infeasible | restore)[0]
    # solve in the units z' = (z − z0) / L (the LP's optimum does not change)
    z0 = float(zs[0])
    L = max(float(zs[-1] - zs[0]), float(sig.max(initial=0.0)), 1e-300)
    line = _Line((zs - z0) / L, vss)
    mi, Si, bi, si = (mh[idx] - z0) / L, S[idx] / L**2, bq[idx] / L, sig[idx] / L
    n = idx.size
    basis_i = _start_basis(line.z, mi, bi)
    xB = np.zeros((n, 4))
    bound_i = np.full(n, -np.inf)
    status = np.zeros(n, dtype=np.int8)
    use_warm = warm is not None and warm._usable(z, mh, bq, S)
    if line.scale == 0.0:  # constant values: every feasible distribution is optimal
        _, xB, ok = _factor(basis_i, line.z, mi, Si, bi)
        bound_i[:] = vss[0]
        status[ok] = 1
    else:
        start = basis_i.copy()
        if use_warm:
            basis_i = warm.basis[idx].copy()
        pool_i = _default_pool(line.z, mi, _POOL_NEAR, _POOL_FAR)
        if use_warm:
            pool_i = np.concatenate([pool_i, np.where(basis_i < m, basis_i, pool_i[:, :1])], 1)
            levels = [np.arange(n)]
        else:
            levels = _levels(mi, _STRIDES if strides is None else strides)
        tol_rc = 0.25 * tol * line.scale
        carry = np.zeros(0, dtype=np.int64)
        carry_pool = pool_i[:0]
        width = pool_i.shape[1]
        for lev, sel in enumerate(levels):
            last = lev == len(levels) - 1
            new_pool = pool_i[sel]
            if lev > 0 and (status == 1).any():  # start from the nearest solved neighbours' bases
                cand = _neighbour_bases(mi, status == 1, sel, basis_i)
                basis_i[sel] = _first_feasible(
                    line.z, mi[sel], Si[sel], bi[sel], cand, basis_i[sel]
                )
                extra = cand.reshape(sel.size, -1)
                new_pool = np.concatenate(
                    [new_pool, np.where(extra < m, extra, new_pool[:, :1])], axis=1
                )
            # carried queries keep the first and the latest columns of their pools
            w = new_pool.shape[1]
            cp = carry_pool[:, :width]
            if w > width:
                cp = np.concatenate([cp, carry_pool[:, width:][:, -(w - width) :]], axis=1)
            batch = np.concatenate([sel, carry])
            pool_b = np.concatenate([_widen(new_pool, cp.shape[1]), _widen(cp, w)], axis=0)
            res = _cg_1d(
                line,
                mi[batch],
                Si[batch],
                bi[batch],
                basis_i[batch],
                pool_b,
                tol_rc,
                stop_open=0 if last else max(16, batch.size // 32),
            )
            basis_i[batch], xB[batch], bound_i[batch], pool_b, status[batch] = res
            more = status[batch] == 0
            carry, carry_pool = batch[more], pool_b[more]
        val, good = _certify(line, mi, Si, bi, si, basis_i, xB, bound_i, tol)
        again = np.nonzero(~(good & (status == 1)) & (start != basis_i).any(axis=1))[0]
        if again.size:  # once more from the least-second-moment basis
            res = _cg_1d(line, mi[again], Si[again], bi[again], start[again], pool_i[again], tol_rc)
            basis_i[again], xB[again], bound_i[again], _, status[again] = res
    val, good = _certify(line, mi, Si, bi, si, basis_i, xB, bound_i, tol)
    good &= status == 1
    if warm is not None:
        full = _start_basis(zs, mh, bq)
        full[idx] = basis_i
        warm.z, warm.means, warm.bq, warm.S, warm.basis = z.copy(), mh.copy(), bq.copy(), S, full
    pt = basis_i < m
    atoms = np.full((q, 4), -1, dtype=np.int64)
    wts = np.zeros((q, 4))
    values = np.full(q, np.nan)
    bound = np.full(q, np.nan)
    atoms[idx] = np.where(pt, order[np.minimum(basis_i, m - 1)], -1)
    wts[idx] = np.where(pt, np.maximum(xB, 0.0), 0.0)
    values[idx] = val
    bound[idx] = bound_i
    dense: dict[int, np.ndarray] = {}
    for i in idx[~good]:  # not certified by the vectorised simplex: HiGHS on the whole support
        A, h = _rows(zs[:, None], mh[i : i + 1], var[i] * np.ones((1, 1)), bq[i : i + 1], 1.0, None)
        h[-1] = S[i]
        res = linprog(
            vss, A_ub=A, b_ub=h, A_eq=np.ones((1, m)), b_eq=[1.0], bounds=(0, None), method="highs"
        )
        if res.status != 0:
            raise NumericalError(f"query {i}: moment LP failed: {res.message}")
        x = np.zeros(m)
        x[order] = res.x
        dense[int(i)] = x
        atoms[i], wts[i] = -1, 0.0
        values[i] = float(res.x @ vss)
        y = res.ineqlin.marginals  # rows: mean upper, mean lower, second moment
        d = zs - mh[i]
        alpha, kap = y[1] - y[0], max(-y[2], 0.0)
        bound[i] = np.min(vss + d * (alpha + kap * d)) - bq[i] * abs(alpha) - kap * S[i]
    return values, atoms, wts, dense, relax, bound
