"""The vectorised revised simplex of the exact scalar (d = 1) moment LP.

The building blocks of :func:`kdrc.solvers._moment_1d._lp_1d`: the sorted
support and its pricing blocks (:class:`_Line`), the closed-form restoration,
a feasible start basis, the basis factors and duals, the pool simplex run on
all queries in lockstep, the bounded pricing over the whole support (with the
dual bound of each query) and the column generation that alternates the two.
"""

from __future__ import annotations

import numpy as np

# Rows of every query's LP (shifted support d_j = z_j − m̂, sorted z):
#   row 0  Σ μ_j          = 1
#   row 1  Σ μ_j d_j  + s_1 = b     (mean, upper)
#   row 2 −Σ μ_j d_j  + s_2 = b     (mean, lower)
#   row 3  Σ μ_j d_j² + s_3 = S     (second moment, S = c σ̂²)
# A basis is four column codes: 0..m−1 support points (sorted order), m + k the
# slack of row k + 1.  Dual of row 0..3: y; with α = −(y_1 − y_2), κ = −y_3 >= 0
# every (α, κ) gives the lower bound D(α, κ) = min_j [v_j + α d_j + κ d_j²] − b|α| − κS.

_BLOCK = 64  # support points per pricing block
_POOL_NEAR = 24  # first columns: points around m̂ ...
_POOL_FAR = 24  # ... and geometrically spaced ones on either side
_K_ADD = 8  # columns added per query and pricing round (at most one per block)


