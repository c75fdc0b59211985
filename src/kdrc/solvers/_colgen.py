"""Column generation over a finite support: cells, pools and the restricted ball problem.

The helpers of :class:`~kdrc.solvers.mmd_support.SupportProblem` (and
:class:`~kdrc.solvers.support_path.SupportPath`): the partition of the support
into cells (at most one new column per cell and round), the pools of columns
of the restricted problems, and the restricted problem itself, reduced to the
cone programme of :func:`~kdrc.solvers._ipm._socp_ipm` with an exactly
feasible primal point.
"""

from __future__ import annotations

import numpy as np

from kdrc.solvers._ipm import _socp_ipm


def _cells(F: np.ndarray, n_cells: int) -> np.ndarray:
    """Partition of the support into cells (nearest of ``n_cells`` spread-out points).

    Returns a (n_cells', L) table of point indices padded with ``m``.
    """
    m = F.shape[0]
    n_cells = max(1, min(n_cells, m))
    # greedy farthest-point selection in the RKHS (pivoted Cholesky on F Fᵀ)
    norms2 = np.einsum("ij,ij->i", F, F)
    d = norms2.copy()
    Q = np.zeros((m, n_cells))
    centres = []
    for k in range(n_cells):
        j = int(np.argmax(d))
        if d[j] <= 1e-12 * max(float(norms2.max()), 1e-300):
            break
        col = F @ F[j] - Q[:, :k] @ Q[j, :k]
        col /= np.sqrt(d[j])
        Q[:, k] = col
        centres.append(j)
        d -= col * col
        np.maximum(d, 0.0, out=d)
    if not centres:
        centres = [0]
    C = F[centres]
    cn = np.sqrt(np.maximum(np.einsum("ij,ij->i", C, C), 1e-300))
    fn = np.sqrt(np.maximum(norms2, 1e-300))
    label = np.empty(m, dtype=np.intp)
    for sl in range(0, m, 4096):
        blk = (F[sl : sl + 4096] @ C.T) / (fn[sl : sl + 4096, None] * cn[None, :])
        label[sl : sl + 4096] = np.argmax(blk, axis=1)
    order = np.argsort(label, kind="stable")
    counts = np.bincount(label, minlength=len(centres))
    cap = max(1, int(np.ceil(2.0 * m / len(centres))))
    rows: list[np.ndarray] = []
    start = 0
    for cnt in counts:
        seg = order[start : start + cnt]
        start += cnt
        for a in range(0, cnt, cap):
            rows.append(seg[a : a + cap])
    L = max(len(x) for x in rows)
    T = np.full((len(rows), L), m, dtype=np.intp)
    for i, x in enumerate(rows):
        T[i, : len(x)] = x
    return T


def _first_unique(cand: np.ndarray, s: int) -> np.ndarray:
    """First ``s`` distinct entries of each row of ``cand`` (repeats fill any shortfall)."""
    q, L = cand.shape
    o = np.argsort(cand, axis=1, kind="stable")
    srt = np.take_along_axis(cand, o, axis=1)
    first_s = np.ones_like(srt, dtype=bool)
    first_s[:, 1:] = srt[:, 1:] != srt[:, :-1]
    first = np.empty_like(first_s)
    np.put_along_axis(first, o, first_s, axis=1)
    pos = np.broadcast_to(np.arange(L), (q, L))
    key = np.where(first, pos, L + pos)
    sel = np.argsort(key, axis=1, kind="stable")[:, :s]
    return np.take_along_axis(cand, sel, axis=1)


def _replace_slots(
    pool: np.ndarray, weights: np.ndarray, cand: np.ndarray, m: int, cap: int | None = None
) -> np.ndarray:
    """Put the valid candidates (``>= 0``, not already pooled) into the pools.

    Candidates take the slots of negligible weight first, then the pools are
    widened (for every row, to the largest need, at most ``m`` columns) so that
    no pooled column with positive weight is dropped, up to ``cap`` columns
    (beyond it the lowest-weight columns are replaced).
    """
    inpool = (cand[:, :, None] == pool[:, None, :]).any(axis=2)
    valid = (cand >= 0) & ~inpool
    o = np.argsort(~valid, axis=1, kind="stable")
    cand = np.take_along_axis(cand, o, axis=1)
    valid = np.take_along_axis(valid, o, axis=1)
    n_valid = valid.sum(axis=1)
    wmax = np.maximum(weights.max(axis=1, keepdims=True), 1e-300) if weights.size else 1.0
    free = (weights <= 1e-9 * wmax).sum(axis=1)
    room = max(min(m, cap if cap is not None else m) - pool.shape[1], 0)
    extra = int(min(max(int((n_valid - free).max(initial=0)), 0), room))
    if extra > 0:
        pool = np.concatenate([pool, np.repeat(pool[:, :1], extra, axis=1)], axis=1)
        weights = np.concatenate([weights, np.zeros((pool.shape[0], extra))], axis=1)
    else:
        pool = pool.copy()
    k = min(cand.shape[1], pool.shape[1])
    slots = np.argsort(weights, axis=1, kind="stable")[:, :k]
    rows = np.arange(pool.shape[0])
    for i in range(k):
        ok = valid[:, i]
        pool[rows[ok], slots[ok, i]] = cand[ok, i]
    return pool


