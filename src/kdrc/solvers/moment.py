"""Worst-case expectations over a moment-based ambiguity set on a finite support.

The moment set of Yang (2018), restricted to distributions ``μ`` on the support
points ``z_1..z_m`` (recorded next states) around a nominal mean ``m̂`` and
covariance ``Σ̂`` of the next state at a query ``(x, a)``::

    D_{b,c} = { μ ∈ Δ_m :  |E_μ[z] − m̂| <= b  (componentwise),
                           E_μ[(z − m̂)(z − m̂)ᵀ] ⪯ c Σ̂ }.

``inf`` (or ``sup``) of ``E_μ[v] = Σ_j μ_j v_j`` over ``D_{b,c}``:

* ``d = 1``: a linear programme in ``μ`` (one equality, three inequalities),
  solved exactly for all queries at once (``batch="simplex"``, the default):
  a revised simplex on the four rows, vectorised over the queries, with
  column generation over the sorted support.  Its dual is a two-variable
  concave maximisation: for every ``α`` and ``κ >= 0``
  ``inf >= D(α, κ) = min_j [v_j + α d_j + κ d_j²] − b|α| − κ c σ̂²``
  (``d_j = z_j − m̂``), with equality at the optimum; an optimal ``μ`` has at
  most three atoms.  Pricing evaluates ``D`` at the simplex duals over all
  support points, skipping blocks of sorted points whose lower bound
  (least value plus least of the quadratic over the block) cannot improve
  it, so every returned value is *certified*: it is the value of a feasible
  ``μ`` (the returned weights) and a dual point bounds it from the other
  side within ``tol`` (1e-9 of the range of ``v`` by default; the
  ``bound`` and ``gap`` of :class:`MomentSolution`).  Queries are taken in
  order of ``m̂``: every 32nd, then every 4th, then the rest, each starting
  from the optimal basis of its nearest solved neighbour (or, with a
  :class:`MomentWarmStart`, from the previous call's); a query the simplex
  does not certify is re-solved by HiGHS (:func:`scipy.optimize.linprog`,
  also ``batch="loop"``, the reference).
* ``d > 1``: the covariance bound is a linear matrix inequality in ``μ``.
  ``method="directions"`` (the default without cvxpy) imposes it only along a
  finite set of unit directions ``u`` (the eigenvectors of ``Σ̂`` and the
  normalised sums and differences of pairs of them, plus optional random ones):
  ``Σ_j μ_j (uᵀ(z_j − m̂))² <= c uᵀΣ̂u``.  These are *necessary* conditions for
  the LMI, so the feasible set is an **outer** approximation of ``D_{b,c}``:
  the infimum is lower (and the supremum higher) than the exact one.  For a
  safety probability computed as a worst-case infimum this is the
  *conservative* side (a lower bound of the exact robust value stays a lower
  bound); an inner (sufficient) approximation would be optimistic.  With more
  directions the relaxation tightens monotonically to the exact set.
  ``method="sdp"`` solves the exact LMI with cvxpy (Clarabel or SCS).

Infeasibility: ``D_{b,c}`` is empty when no distribution on the support has a
mean within ``b`` of ``m̂`` and second moments within ``c Σ̂`` (e.g. ``m̂``
outside the hull of the support, or a support too coarse near ``m̂``).  With
``on_infeasible="restore"`` (default) the set is enlarged minimally: ``b`` is
replaced by ``b + t σ`` and ``c`` by ``c + t`` (``σ`` the per-dimension nominal
standard deviations), with the smallest ``t >= 0`` that makes it non-empty
(in closed form for ``d = 1``, from the least second moment of a
distribution on the support with the mean tolerance ``b + t σ``; one extra LP
for ``d > 1``), enlarged by a relative 1e-9 (plus 1e-12) against rounding,
which is conservative in both senses; ``"nan"`` returns
NaN and ``"raise"`` raises :class:`~kdrc.core.errors.InputError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from kdrc.core.errors import InputError, NumericalError, ShapeError

__all__ = ["MomentSolution", "MomentWarmStart", "moment_directions", "moment_worst_case"]

Sense = Literal["inf", "sup"]
Method = Literal["auto", "lp", "directions", "sdp"]
Batch = Literal["auto", "simplex", "block", "loop"]


@dataclass(frozen=True)
class MomentSolution:
    """Detailed result of :func:`moment_worst_case` (``full_output=True``).

    Attributes
    ----------
    values : (q,) array
        Worst-case expectations.
    weights : (q, m) array
        Optimal distributions on the support.
    relax : (q,) array
        The restoration ``t`` (0 where the set was non-empty).
    method : str
        ``"lp"``, ``"directions"`` or ``"sdp"``.
    bound : (q,) array or None
        ``batch="simplex"`` (the exact ``d = 1`` LP): a certificate of each
        value from the other side, the dual bound ``D(α, κ)`` (a lower bound
        of the infimum for ``sense="inf"``, an upper bound of the supremum for
        ``"sup"``); ``values`` are attained by the feasible ``weights``, so the
        exact optimum lies between the two.
    gap : (q,) array or None
        ``|values − bound|``, at most ``tol`` times the range of ``v``.
    """

    values: np.ndarray
    weights: np.ndarray
    relax: np.ndarray
    method: str
    bound: np.ndarray | None = None
    gap: np.ndarray | None = None


def moment_directions(cov: np.ndarray, n_random: int = 0, seed: int = 0) -> np.ndarray:
    """Unit directions for the directional relaxation of ``E[(z−m̂)(z−m̂)ᵀ] ⪯ c Σ̂``.

    The eigenvectors ``e_i`` of ``cov``, the normalised ``(e_i ± e_j)/√2`` for
    ``i < j``, and ``n_random`` random unit vectors (seeded).

    Returns
    -------
    (n_dir, d) array
    """
    cov = np.asarray(cov, dtype=float)
    d = cov.shape[0]
    _, E = np.linalg.eigh(0.5 * (cov + cov.T))
    dirs = [E[:, i] for i in range(d)]
    for i in range(d):
        for j in range(i + 1, d):
            dirs.append((E[:, i] + E[:, j]) / np.sqrt(2.0))
            dirs.append((E[:, i] - E[:, j]) / np.sqrt(2.0))
    if n_random > 0:
        R = np.random.default_rng(seed).standard_normal((n_random, d))
        dirs.extend(R / np.linalg.norm(R, axis=1, keepdims=True))
    return np.asarray(dirs)


def _check(v, Z, mean, cov, b, c):
    v = np.asarray(v, dtype=float).reshape(-1)
    Z = np.asarray(Z, dtype=float)
    if Z.ndim == 1:
        Z = Z[:, None]
    if Z.ndim != 2:
        raise ShapeError(f"Z must be (m, d) or (m,), got shape {Z.shape}")
    m, d = Z.shape
    if v.shape != (m,):
        raise ShapeError(f"v must have {m} entries (one per support point), got {v.shape}")
    mean = np.asarray(mean, dtype=float)
    if mean.ndim == 0:
        mean = mean.reshape(1, 1)
    elif mean.ndim == 1:
        mean = mean[:, None] if d == 1 else mean[None, :]
    if mean.ndim != 2 or mean.shape[1] != d:
        raise ShapeError(f"mean must be (q, {d}), got shape {np.shape(mean)}")
    q = mean.shape[0]
    cov = np.asarray(cov, dtype=float)
    if d == 1 and cov.ndim <= 1:
        cov = np.broadcast_to(cov.reshape(-1, 1, 1), (q, 1, 1)) if cov.size > 1 else cov
    if cov.ndim == 0:
        cov = cov.reshape(1, 1)
    if cov.ndim == 2:
        cov = np.broadcast_to(cov, (q, d, d))
    if cov.shape != (q, d, d):
        raise ShapeError(f"cov must be ({d}, {d}) or ({q}, {d}, {d}), got shape {cov.shape}")
    for name, arr in (("v", v), ("Z", Z), ("mean", mean), ("cov", cov)):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name} contains non-finite values")
    b_arr = np.asarray(b, dtype=float)
    if not np.all(np.isfinite(b_arr)) or np.any(b_arr < 0):
        raise InputError(f"b must be >= 0 (mean tolerance), got {b!r}")
    b_arr = np.broadcast_to(b_arr, (d,)).astype(float) if b_arr.ndim <= 1 else None
    if b_arr is None:
        raise ShapeError(f"b must be a scalar or a length-{d} vector")
    c = float(c)
    if not np.isfinite(c) or c < 1.0:
        raise InputError(f"c must be >= 1 (covariance inflation factor), got {c!r}")
    sym = np.abs(cov - cov.transpose(0, 2, 1)).max(initial=0.0)
    if sym > 1e-8 * max(1.0, float(np.abs(cov).max(initial=0.0))):
        raise InputError("cov must be symmetric")
    ev = np.linalg.eigvalsh(cov)
    if np.any(ev[:, 0] <= 0):
        raise InputError("cov must be positive definite (every query)")
    return v, Z, mean, np.ascontiguousarray(cov), b_arr, c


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


# ------------------------------------------------------------ exact scalar solver (d = 1)
#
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


def _solve_sdp(vs, Z, mean_i, cov_i, b, c):  # pragma: no cover - needs cvxpy
    import cvxpy as cp

    m = Z.shape[0]
    D = Z - mean_i[None, :]
    mu = cp.Variable(m, nonneg=True)
    S = sum(mu[j] * np.outer(D[j], D[j]) for j in range(m))
    cons = [cp.sum(mu) == 1, cp.abs(D.T @ mu) <= b, c * cov_i - S >> 0]
    prob = cp.Problem(cp.Minimize(vs @ mu), cons)
    solvers = cp.installed_solvers()
    solver = "CLARABEL" if "CLARABEL" in solvers else ("SCS" if "SCS" in solvers else None)
    prob.solve(solver=solver)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    return np.clip(np.asarray(mu.value, dtype=float), 0.0, None)


def moment_worst_case(
    v,
    Z,
    mean,
    cov,
    b: float,
    c: float,
    *,
    sense: Sense = "inf",
    method: Method = "auto",
    directions: np.ndarray | None = None,
    batch: Batch = "auto",
    block_size: int = 256,
    on_infeasible: Literal["restore", "nan", "raise"] = "restore",
    full_output: bool = False,
    tol: float = 1e-9,
    warm: MomentWarmStart | None = None,
) -> np.ndarray | MomentSolution:
    """Worst-case expectation of ``v`` over the moment set ``D_{b,c}`` on a finite support.

    Parameters
    ----------
    v : (m,) array
        Function values on the support points.
    Z : (m, d) or (m,) array
        Support points (e.g. recorded next states).
    mean : (q, d), (q,) (d = 1) or (d,) array
        Nominal means ``m̂`` of the queries.
    cov : (q, d, d), (d, d), (q,) or scalar (d = 1)
        Nominal covariances ``Σ̂`` (positive definite).
    b : float or (d,) array
        Mean tolerance (>= 0), componentwise.
    c : float
        Covariance inflation (>= 1).
    sense : {"inf", "sup"}
    method : {"auto", "lp", "directions", "sdp"}
        ``"auto"``: the exact LP for ``d = 1``, the directional relaxation for
        ``d > 1``.  ``"sdp"`` needs cvxpy.
    directions : (n_dir, d) array, optional
        Unit directions for ``"directions"`` (default :func:`moment_directions`
        of each query's ``cov``).
    batch : {"auto", "simplex", "block", "loop"}
        How the LPs are solved.  ``"simplex"`` (the ``"auto"`` choice for the
        exact ``d = 1`` LP): a revised simplex on the four-row LP, vectorised
        over all queries, with column generation over the sorted support
        (pricing skips blocks of support points by a bound); each value is
        certified by a feasible distribution and a dual bound within ``tol``
        (see the module docstring), and a query it does not certify is re-solved
        by HiGHS.  ``"block"`` (the ``"auto"`` choice for ``d > 1``): column
        generation with the restricted LPs of ``block_size`` queries solved as
        one sparse block-diagonal HiGHS LP.  ``"loop"``: one HiGHS LP over the
        whole support per query (the reference).
    on_infeasible : {"restore", "nan", "raise"}
        See the module docstring.
    full_output : bool
        Return a :class:`MomentSolution` instead of the values.
    tol : float
        ``batch="simplex"``: the certified gap between each value and its dual
        bound, relative to the range of ``v``.
    warm : MomentWarmStart, optional
        ``batch="simplex"``: start from the optimal bases of the previous call
        made with the same object (same support and means), and store this
        call's.  Speed only; the certified values do not depend on it beyond
        ``tol``.

    Returns
    -------
    (q,) array or MomentSolution

    Raises
    ------
    InputError
        If ``b < 0``, ``c < 1``, shapes disagree, ``cov`` is not positive
        definite, or (``on_infeasible="raise"``) a set is empty.
    """
    if sense not in ("inf", "sup"):
        raise InputError(f"sense must be 'inf' or 'sup', got {sense!r}")
    if method not in ("auto", "lp", "directions", "sdp"):
        raise InputError(f"method must be 'auto', 'lp', 'directions' or 'sdp', got {method!r}")
    if batch not in ("auto", "simplex", "block", "loop"):
        raise InputError(f"batch must be 'auto', 'simplex', 'block' or 'loop', got {batch!r}")
    if on_infeasible not in ("restore", "nan", "raise"):
        raise InputError(
            f"on_infeasible must be 'restore', 'nan' or 'raise', got {on_infeasible!r}"
        )
    tol = float(tol)
    if not np.isfinite(tol) or tol <= 0:
        raise InputError(f"tol must be > 0, got {tol!r}")
    v, Z, means, covs, b_arr, c = _check(v, Z, mean, cov, b, c)
    m, d = Z.shape
    q = means.shape[0]
    if method == "auto":
        method = "lp" if d == 1 else "directions"
    if method == "lp" and d > 1:
        raise InputError("method='lp' is exact only for d = 1; use 'directions' or 'sdp'")
    if batch == "auto":
        batch = "simplex" if method == "lp" else "block"
    if batch == "simplex" and method != "lp":
        raise InputError("batch='simplex' solves the exact d = 1 LP (method='lp')")
    vs = v if sense == "inf" else -v
    if batch == "simplex":
        vals, atoms, wts, dense, relax, bound = _lp_1d(
            vs, Z[:, 0], means[:, 0], covs[:, 0, 0], float(b_arr[0]), c, on_infeasible, tol, warm
        )
        lo, hi = float(vs.min()), float(vs.max())
        vals = np.clip(vals, lo, hi)
        gap = np.abs(vals - bound)
        if sense == "sup":
            vals, bound = -vals, -bound
        if not full_output:
            return vals
        weights = np.zeros((q, m))
        rows = np.repeat(np.arange(q), 4)
        keep = atoms.ravel() >= 0
        np.add.at(weights, (rows[keep], atoms.ravel()[keep]), wts.ravel()[keep])
        for i, x in dense.items():
            weights[i] = x
        return MomentSolution(
            values=vals, weights=weights, relax=relax, method=method, bound=bound, gap=gap
        )
    values = np.full(q, np.nan)
    weights = np.zeros((q, m)) if full_output else None
    relax = np.zeros(q)
    fixed_dirs = None if directions is None else np.asarray(directions, dtype=float)
    if fixed_dirs is not None:
        if fixed_dirs.ndim != 2 or fixed_dirs.shape[1] != d:
            raise ShapeError(f"directions must be (n_dir, {d}), got {fixed_dirs.shape}")
        fixed_dirs = fixed_dirs / np.linalg.norm(fixed_dirs, axis=1, keepdims=True)

    def dirs_for(i):
        if d == 1 and method == "lp":
            return None
        return fixed_dirs if fixed_dirs is not None else moment_directions(covs[i])

    def keep_weights(i, w):
        if weights is not None:
            weights[i] = w

    if method == "sdp":
        for i in range(q):
            w = _solve_sdp(vs, Z, means[i], covs[i], b_arr, c)
            if w is None:
                if on_infeasible == "raise":
                    raise InputError(f"query {i}: the moment set is empty (SDP infeasible)")
                continue
            w = w / w.sum()
            keep_weights(i, w)
            values[i] = float(vs @ w)
    else:
        pending = list(range(q))
        if batch == "block":
            for start in range(0, q, max(1, int(block_size))):
                idx = np.arange(start, min(start + block_size, q))
                dirs_b = None
                if not (d == 1 and method == "lp"):
                    dirs_b = np.stack([dirs_for(i) for i in idx])
                W, val, infeas = _block_cg(vs, Z, means[idx], covs[idx], b_arr, c, dirs_b)
                ok = ~infeas
                if weights is not None:
                    weights[idx[ok]] = W[ok]
                values[idx[ok]] = val[ok]
        for i in [p for p in pending if np.isnan(values[p])]:
            dirs = dirs_for(i)
            res = _solve_one(vs, Z, means[i], covs[i], b_arr, c, dirs)
            if res.status == 2:  # infeasible
                if on_infeasible == "raise":
                    raise InputError(
                        f"query {i}: no distribution on the support satisfies the moment "
                        f"constraints (b={b!r}, c={c!r}, mean={means[i].tolist()})"
                    )
                if on_infeasible == "nan":
                    continue
                t = _phase1(Z, means[i], covs[i], b_arr, c, dirs)
                relax[i] = t * (1.0 + 1e-9) + 1e-12
                sig = np.sqrt(np.diag(covs[i]))
                res = _solve_one(
                    vs, Z, means[i], covs[i], b_arr + relax[i] * sig, c + relax[i], dirs
                )
            if res.status != 0:
                raise NumericalError(f"query {i}: moment LP failed: {res.message}")
            keep_weights(i, res.x)
            values[i] = float(res.x @ vs)
    lo, hi = float(vs.min()), float(vs.max())
    values = np.where(np.isnan(values), np.nan, np.clip(values, lo, hi))
    if sense == "sup":
        values = -values
    if full_output:
        return MomentSolution(values=values, weights=weights, relax=relax, method=method)
    return values
