"""The moment set's linear programmes as HiGHS solves them (:mod:`kdrc.solvers.moment`).

The rows of one query's LP over the whole support, the restoration LP (phase
one), one query's LP, the sparse block-diagonal LP of a batch of queries, and
column generation with such block LPs over small pools (``batch="block"``, the
``d > 1`` default); ``batch="loop"`` and the re-solves of the exact scalar
solver use :func:`_solve_one` / :func:`_rows`.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from kdrc.core.errors import NumericalError


def _rows(Z, mean_i, cov_i, b, c, dirs):
    """Inequality rows ``A μ <= h`` (mean box and second-moment bounds) for one query."""
    D = Z - mean_i[None, :]
    A = [D.T, -D.T]
    h = [b, b]
    if dirs is None:  # d == 1
        A.append((D[:, 0] ** 2)[None, :])
        h.append(np.array([c * cov_i[0, 0]]))
    else:
        P = D @ dirs.T  # (m, n_dir)
        A.append((P**2).T)
        h.append(c * np.einsum("kd,de,ke->k", dirs, cov_i, dirs))
    return np.vstack(A), np.concatenate(h)


def _phase1(Z, mean_i, cov_i, b, c, dirs):
    """Smallest ``t >= 0`` with the set non-empty after ``b += t σ``, ``c += t``."""
    m, d = Z.shape
    A, h = _rows(Z, mean_i, cov_i, b, c, dirs)
    sig = np.sqrt(np.diag(cov_i))
    n_mean = 2 * d
    # slack column: mean rows relax by σ, moment rows by h / c (i.e. c -> c + t)
    col = np.concatenate([np.tile(sig, 2), h[n_mean:] / c])
    A_ub = np.hstack([A, -col[:, None]])
    obj = np.zeros(m + 1)
    obj[-1] = 1.0
    A_eq = np.zeros((1, m + 1))
    A_eq[0, :m] = 1.0
    res = linprog(obj, A_ub=A_ub, b_ub=h, A_eq=A_eq, b_eq=[1.0], bounds=(0, None), method="highs")
    if res.status != 0:
        raise NumericalError(f"moment restoration LP failed: {res.message}")
    return float(res.x[-1])


def _solve_one(vs, Z, mean_i, cov_i, b, c, dirs):
    m = Z.shape[0]
    A, h = _rows(Z, mean_i, cov_i, b, c, dirs)
    res = linprog(
        vs, A_ub=A, b_ub=h, A_eq=np.ones((1, m)), b_eq=[1.0], bounds=(0, None), method="highs"
    )
    return res


def _solve_block(vs, Z, means, covs, b, c, dirs, idx):
    """One sparse block-diagonal LP for the queries ``idx``."""
    m = Z.shape[0]
    blocks_ub, h_all = [], []
    for i in idx:
        A, h = _rows(Z, means[i], covs[i], b, c, dirs)
        blocks_ub.append(sparse.csr_matrix(A))
        h_all.append(h)
    A_ub = sparse.block_diag(blocks_ub, format="csr")
    A_eq = sparse.kron(sparse.eye(len(idx)), np.ones((1, m)), format="csr")
    res = linprog(
        np.tile(vs, len(idx)),
        A_ub=A_ub,
        b_ub=np.concatenate(h_all),
        A_eq=A_eq,
        b_eq=np.ones(len(idx)),
        bounds=(0, None),
        method="highs",
    )
    return res


def _row_data(Z, means, covs, b, c, dirs):
    """Constraint data of a batch of queries, for every support point.

    Returns ``A`` (n, m, n_r) with ``A[i, j]`` the column of support point ``j``
    in the rows ``[D; −D; moments]`` of query ``i`` (``D = z_j − m̂_i``), and
    ``h`` (n, n_r).
    """
    D = Z[None, :, :] - means[:, None, :]  # (n, m, d)
    n, _, d = D.shape
    if dirs is None:  # d == 1, exact
        mom = D**2
        hm = c * covs[:, :, 0]
    else:
        P = np.einsum("nmd,nkd->nmk", D, dirs)
        mom = P**2
        hm = c * np.einsum("nkd,nde,nke->nk", dirs, covs, dirs)
    A = np.concatenate([D, -D, mom], axis=2)
    h = np.concatenate([np.broadcast_to(b, (n, d)), np.broadcast_to(b, (n, d)), hm], axis=1)
    return A, h


def _block_cg(vs, Z, means, covs, b, c, dirs_all, *, pool0=16, k_add=16, max_rounds=30):
    """Column generation: sparse block LPs over small pools, exact pricing over the support.

    Each query's LP is restricted to a pool of support points plus one
    artificial column (a fictitious feasible point of cost ``M``: big-M
    phase one).  Restricted LPs of all open queries are solved together as one
    block-diagonal HiGHS LP; HiGHS's row duals price every support point, and
    points of negative reduced cost join the pools.  A query is optimal when no
    reduced cost is negative.

    Returns weights (n, m), values (n,), infeasible (n,) bool.
    """
    n = means.shape[0]
    m = Z.shape[0]
    A_all, h_all = _row_data(Z, means, covs, b, c, dirs_all)
    n_r = h_all.shape[1]
    vr = float(vs.max() - vs.min())
    big = float(vs.max()) + 10.0 * (vr + 1.0)
    tol_rc = 1e-9 * max(vr, 1.0)
    # initial pools: nearest points to the nominal mean and low-value points at
    # a few trade-offs between value and spread
    dist2 = A_all[:, :, 2 * Z.shape[1] :].sum(axis=2)
    kap = h_all[:, 2 * Z.shape[1] :].sum(axis=1)
    cand = [np.argsort(dist2, axis=1)[:, : max(1, pool0 // 2)]]
    for t in (0.25, 1.0, 4.0, 16.0, 64.0, 256.0, 1024.0):
        sc = vs[None, :] + (vr + 1e-12) * t * dist2 / np.maximum(kap, 1e-300)[:, None]
        cand.append(np.argmin(sc, axis=1)[:, None])
    pool = np.concatenate(cand, axis=1)
    pool = np.sort(pool, axis=1)
    weights = np.zeros((n, m))
    values = np.full(n, np.nan)
    art = np.zeros(n)
    open_ = np.arange(n)
    rows = np.arange(n)
    for _ in range(max_rounds):
        if open_.size == 0:
            break
        P = pool[open_]
        nq, s = P.shape
        Ab = np.take_along_axis(A_all[open_], P[:, :, None], axis=1)  # (nq, s, n_r)
        # columns: s pool points + 1 artificial per query
        cols = s + 1
        blk = np.zeros((nq, n_r, cols))
        blk[:, :, :s] = Ab.transpose(0, 2, 1)
        r_idx = (np.arange(nq)[:, None, None] * n_r + np.arange(n_r)[None, :, None]).repeat(cols, 2)
        c_idx = np.arange(nq)[:, None, None] * cols + np.arange(cols)[None, None, :]
        c_idx = c_idx.repeat(n_r, 1)
        A_ub = sparse.csr_matrix(
            (blk.ravel(), (r_idx.ravel(), c_idx.ravel())), shape=(nq * n_r, nq * cols)
        )
        A_eq = sparse.kron(sparse.eye(nq), np.ones((1, cols)), format="csr")
        cost = np.concatenate([vs[P], np.full((nq, 1), big)], axis=1).ravel()
        res = linprog(
            cost,
            A_ub=A_ub,
            b_ub=h_all[open_].ravel(),
            A_eq=A_eq,
            b_eq=np.ones(nq),
            bounds=(0, None),
            method="highs",
        )
        if res.status != 0:
            raise NumericalError(f"moment block LP failed: {res.message}")
        X = res.x.reshape(nq, cols)
        y_ub = res.ineqlin.marginals.reshape(nq, n_r)
        y_eq = res.eqlin.marginals
        rc = vs[None, :] - np.einsum("qmr,qr->qm", A_all[open_], y_ub) - y_eq[:, None]
        inpool = np.zeros((nq, m), dtype=bool)
        inpool[np.arange(nq)[:, None], P] = True
        rc = np.where(inpool, np.inf, rc)
        k = min(k_add, m)
        best = np.argpartition(rc, k - 1, axis=1)[:, :k]
        bval = np.take_along_axis(rc, best, axis=1)
        neg = bval < -tol_rc
        done = ~neg.any(axis=1)
        ii = open_[done]
        for j_local, i in zip(np.nonzero(done)[0], ii, strict=True):
            weights[i] = 0.0
            np.add.at(weights[i], P[j_local], X[j_local, :s])
            art[i] = X[j_local, s]
            values[i] = float(X[j_local, :s] @ vs[P[j_local]] + art[i] * big)
        keep = ~done
        if np.any(keep):
            newc = np.where(neg[keep], best[keep], P[keep][:, :1])
            pool_k = np.concatenate([P[keep], newc], axis=1)
            # drop columns of zero weight when the pool grows large
            if pool_k.shape[1] > 4 * pool0:
                wk = np.concatenate([X[keep, :s], np.full(newc.shape, np.inf)], axis=1)
                order = np.argsort(-wk, axis=1, kind="stable")[:, : 4 * pool0]
                pool_k = np.take_along_axis(pool_k, order, axis=1)
            if pool_k.shape[1] != pool.shape[1]:
                width = max(pool_k.shape[1], pool.shape[1])
                pool = (
                    np.concatenate(
                        [pool, np.repeat(pool[:, :1], width - pool.shape[1], axis=1)], axis=1
                    )
                    if pool.shape[1] < width
                    else pool
                )
                pool_k = (
                    np.concatenate(
                        [pool_k, np.repeat(pool_k[:, :1], width - pool_k.shape[1], axis=1)], axis=1
                    )
                    if pool_k.shape[1] < width
                    else pool_k
                )
            pool[open_[keep]] = pool_k
        open_ = open_[keep]
    if open_.size:
        raise NumericalError("moment column generation did not converge")
    del rows
    return weights, values, art > 1e-9