def _widen(arr: np.ndarray, width: int, fill) -> np.ndarray:
    if arr.shape[1] >= width:
        return arr
    pad = np.full((arr.shape[0], width - arr.shape[1]), fill, dtype=arr.dtype)
    return np.concatenate([arr, pad], axis=1)


def _restricted_ball(G, cA, b, rho, up, vrange, ipm_tol):
    """Solve ``min cAᵀw  s.t.  w ∈ Δ_s,  ‖Gᵀw − b‖ <= rho`` for a batch of pools.

    Column 0 of ``G`` must be the projection ``up`` (``‖up − b‖ <= rho``), so the
    problem is feasible.  With ``D = G − up`` (row 0 zero) and ``a = up − b``,
    ``‖Gᵀw − b‖ = ‖Dᵀw + a‖``; ``Dᵀ = QR`` reduces the ball to the cone
    ``‖R w + Qᵀa‖² <= rho² − ‖a_⊥‖²`` of dimension ``s + 1``, solved by
    :func:`_socp_ipm`.  Returns the primal weights (exactly feasible: clipped to
    the simplex and, if round-off left them outside the ball, mixed with column
    0) and the dual point ``g`` in the factor's coordinates.
    """
    sw = G.shape[1]
    cmin = cA.min(axis=1)
    crange = np.maximum(cA.max(axis=1) - cmin, 1e-12 * max(vrange, 1e-300))
    cs = (cA - cmin[:, None]) / crange[:, None]
    a_p = up - b
    Dt = (G - up[:, None, :]).transpose(0, 2, 1)
    Q, Rm = np.linalg.qr(Dt)
    ah = np.einsum("qrk,qr->qk", Q, a_p)
    a_perp = a_p - np.einsum("qrk,qk->qr", Q, ah)
    R2 = rho**2 - np.einsum("qr,qr->q", a_perp, a_perp)
    R2 = np.maximum(R2, 1e-30 * rho**2)
    sR = np.sqrt(R2)
    # strictly feasible start: mostly column 0 (cone value ‖Qᵀa‖ / ρ' < 1)
    e_u = (np.einsum("qks,s->qk", Rm, np.full(sw, 1.0 / sw)) + ah) / sR[:, None]
    n_u = np.sqrt(np.einsum("qk,qk->q", e_u, e_u))
    n_0 = np.sqrt(np.einsum("qk,qk->q", ah, ah)) / sR
    delta = 0.5 * (1.0 - n_0) / np.maximum(n_u - n_0, 1e-300)
    delta = np.clip(np.where(n_u <= n_0, 0.5, delta), 1e-12, 0.5)
    w0 = np.repeat((delta / sw)[:, None], sw, axis=1)
    w0[:, 0] += 1.0 - delta
    w, zc, _ = _socp_ipm(Rm / sR[:, None, None], ah / sR[:, None], cs, w0, tol=ipm_tol)
    # dual point: g = (crange / ρ') (−Q z̄), plus the optimal multiple of a_⊥
    # (invisible to the pool, but not to the norm term)
    g = (crange / sR)[:, None] * -np.einsum("qrk,qk->qr", Q, zc[:, 1:])
    gn = np.sqrt(np.einsum("qr,qr->q", g, g))
    g += (gn / sR)[:, None] * a_perp
    # exact feasibility of the primal point
    w = np.maximum(w, 0.0)
    w /= w.sum(axis=1, keepdims=True)
    e = np.einsum("qsr,qs->qr", G, w) - b
    theta = _mix_into_ball(e, a_p, rho)
    w = (1.0 - theta)[:, None] * w
    w[:, 0] += theta
    return w, g


def _mix_into_ball(e: np.ndarray, e0: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Smallest ``θ ∈ [0, 1]`` with ``‖(1 − θ) e + θ e0‖ <= rho`` (``‖e0‖ <= rho`` assumed).

    The target radius is shrunk by a relative ``1e-12`` so that the mixed point
    is inside the ball despite round-off; where it is not, ``θ`` is doubled a
    few times and finally set to 1 (the projection itself).
    """
    n0 = np.einsum("qr,qr->q", e0, e0)
    tgt = rho * rho * (1.0 - 2e-12)
    tgt = np.where(n0 < tgt, tgt, rho * rho)
    c = np.einsum("qr,qr->q", e, e) - tgt
    d = e0 - e
    a = np.einsum("qr,qr->q", d, d)
    bq = np.einsum("qr,qr->q", e, d)
    disc = np.maximum(bq * bq - a * c, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        th = np.where(a > 0, (-bq - np.sqrt(disc)) / a, 1.0)
    th = np.where(np.einsum("qr,qr->q", e, e) <= rho * rho, 0.0, np.clip(th, 0.0, 1.0))
    for _ in range(8):
        x = (1 - th)[:, None] * e + th[:, None] * e0
        outside = np.einsum("qr,qr->q", x, x) > rho * rho
        if not np.any(outside):
            return th
        th = np.where(outside, np.minimum(2.0 * th + 1e-15, 1.0), th)
    x = (1 - th)[:, None] * e + th[:, None] * e0
    outside = np.einsum("qr,qr->q", x, x) > rho * rho
    return np.where(outside, 1.0, th)
