"""Worst-case expectations over a moment-based ambiguity set on a finite support.

The moment set of Yang (2018), restricted to distributions ``μ`` on the support
points ``z_1..z_m`` (recorded next states) around a nominal mean ``m̂`` and
covariance ``Σ̂`` of the next state at a query ``(x, a)``::

    D_{b,c} = { μ ∈ Δ_m :  |E_μ[z] − m̂| <= b  (componentwise),
                           E_μ[(z − m̂)(z − m̂)ᵀ] ⪯ c Σ̂ }.

``inf`` (or ``sup``) of ``E_μ[v] = Σ_j μ_j v_j`` over ``D_{b,c}``:

* ``d = 1``: a linear programme in ``μ`` (one equality, three inequalities),
  solved with :func:`scipy.optimize.linprog` (HiGHS); see ``batch``.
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
(one extra LP), which is conservative in both senses; ``"nan"`` returns NaN
and ``"raise"`` raises :class:`~kdrc.errors.InputError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from .errors import InputError, NumericalError, ShapeError

__all__ = ["MomentSolution", "moment_directions", "moment_worst_case"]

Sense = Literal["inf", "sup"]
Method = Literal["auto", "lp", "directions", "sdp"]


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
    """

    values: np.ndarray
    weights: np.ndarray
    relax: np.ndarray
    method: str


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
    batch: Literal["loop", "block"] = "block",
    block_size: int = 256,
    on_infeasible: Literal["restore", "nan", "raise"] = "restore",
    full_output: bool = False,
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
    batch : {"loop", "block"}
        ``"loop"``: one HiGHS LP over the whole support per query (the
        reference; about 0.1 s per query at ``m = 7000``).  ``"block"``
        (default): column generation, with the restricted LPs of
        ``block_size`` queries solved as one sparse block-diagonal HiGHS LP and
        exact pricing of every support point by the row duals; the same
        optimum, typically two orders of magnitude faster.
    on_infeasible : {"restore", "nan", "raise"}
        See the module docstring.
    full_output : bool
        Return a :class:`MomentSolution` instead of the values.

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
    if batch not in ("loop", "block"):
        raise InputError(f"batch must be 'loop' or 'block', got {batch!r}")
    if on_infeasible not in ("restore", "nan", "raise"):
        raise InputError(
            f"on_infeasible must be 'restore', 'nan' or 'raise', got {on_infeasible!r}"
        )
    v, Z, means, covs, b_arr, c = _check(v, Z, mean, cov, b, c)
    m, d = Z.shape
    q = means.shape[0]
    if method == "auto":
        method = "lp" if d == 1 else "directions"
    if method == "lp" and d > 1:
        raise InputError("method='lp' is exact only for d = 1; use 'directions' or 'sdp'")
    vs = v if sense == "inf" else -v
    values = np.full(q, np.nan)
    weights = np.zeros((q, m))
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

    if method == "sdp":
        for i in range(q):
            w = _solve_sdp(vs, Z, means[i], covs[i], b_arr, c)
            if w is None:
                if on_infeasible == "raise":
                    raise InputError(f"query {i}: the moment set is empty (SDP infeasible)")
                continue
            weights[i] = w / w.sum()
            values[i] = float(vs @ weights[i])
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
            weights[i] = res.x
            values[i] = float(res.x @ vs)
    lo, hi = float(vs.min()), float(vs.max())
    values = np.where(np.isnan(values), np.nan, np.clip(values, lo, hi))
    if sense == "sup":
        values = -values
    if full_output:
        return MomentSolution(values=values, weights=weights, relax=relax, method=method)
    return values