class _Line:
    """The sorted scalar support, its costs and the blocks of the bounded pricing."""

    def __init__(self, zs: np.ndarray, vs: np.ndarray, size: int = _BLOCK) -> None:
        m = zs.size
        nb = -(-m // size)
        idx = np.minimum(np.arange(nb * size), m - 1).reshape(nb, size)
        self.m = m
        self.z = zs
        self.v = vs
        self.size = size
        self.bidx = idx
        self.bz = zs[idx]
        self.bv = vs[idx]
        self.bzlo = self.bz[:, 0]
        self.bzhi = self.bz[:, -1]
        self.bvmin = self.bv.min(axis=1)
        rng = float(vs.max() - vs.min())
        self.scale = max(rng, 1e-9 * float(np.abs(vs).max())) if rng > 0 else 0.0


def _neighbours(zs: np.ndarray, mh: np.ndarray):
    """Indices of the support points just left and right of each ``m̂``, and their
    distances (``inf`` where there is no point on that side)."""
    m = zs.size
    p = np.searchsorted(zs, mh)
    left = np.clip(p - 1, 0, m - 1)
    right = np.clip(p, 0, m - 1)
    dl = np.where(p > 0, mh - zs[left], np.inf)
    dr = np.where(p < m, zs[right] - mh, np.inf)
    return left, right, dl, dr


def _restoration_1d(zs: np.ndarray, mh: np.ndarray, sig: np.ndarray, b: float, c: float):
    """The smallest ``t >= 0`` with the set non-empty after ``b += t σ``, ``c += t`` (exact).

    With ``w`` the distance from ``m̂`` to the nearest support point and ``u``
    the distance to the nearest point on the other side, the least second
    moment about ``m̂`` of a distribution with ``|mean − m̂| <= b'`` is ``w²``
    once ``b' >= w`` and ``u w + b' (w − u)`` (the chord between the two
    points) below; the set is non-empty iff that is ``<= (c + t) σ²``.
    """
    _, _, dl, dr = _neighbours(zs, mh)
    w = np.minimum(dl, dr)
    u = np.maximum(dl, dr)
    s2 = sig * sig
    t_w = (w - b) / sig  # b' reaches the nearest point
    t2 = np.maximum(t_w, w * w / s2 - c)
    with np.errstate(invalid="ignore", over="ignore"):
        t1 = (u * w + b * (w - u) - c * s2) / (sig * (sig + u - w))
    in1 = np.isfinite(u) & (t_w > 0) & (w * w <= (c + t_w) * s2)
    return np.where(in1, np.maximum(t1, 0.0), np.maximum(t2, 0.0))


def _start_basis(zs: np.ndarray, mh: np.ndarray, bq: np.ndarray) -> np.ndarray:
    """A feasible basis: the distribution of least second moment about ``m̂``.

    The nearest point if it lies within ``b`` of ``m̂``; otherwise the two
    points around ``m̂ ± b`` (towards the nearest one) with mean exactly there.
    """
    m = zs.size
    left, right, dl, dr = _neighbours(zs, mh)
    use_r = dr <= dl
    one = np.minimum(dl, dr) <= bq
    basis = np.empty((mh.size, 4), dtype=np.int64)
    basis[:, 0] = np.where(one, np.where(use_r, right, left), left)
    basis[:, 1] = np.where(one, m, right)
    basis[:, 2] = np.where(one | use_r, m + 1, m)
    basis[:, 3] = m + 2
    return basis


def _columns(codes: np.ndarray, zs: np.ndarray, mh: np.ndarray) -> np.ndarray:
    """The LP columns (n, k, 4) of the column codes (n, k)."""
    m = zs.size
    pt = codes < m
    d = np.where(pt, zs[np.minimum(codes, m - 1)] - mh[:, None], 0.0)
    cols = np.stack([pt.astype(float), d, -d, d * d], axis=2)
    nn, kk = np.nonzero(~pt)
    cols[nn, kk, codes[nn, kk] - m + 1] = 1.0
    return cols


def _factor(basis, zs, mh, S, bq):
    """``B⁻¹`` (n, 4, 4) and the basic solution (n, 4); ``ok`` False where ``B`` is singular."""
    B = _columns(basis, zs, mh).transpose(0, 2, 1)
    rhs = np.stack([np.ones_like(mh), bq, bq, S], axis=1)
    ok = np.ones(mh.size, dtype=bool)
    try:
        Binv = np.linalg.inv(B)
    except np.linalg.LinAlgError:  # exactly singular bases (repeated columns): flagged
        ok = np.linalg.det(B) != 0
        B[~ok] = np.eye(4)
        try:
            Binv = np.linalg.inv(B)
        except np.linalg.LinAlgError:
            Binv = np.empty_like(B)
            for i in range(B.shape[0]):
                try:
                    Binv[i] = np.linalg.inv(B[i])
                except np.linalg.LinAlgError:
                    Binv[i] = np.eye(4)
                    ok[i] = False
    ok &= np.isfinite(Binv).all(axis=(1, 2))
    return Binv, np.einsum("nij,nj->ni", Binv, rhs), ok


def _duals(vs, basis, Binv):
    m = vs.size
    cB = np.where(basis < m, vs[np.minimum(basis, m - 1)], 0.0)
    return np.einsum("ni,nij->nj", cB, Binv)


def _pool_simplex(line, mh, S, bq, basis, Binv, xB, pool, tol_rc, pivots, max_pivots):
    """Primal simplex over the pool's points and the slacks, all queries in lockstep.

    Dantzig's rule, switching to Bland's (no cycling) after 40 pivots of a call.
    The working arrays are compacted when a third of the queries has finished.
    Returns basis, B⁻¹, x_B (refactored), ok (no breakdown), pivots.
    """
    zs, vs, m = line.z, line.v, line.m
    n = mh.size
    basis, Binv, xB, pivots = basis.copy(), Binv.copy(), xB.copy(), pivots.copy()
    ok = np.ones(n, dtype=bool)
    K = pool.shape[1]
    slack_codes = m + np.arange(3)
    big = np.iinfo(np.int64).max
    # working set (rows wi of the call's arrays)
    wi = np.arange(n)
    P, dP, vP = pool, zs[pool] - mh[:, None], vs[pool]
    since = np.zeros(n, dtype=np.int64)
    live = np.ones(n, dtype=bool)
    while True:
        if live.sum() < 0.67 * wi.size:
            keep = np.nonzero(live)[0]
            wi, P, dP, vP, since = wi[keep], P[keep], dP[keep], vP[keep], since[keep]
            live = np.ones(wi.size, dtype=bool)
        if not live.any():
            break
        b_w = basis[wi]
        y = _duals(vs, b_w, Binv[wi])
        rc = vP - (y[:, :1] + (y[:, 1:2] - y[:, 2:3]) * dP + y[:, 3:4] * dP * dP)
        rcS = np.where(
            (b_w[:, :, None] == slack_codes[None, None, :]).any(axis=1), np.inf, -y[:, 1:4]
        )
        rc = np.concatenate([rc, rcS], axis=1)
        rc[~live] = np.inf
        nw = wi.size
        rw = np.arange(nw)
        e = np.argmin(rc, axis=1)
        codes_e = np.where(e < K, P[rw, np.minimum(e, K - 1)], m + (e - K))
        inb = (codes_e[:, None] == b_w).any(axis=1) & np.isfinite(rc[rw, e])
        while inb.any():  # a basic column (reduced cost ≈ 0 up to rounding): the next best
            ib = np.nonzero(inb)[0]
            rc[ib, e[ib]] = np.inf
            e[ib] = np.argmin(rc[ib], axis=1)
            codes_e[ib] = np.where(e[ib] < K, P[ib, np.minimum(e[ib], K - 1)], m + (e[ib] - K))
            inb[ib] = (codes_e[ib, None] == b_w[ib]).any(axis=1) & np.isfinite(rc[ib, e[ib]])
        improving = rc[rw, e] < -tol_rc
        bland = since >= 40
        if (bland & improving).any():
            allc = np.concatenate([P, np.broadcast_to(slack_codes, (nw, 3))], axis=1)
            isb = (allc[:, :, None] == b_w[:, None, :]).any(axis=2)
            eb = np.argmin(np.where((rc < -tol_rc) & ~isb, allc, big), axis=1)
            e = np.where(bland, eb, e)
            codes_e = np.where(e < K, P[rw, np.minimum(e, K - 1)], m + (e - K))
        live &= improving
        a = np.nonzero(live)[0]
        if not a.size:
            continue
        g = wi[a]
        ea, ca, bl = e[a], codes_e[a], bland[a]
        is_pt = ea < K
        de = np.where(is_pt, dP[a, np.minimum(ea, K - 1)], 0.0)
        aq = np.stack([is_pt.astype(float), de, -de, de * de], axis=1)
        sl = np.nonzero(~is_pt)[0]
        aq[sl, ea[sl] - K + 1] = 1.0
        Bi = Binv[g]
        wv = np.einsum("nij,nj->ni", Bi, aq)
        x = np.maximum(xB[g], 0.0)
        pos = wv > 1e-11
        ratio = np.where(pos, x / np.where(pos, wv, 1.0), np.inf)
        rmin = ratio.min(axis=1)
        fine = np.isfinite(rmin)
        tie = ratio <= rmin[:, None] * (1.0 + 1e-12) + 1e-300
        r = np.argmax(np.where(tie, wv, -np.inf), axis=1)
        if bl.any():
            r = np.where(bl, np.argmin(np.where(tie, basis[g], big), axis=1), r)
        ok[g[~fine]] = False
        live[a[~fine]] = False
        a, g, r, wv, x, Bi, ca, rmin = (
            a[fine],
            g[fine],
            r[fine],
            wv[fine],
            x[fine],
            Bi[fine],
            ca[fine],
            rmin[fine],
        )
        ar = np.arange(a.size)
        xn = x - rmin[:, None] * wv
        xn[ar, r] = rmin
        rowr = Bi[ar, r, :] / wv[ar, r][:, None]
        Bn = Bi - wv[:, :, None] * rowr[:, None, :]
        Bn[ar, r, :] = rowr
        basis[g, r] = ca
        Binv[g] = Bn
        xB[g] = xn
        pivots[g] += 1
        since[a] += 1
        ref = since[a] % 16 == 0
        if ref.any():
            gr = g[ref]
            Binv[gr], xB[gr], okr = _factor(basis[gr], zs, mh[gr], S[gr], bq[gr])
            ok[gr[~okr]] = False
        bad = ~ok[g] | (pivots[g] > max_pivots)
        ok[g[bad]] = False
        live[a[bad]] = False
    Binv, xB, okr = _factor(basis, zs, mh, S, bq)
    return basis, Binv, xB, ok & okr, pivots


def _price(line, mh, S, bq, y, tol_rc, k_add, max_elems=1 << 21):
    """Price every support point by the duals ``y``; the dual bound of each query.

    A block of support points is skipped when a lower bound of
    ``h_j = v_j + α d_j + κ d_j²`` over it (its least value plus the least of
    the quadratic over its z-range) is not below ``y_0 − tol``; its bound
    still enters the dual bound.  Returns new columns (n, k_add), the dual
    bounds ``D(α, κ)`` (n,), and whether any reduced cost is below ``−tol``.
    """
    n = mh.size
    y0 = y[:, 0]
    A = y[:, 1] - y[:, 2]  # α = −A
    kap = np.maximum(-y[:, 3], 0.0)
    dl = line.bzlo[None, :] - mh[:, None]
    dh = line.bzhi[None, :] - mh[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        d0 = np.where(kap > 0, A / (2.0 * kap), 0.0)
    quad = kap[:, None] > 0

    def g(d):
        return d * (kap[:, None] * d - A[:, None])

    gl, gh = g(dl), g(dh)
    gm = np.minimum(gl, gh)
    gm = np.where(quad, np.minimum(gm, g(np.clip(d0[:, None], dl, dh))), gm)
    lb = line.bvmin[None, :] + gm
    lb -= 1e-12 * (np.abs(gl) + np.abs(gh) + line.scale)  # rounding slack
    flag = lb < (y0 - tol_rc)[:, None]
    skipped = np.where(flag, np.inf, lb).min(axis=1, initial=np.inf)
    qi, bk = np.nonzero(flag)
    npair = qi.size
    pmin = np.empty(npair)  # least h over each flagged block ...
    parg = np.empty(npair, dtype=np.int64)  # ... and where
    step = max(1, max_elems // line.size)
    for s in range(0, npair, step):
        q_, k_ = qi[s : s + step], bk[s : s + step]
        D = line.bz[k_] - mh[q_, None]
        H = line.bv[k_] - D * (A[q_, None] - kap[q_, None] * D)
        a = np.argmin(H, axis=1)
        pmin[s : s + step] = H[np.arange(a.size), a]
        parg[s : s + step] = line.bidx[k_, a]
    hmin = np.full(n, np.inf)
    np.minimum.at(hmin, qi, pmin)
    # new columns: the most negative reduced costs, one per block, k_add per query
    rc = pmin - y0[qi]
    neg = rc < -tol_rc
    qn, rn, cn = qi[neg], rc[neg], parg[neg]
    o = np.lexsort((rn, qn))
    qn, cn = qn[o], cn[o]
    rank = np.arange(qn.size) - np.searchsorted(qn, qn, side="left")
    sel = rank < k_add
    improving = np.zeros(n, dtype=bool)
    improving[qn] = True
    cols = np.full((n, k_add), -1, dtype=np.int64)
    cols[qn[sel], rank[sel]] = cn[sel]
    cols = np.where(cols < 0, cols[:, :1], cols)
    bound = np.minimum(np.minimum(hmin, skipped), y0) - bq * np.abs(A) - kap * S
    return cols, bound, improving


def _default_pool(zs, mh, k0: int = 24, n_far: int = 24) -> np.ndarray:
    """Pool of first columns: ``k0`` points around ``m̂`` and geometrically spaced ones."""
    m = zs.size
    p = np.searchsorted(zs, mh)
    offs = np.arange(-(k0 // 2), k0 - k0 // 2)
    g = np.unique(np.round(np.geomspace(k0 // 2 + 1, max(m, k0 // 2 + 2), n_far)).astype(np.int64))
    offs = np.concatenate([offs, g, -g])
    return np.clip(p[:, None] + offs[None, :], 0, m - 1)


def _cg_1d(
    line,
    mh,
    S,
    bq,
    basis,
    pool,
    tol_rc,
    *,
    stop_open=0,
    k_add=_K_ADD,
    max_rounds=60,
    max_pivots=600,
):
    """Column generation from feasible bases: pool simplex, then bounded pricing.

    Stops early once at most ``stop_open`` queries are still open (they carry
    on with the next batch).  Returns basis, x_B, dual bounds, the (grown)
    pools, and a status per query: 1 optimal, 0 still open, −1 breakdown.
    """
    zs = line.z
    n = mh.size
    Binv, xB, ok = _factor(basis, zs, mh, S, bq)
    rhs = np.stack([np.ones_like(S), bq, bq, S], axis=1)
    ok &= (xB >= -1e-9 * np.maximum(1.0, np.abs(rhs))).all(axis=1)
    status = np.where(ok, 0, -1).astype(np.int8)
    bound = np.full(n, -np.inf)
    pivots = np.zeros(n, dtype=np.int64)
    open_ = np.nonzero(ok)[0]
    for _ in range(max_rounds):
        if open_.size <= stop_open:
            break
        res = _pool_simplex(
            line,
            mh[open_],
            S[open_],
            bq[open_],
            basis[open_],
            Binv[open_],
            xB[open_],
            pool[open_],
            tol_rc,
            pivots[open_],
            max_pivots,
        )
        basis[open_], Binv[open_], xB[open_], good, pivots[open_] = res
        status[open_[~good]] = -1
        open_ = open_[good]
        if not open_.size:
            break
        y = _duals(line.v, basis[open_], Binv[open_])
        cols, bd, improving = _price(line, mh[open_], S[open_], bq[open_], y, tol_rc, k_add)
        fin = open_[~improving]
        bound[fin] = bd[~improving]
        status[fin] = 1
        keep = open_[improving]
        if keep.size:
            grow = np.concatenate([pool[keep], cols[improving]], axis=1)
            pool = _widen(pool, grow.shape[1])
            pool[keep] = grow
        open_ = keep
    if stop_open == 0:
        status[open_] = -1
    return basis, xB, bound, pool, status


def _widen(pool: np.ndarray, width: int) -> np.ndarray:
    """``pool`` padded to ``width`` columns with copies of its first column."""
    if pool.shape[1] >= width:
        return pool
    return np.concatenate([pool, np.repeat(pool[:, :1], width - pool.shape[1], axis=1)], axis=1)
