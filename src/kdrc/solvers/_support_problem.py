"""The batch of worst-case problems on one finite support (:class:`SupportProblem`).

The algorithm is described in :mod:`kdrc.solvers.mmd_support`, which exports
the class.
"""

from __future__ import annotations

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.solvers._colgen import (
    _cells,
    _first_unique,
    _replace_slots,
    _restricted_ball,
    _widen,
)
from kdrc.solvers._ipm import _STATS, _polish_projection, _simplex_lsq
from kdrc.solvers._support_records import (
    RADIUS_FLOOR,
    OnInfeasible,
    Sense,
    SupportSolution,
    _as_factor,
    _check_solve_args,
    _conservative,
)

#: Diagnostics (benchmarks): with ``_TRACE`` the per-round pool sizes (and the
#: anchors' interpolation gaps) are recorded in :data:`kdrc.solvers._ipm._STATS`.
_TRACE = False


class SupportProblem:
    """A batch of queries (CME weights) on one finite support, ready to be solved.

    Building the problem computes the embeddings ``b = Fᵀβ`` once; the
    projections of the embeddings onto the distributions on the support (needed
    for feasibility) are computed at the first :meth:`solve` and cached, so a
    dynamic programme should build one problem per action and call
    :meth:`solve` once per stage with that stage's values (passing the previous
    stage's solution as ``warm``).

    Parameters
    ----------
    beta : (q, m) or (m,) array
        CME weights of the queries over the ``m`` support points.
    K : (m, m) array, optional
        Gram matrix of the support points (an exact factor is computed by an
        eigendecomposition; use for small ``m``).
    factor : (m, r) array, optional
        Factor with ``K ≈ F Fᵀ`` (e.g. from :func:`pivoted_cholesky`).  Exactly
        one of ``K`` and ``factor`` must be given.
    pool_size : int
        Initial columns per restricted problem (one is the projection).
    max_pool : int
        Largest restricted problem: pools grow by column generation up to this
        many columns (cost grows as its cube); past it, columns of least
        weight are swapped out.  The projections use at most ``2 pool_size``.
    chunk : int
        Queries processed together (bounds memory: about
        ``chunk · (pool_size · r + 2 m)`` floats).
    restore_margin : float
        Relative margin above the smallest feasible radius used when restoring.
    """

    def __init__(
        self,
        beta,
        *,
        K=None,
        factor=None,
        pool_size: int = 32,
        max_pool: int = 1024,
        chunk: int = 512,
        restore_margin: float = 1e-3,
    ) -> None:
        B = np.asarray(beta, dtype=float)
        if B.ndim == 1:
            B = B[None, :]
        if B.ndim != 2:
            raise ShapeError(f"beta must be (q, m) or (m,), got shape {B.shape}")
        if not np.all(np.isfinite(B)):
            raise InputError("beta contains non-finite values")
        self.F = _as_factor(K, factor, B.shape[1])
        self.m, self.r = self.F.shape
        self.q = B.shape[0]
        if int(pool_size) < 2:
            raise InputError(f"pool_size must be >= 2, got {pool_size!r}")
        self.pool_size = int(min(pool_size, self.m + 1))
        self.max_pool = int(max(self.pool_size, min(max_pool, self.m + 1)))
        self.chunk = max(1, int(chunk))
        if not np.isfinite(restore_margin) or restore_margin < 0:
            raise InputError(f"restore_margin must be >= 0, got {restore_margin!r}")
        self.restore_margin = float(restore_margin)
        self.b = B @ self.F
        self.beta_sum = B.sum(axis=1)
        self.beta_l1 = np.abs(B).sum(axis=1)
        # largest weights (seed the projections) and exact members of the simplex
        kk = min(self.pool_size, self.m)
        top = np.argpartition(-B, kk - 1, axis=1)[:, :kk] if kk < self.m else None
        self._beta_top = (
            top if top is not None else np.broadcast_to(np.arange(self.m), (self.q, self.m)).copy()
        )
        self._in_simplex = np.all(B >= 0.0, axis=1) & (np.abs(self.beta_sum - 1.0) <= 1e-12)
        self._simplex_rows = {
            int(i): (np.nonzero(B[i])[0], B[i][B[i] != 0]) for i in np.nonzero(self._in_simplex)[0]
        }
        self._T: np.ndarray | None = None
        self._proj: dict | None = None

    # -- helpers -----------------------------------------------------------

    @property
    def cells(self) -> np.ndarray:
        """(n_cells, L) table of support indices per cell, padded with ``m``."""
        if self._T is None:
            self._T = _cells(self.F, min(self.r, 512))
        return self._T

    def _price(
        self, vals: np.ndarray | None, g: np.ndarray, thr: np.ndarray, k_add: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Min over the support of ``vals + F g`` and up to ``k_add`` candidates below ``thr``.

        Candidates are the cell-wise minimisers, most negative first; ``-1`` pads.
        """
        rc = g @ self.F.T
        if vals is not None:
            rc += vals[None, :]
        rmin = rc.min(axis=1)
        T = self.cells
        pad = np.concatenate([rc, np.full((rc.shape[0], 1), np.inf)], axis=1)
        seg = pad[:, T]
        amin = seg.argmin(axis=2)
        cmin = np.take_along_axis(seg, amin[:, :, None], axis=2)[:, :, 0]
        k = min(k_add, T.shape[0])
        best = np.argpartition(cmin, k - 1, axis=1)[:, :k] if k < T.shape[0] else None
        if best is None:
            best = np.broadcast_to(np.arange(T.shape[0]), cmin.shape)
        bval = np.take_along_axis(cmin, best, axis=1)
        o = np.argsort(bval, axis=1)
        best = np.take_along_axis(best, o, axis=1)
        bval = np.take_along_axis(bval, o, axis=1)
        pts = T[best, np.take_along_axis(amin, best, axis=1)]
        cand = np.where(bval < thr[:, None], pts, -1)
        return rmin, cand

    def _dense_weights(self, pool: np.ndarray, pw: np.ndarray, rows: np.ndarray) -> np.ndarray:
        P = self._projection(rows=rows)
        out = np.zeros((len(rows), self.m))
        for i, row in enumerate(rows):
            sel = pool[i] >= 0
            np.add.at(out[i], pool[i, sel], pw[i, sel])
            np.add.at(out[i], P["idx"][row], pw[i, 0] * P["w"][row])
        return out

    # -- projection onto the distributions on the support ------------------

    def _projection(self, max_rounds: int = 4, rows=None) -> dict:
        """Closest distributions on the support to the embeddings (cached per row).

        Column generation over the support with the batched IPM of
        :func:`_ipm` (projection mode) on the pools and an exact support
        polish.  With ``u_p = Fᵀw_p`` and the unit direction
        ``d = (b − u_p) / ‖b − u_p‖``, ``bᵀd − max_j F_j d`` is a certified lower
        bound on the smallest feasible radius; ``‖b − u_p‖`` is the upper bound.

        ``rows`` (default: all) selects the queries needed; rows computed by an
        earlier call are reused, so a caller that needs only a few queries
        (:mod:`kdrc.solvers.support_path` anchors) pays only for those.
        """
        q, m, r = self.q, self.m, self.r
        if self._proj is None:
            self._proj = {
                "idx": np.zeros((q, 1), dtype=np.intp),
                "w": np.zeros((q, 1)),
                "u": np.zeros((q, r)),
                "hi": np.full(q, np.nan),
                "lo": np.full(q, np.nan),
                "have": np.zeros(q, dtype=bool),
            }
        want = np.arange(q) if rows is None else np.unique(np.asarray(rows, dtype=np.intp))
        need = want[~self._proj["have"][want]]
        if need.size == 0:
            return self._proj
        sp = min(self.pool_size, m)
        F = self.F
        chunks = []
        for start in range(0, need.size, self.chunk):
            rows = need[start : start + self.chunk]
            n = len(rows)
            b = self.b[rows]
            c = b @ F.T
            if sp < m:
                # half the largest weights of β, half the largest embedding values
                byc = np.argpartition(-c, sp - 1, axis=1)[:, :sp]
                cand = np.concatenate([self._beta_top[rows][:, : sp // 2], byc], axis=1)
                pool = _first_unique(cand, sp)
            else:
                pool = np.broadcast_to(np.arange(m), (n, m)).copy()
            best_d = np.full(n, np.inf)
            best_lo = np.zeros(n)
            best_pool = pool.copy()
            best_w = np.full((n, sp), 1.0 / sp)
            best_u = np.zeros((n, r))
            open_ = np.arange(n)
            for _ in range(max_rounds):
                if open_.size == 0:
                    break
                P = pool[open_]
                G = F[P]
                bb = b[open_]
                e0 = G.mean(axis=1) - bb
                s0 = np.sqrt(np.maximum(np.einsum("qr,qr->q", e0, e0), 1e-300))
                w = _simplex_lsq(G / s0[:, None, None], bb / s0[:, None])
                w = np.maximum(w, 0.0)
                w /= w.sum(axis=1, keepdims=True)
                w = _polish_projection(G, bb, w)
                u = np.einsum("qsr,qs->qr", G, w)
                e = bb - u
                dist = np.sqrt(np.einsum("qr,qr->q", e, e))
                safe = np.where(dist > 0, dist, 1.0)
                d = e / safe[:, None]
                pooled = np.einsum("qsr,qr->qs", G, d).max(axis=1)
                rmin, cand = self._price(None, -d, -pooled - 1e-13, 16)
                lo = np.where(dist > 0, np.einsum("qr,qr->q", bb, d) + rmin, 0.0)
                gap_p = np.where(dist > 0, -rmin - np.einsum("qr,qr->q", u, d), 0.0)
                improve = dist < best_d[open_]
                ii = open_[improve]
                best_pool = _widen(best_pool, P.shape[1], -1)
                best_w = _widen(best_w, P.shape[1], 0.0)
                best_d[ii] = dist[improve]
                best_pool[ii] = _widen(P[improve], best_pool.shape[1], -1)
                best_w[ii] = _widen(w[improve], best_w.shape[1], 0.0)
                best_u[ii] = u[improve]
                best_lo[open_] = np.maximum(best_lo[open_], lo)
                done = (gap_p <= 1e-6 * np.maximum(dist, 1e-12)) | np.all(cand < 0, axis=1)
                done |= best_d[open_] - best_lo[open_] <= 1e-12
                keep = ~done
                if np.any(keep):
                    newp = _replace_slots(P[keep], w[keep], cand[keep], m, 2 * self.pool_size)
                    pool = _widen(pool, newp.shape[1], -1)
                    pool = np.where(pool < 0, pool[:, :1], pool)
                    pool[open_[keep]] = newp
                open_ = open_[keep]
            best_pool = np.where(best_pool < 0, best_pool[:, :1], best_pool)
            chunks.append((rows, best_pool, best_w, best_u, best_d, np.minimum(best_lo, best_d)))
        # weights that already form a distribution are their own projection
        needed = set(need.tolist())
        exact = []
        for i, (nz, wv) in self._simplex_rows.items():
            if i in needed:
                exact.append((i, nz, wv))
        Pc = self._proj
        width = max(
            [ch[1].shape[1] for ch in chunks] + [len(e[1]) for e in exact] + [Pc["idx"].shape[1]]
        )
        if width > Pc["idx"].shape[1]:  # widen, repeating each row's first index (weight 0)
            old = Pc["idx"].shape[1]
            Pc["idx"] = np.concatenate(
                [Pc["idx"], np.repeat(Pc["idx"][:, :1], width - old, axis=1)], axis=1
            )
            Pc["w"] = _widen(Pc["w"], width, 0.0)
        idx_all, w_all, up_all = Pc["idx"], Pc["w"], Pc["u"]
        hi_all, lo_all = Pc["hi"], Pc["lo"]
        for rows, bp, bw, bu, bd, bl in chunks:
            idx_all[rows] = np.where(
                np.arange(width) < bp.shape[1], _widen(bp, width, 0), bp[:, :1]
            )
            w_all[rows] = _widen(bw, width, 0.0)
            up_all[rows] = bu
            hi_all[rows] = bd
            lo_all[rows] = bl
        for i, nz, wv in exact:
            idx_all[i] = nz[0]
            idx_all[i, : len(nz)] = nz
            w_all[i] = 0.0
            w_all[i, : len(nz)] = wv
            up_all[i] = self.b[i]
            hi_all[i] = lo_all[i] = 0.0
        Pc["have"][need] = True
        return Pc

    # -- the worst case ----------------------------------------------------

    def solve(
        self,
        v,
        eps,
        *,
        sense: Sense = "inf",
        tol: float = 1e-6,
        warm: SupportSolution | None = None,
        on_infeasible: OnInfeasible = "restore",
        max_rounds: int = 12,
        k_add: int = 16,
        anchors: int | None = None,
    ) -> SupportSolution:
        """Worst-case expectations of ``v`` over the MMD balls of all queries.

        Parameters
        ----------
        v : (m,) array
            Values of the function on the support points.
        eps : float or (q,) array
            Radii (>= 0).
        sense : {"inf", "sup"}
            Minimise (safety: a lower bound) or maximise (cost: an upper bound).
        tol : float
            Target gap between the certified bounds, relative to ``max v − min v``.
        warm : SupportSolution, optional
            A previous solution on the same support (e.g. the next stage of a
            dynamic programme): its pools seed the restricted problems.
        on_infeasible : {"restore", "nan", "raise"}
            What to do for queries whose ball holds no distribution on the
            support (see the module docstring).  ``"restore"`` (default) solves
            at the smallest feasible radius.
        max_rounds : int
            Column-generation rounds.
        k_add : int
            Columns added per query and round.
        anchors : int, optional
            Solve only this many *anchor* queries (spread over the embeddings
            by farthest-point sampling) by column generation, and certify the
            others from them: the anchors' dual points bound every query
            (``D_i(g_a) = min_j (v_j + F_j g_a) − b_iᵀg_a − ε‖g_a‖`` costs one
            inner product per pair once the minimum is shared), and a small
            cone programme over the nearest anchors' optimal distributions
            (and the query's projection) gives a feasible point and a dual
            point of its own.  Queries whose gap still exceeds ``tol`` are then
            solved by column generation, seeded with their anchors' pools.  The
            bounds stay certified; only the work changes.

        Returns
        -------
        SupportSolution
        """
        v = _check_solve_args(v, self.m, sense, on_infeasible, tol)
        eps_arr = np.broadcast_to(np.asarray(eps, dtype=float), (self.q,)).copy()
        if not np.all(np.isfinite(eps_arr)) or np.any(eps_arr < 0):
            raise InputError(f"eps must be finite and >= 0, got {eps!r}")
        P = self._projection()
        restored = eps_arr < P["hi"]
        if on_infeasible == "raise" and np.any(eps_arr < P["lo"]):
            i = int(np.argmax(eps_arr < P["lo"]))
            raise InputError(
                f"query {i}: no distribution on the support lies within eps={eps_arr[i]:.6g} "
                f"of the embedding (smallest feasible radius >= {P['lo'][i]:.6g})"
            )
        rho = np.where(restored, P["hi"] * (1.0 + self.restore_margin), eps_arr)
        rho = np.maximum(rho, P["hi"] + RADIUS_FLOOR)
        vs = v if sense == "inf" else -v
        n_anchor = None
        if anchors is not None:
            n_anchor = max(1, int(anchors))
            if n_anchor >= self.q:
                n_anchor = None
        if n_anchor is None:
            primal, dual, pool, pw, g = self._solve_inf(vs, rho, tol, warm, max_rounds, k_add)
            mix_rows = np.full((self.q, 1), -1, dtype=np.intp)
            mix_w = np.zeros((self.q, 2))
        else:
            primal, dual, pool, pw, g, mix_rows, mix_w = self._solve_anchored(
                vs, rho, tol, warm, max_rounds, k_add, n_anchor
            )
        vmin, vmax = float(vs.min()), float(vs.max())
        gap = np.maximum(primal - dual, 0.0)
        converged = gap <= tol * max(vmax - vmin, 1e-300)
        values, primal, dual = _conservative(
            primal, dual, vmin, vmax, sense, restored, on_infeasible
        )
        return SupportSolution(
            values=values,
            primal=primal,
            dual=dual,
            gap=gap,
            eps_used=rho,
            restored=restored,
            eps_min=P["hi"].copy(),
            eps_min_lower=P["lo"].copy(),
            converged=converged,
            sense=sense,
            pool=pool,
            pool_weights=pw,
            g=g,
            mix_rows=mix_rows,
            mix_weights=mix_w,
            problem=self,
        )

    def _solve_inf(self, vs, rho, tol, warm, max_rounds, k_add, rows_all=None, seed_pool=None):
        q, m = self.q, self.m
        vmin, vmax = float(vs.min()), float(vs.max())
        vrange = vmax - vmin
        atol = tol * max(vrange, 1e-300)
        jstar = int(np.argmin(vs))
        # global low-value representatives, one per cell, best first
        T = self.cells
        vpad = np.append(vs, np.inf)
        cell_arg = vpad[T].argmin(axis=1)
        cell_pts = T[np.arange(T.shape[0]), cell_arg]
        far = cell_pts[np.argsort(vs[cell_pts], kind="stable")]
        warm_pool = None
        if warm is not None and warm.pool.shape[0] == q and warm.problem.m == m:
            wp_ = warm.pool[:, 1:]
            wts = np.where(wp_ >= 0, warm.pool_weights[:, 1:], -1.0)
            o = np.argsort(-wts, axis=1, kind="stable")
            warm_pool = np.take_along_axis(wp_, o, axis=1)
            nz = max(int((wts > 0).sum(axis=1).max(initial=0)), 1)
            warm_pool = warm_pool[:, :nz]
            warm_pool = np.where(warm_pool < 0, jstar, warm_pool)
        if seed_pool is not None:
            warm_pool = (
                seed_pool
                if warm_pool is None
                else np.concatenate(
                    [_widen(seed_pool, seed_pool.shape[1], jstar), warm_pool], axis=1
                )
            )
        rows_all = np.arange(q) if rows_all is None else np.asarray(rows_all, dtype=np.intp)
        chunks = []
        for start in range(0, len(rows_all), self.chunk):
            rows = rows_all[start : start + self.chunk]
            chunks.append(
                self._solve_chunk(
                    rows, vs, rho, atol, vmin, vrange, jstar, far, warm_pool, max_rounds, k_add
                )
            )
        width = max([ch[3].shape[1] for ch in chunks] + [1])
        primal = np.full(q, np.nan)
        dual = np.full(q, np.nan)
        pool_out = np.full((q, width), -2, dtype=np.intp)
        pw_out = np.zeros((q, width))
        g_out = np.zeros((q, self.r))
        for rows, bp, bd, bpool, bw, bg in chunks:
            primal[rows] = bp
            dual[rows] = np.minimum(bd, bp)
            pool_out[rows, : bpool.shape[1]] = bpool
            pw_out[rows, : bw.shape[1]] = bw
            g_out[rows] = bg
        return primal, dual, pool_out, pw_out, g_out

    def _anchor_set(self, n_anchor: int, n_near: int = 6) -> tuple[np.ndarray, np.ndarray]:
        """Anchors by farthest-point sampling of the embeddings; nearest anchors per query."""
        key = (n_anchor, n_near)
        cache = getattr(self, "_anchor_cache", {})
        if key in cache:
            return cache[key]
        b = self.b
        q = self.q
        first = int(np.argmax(np.einsum("qr,qr->q", b, b)))
        chosen = [first]
        d2 = np.einsum("qr,qr->q", b - b[first], b - b[first])
        for _ in range(n_anchor - 1):
            j = int(np.argmax(d2))
            if d2[j] <= 0:
                break
            chosen.append(j)
            e = b - b[j]
            np.minimum(d2, np.einsum("qr,qr->q", e, e), out=d2)
        A = np.asarray(chosen, dtype=np.intp)
        bn = np.einsum("qr,qr->q", b, b)
        an = bn[A]
        k = min(n_near, len(A))
        near = np.empty((q, k), dtype=np.intp)
        for sl in range(0, q, 2048):
            dd = bn[sl : sl + 2048, None] + an[None, :] - 2.0 * b[sl : sl + 2048] @ b[A].T
            near[sl : sl + 2048] = np.argsort(dd, axis=1)[:, :k]
        cache[key] = (A, A[near])
        self._anchor_cache = cache
        return cache[key]

    def _solve_anchored(self, vs, rho, tol, warm, max_rounds, k_add, n_anchor):
        q, r = self.q, self.r
        F = self.F
        P = self._projection()
        vmin, vmax = float(vs.min()), float(vs.max())
        vrange = vmax - vmin
        atol = tol * max(vrange, 1e-300)
        ipm_tol = float(np.clip(1e-2 * tol, 1e-12, 1e-8))
        A, near = self._anchor_set(n_anchor)
        is_anchor = np.zeros(q, dtype=bool)
        is_anchor[A] = True
        primal, dual, pool, pw, g = self._solve_inf(
            vs, rho, tol, warm, max_rounds, k_add, rows_all=A
        )
        mix_rows = np.full((q, near.shape[1]), -1, dtype=np.intp)
        mix_w = np.zeros((q, near.shape[1] + 1))
        # the anchors' optimal distributions as aggregate columns
        Ua = np.zeros((q, r))
        sel = pool[A] >= 0
        Ua[A] = np.einsum("qs,qsr->qr", np.where(sel, pw[A], 0.0), F[np.where(sel, pool[A], 0)])
        Ua[A] += pw[A, :1] * P["u"][A]
        # shared dual candidates: the anchors' g at a few scales
        Ga = g[A]
        ts = np.array([0.5, 0.8, 1.0, 1.25, 2.0])
        HF = F @ Ga.T  # (m, n_a)
        Mt = np.stack([(vs[:, None] + t * HF).min(axis=0) for t in ts])  # (n_t, n_a)
        gn = np.sqrt(np.einsum("ar,ar->a", Ga, Ga))
        others = np.nonzero(~is_anchor)[0]
        vp_all = np.einsum("qs,qs->q", P["w"], vs[P["idx"]])
        for start in range(0, len(others), self.chunk):
            rows = others[start : start + self.chunk]
            bb, ro = self.b[rows], rho[rows]
            bg = bb @ Ga.T  # (n, n_a)
            cand = Mt[:, None, :] - ts[:, None, None] * (bg[None] + ro[None, :, None] * gn)
            d_shared = cand.reshape(-1, len(rows), len(A)).max(axis=(0, 2))
            # restricted problem over the nearest anchors' solutions
            nr = near[rows]
            G = np.concatenate([P["u"][rows][:, None, :], Ua[nr]], axis=1)
            cA = np.concatenate([vp_all[rows][:, None], primal[nr]], axis=1)
            w, gi = _restricted_ball(G, cA, bb, ro, P["u"][rows], vrange, ipm_tol)
            prim = np.einsum("qs,qs->q", cA, w)
            rmin = (gi @ F.T + vs[None, :]).min(axis=1)
            d_own = (
                rmin - np.einsum("qr,qr->q", bb, gi) - ro * np.sqrt(np.einsum("qr,qr->q", gi, gi))
            )
            use_own = d_own >= d_shared
            primal[rows] = np.minimum(prim, vp_all[rows])
            took_p = prim <= vp_all[rows]
            dual[rows] = np.maximum(np.maximum(d_own, d_shared), vmin)
            g[rows] = np.where(use_own[:, None], gi, 0.0)
            mix_rows[rows] = np.where(took_p[:, None], nr, -1)
            mix_w[rows] = np.where(took_p[:, None], w, np.eye(1, w.shape[1])[0])
            pool[rows] = -2
            pool[rows, 0] = -1
            pw[rows] = 0.0
        # refine what the anchors could not certify, seeded with the anchors' pools
        gap = primal - dual
        if _TRACE:
            _STATS["interp_gap"] = gap[others].copy()
        bad = np.nonzero((gap > atol) & ~is_anchor)[0]
        if bad.size:
            seed = np.full((q, pool.shape[1] * 2), -1, dtype=np.intp)
            nb = near[bad, :2]
            seed[bad] = np.concatenate([pool[nb[:, 0]], pool[nb[:, 1]]], axis=1)
            seed = np.where(seed < 0, int(np.argmin(vs)), seed)
            p2, d2, pool2, pw2, g2 = self._solve_inf(
                vs, rho, tol, None, max_rounds, k_add, rows_all=bad, seed_pool=seed
            )
            better_p = p2[bad] < primal[bad]
            width = max(pool.shape[1], pool2.shape[1])
            pool = _widen(pool, width, -2)
            pw = _widen(pw, width, 0.0)
            ib = bad[better_p]
            primal[ib] = p2[ib]
            pool[ib] = _widen(pool2[ib], width, -2)
            pw[ib] = _widen(pw2[ib], width, 0.0)
            mix_rows[ib] = -1
            better_d = d2[bad] > dual[bad]
            dual[bad[better_d]] = d2[bad[better_d]]
            g[bad[better_d]] = g2[bad[better_d]]
        return primal, np.minimum(dual, primal), pool, pw, g, mix_rows, mix_w

    def _solve_chunk(
        self, rows, vs, rho, atol, vmin, vrange, jstar, far, warm_pool, max_rounds, k_add
    ):
        m, s = self.m, self.pool_size
        F = self.F
        P = self._projection(rows=rows)
        n = len(rows)
        ipm_tol = float(np.clip(1e-2 * atol / max(vrange, 1e-300), 1e-12, 1e-8))
        b = self.b[rows]
        rr = rho[rows]
        up = P["u"][rows]
        vp = np.einsum("qs,qs->q", P["w"][rows], vs[P["idx"][rows]])
        # candidate pools: argmin v, warm pool, projection support, global low values
        pidx = np.take_along_axis(
            P["idx"][rows], np.argsort(-P["w"][rows], axis=1, kind="stable"), axis=1
        )
        parts = [np.full((n, 1), jstar, dtype=np.intp)]
        if warm_pool is not None:
            parts.append(warm_pool[rows])
        n_near = max(1, (s - 1) // 3)
        parts.append(pidx[:, :n_near])
        parts.append(np.broadcast_to(far[: s - 1], (n, min(s - 1, len(far)))))
        parts.append(pidx[:, n_near:])
        pool = _first_unique(np.concatenate(parts, axis=1), s - 1)
        if pool.shape[1] < s - 1:  # m < s - 1: pad with repeats
            pool = np.concatenate(
                [pool, np.repeat(pool[:, :1], s - 1 - pool.shape[1], axis=1)], axis=1
            )
        # the projection itself is feasible; argmin v is optimal if within the ball
        best_p = vp.copy()
        best_d = np.full(n, vmin)
        best_g = np.zeros((n, self.r))
        best_pool = np.concatenate([np.full((n, 1), -1, dtype=np.intp), pool], axis=1)
        best_w = np.zeros((n, s))
        best_w[:, 0] = 1.0
        e_star = F[jstar][None, :] - b
        trivial = np.einsum("qr,qr->q", e_star, e_star) <= rr * rr
        best_p[trivial] = vmin
        best_w[trivial] = 0.0
        best_w[trivial, 1] = 1.0
        best_pool[trivial, 1] = jstar
        open_ = np.nonzero(~trivial & (best_p - best_d > atol))[0]
        for _round in range(max_rounds):
            if open_.size == 0:
                break
            Pq = pool[open_]
            G = np.concatenate([up[open_][:, None, :], F[Pq]], axis=1)
            cA = np.concatenate([vp[open_][:, None], vs[Pq]], axis=1)
            bb, ro = b[open_], rr[open_]
            sw = G.shape[1]
            w, g = _restricted_ball(G, cA, bb, ro, up[open_], vrange, ipm_tol)
            prim = np.einsum("qs,qs->q", cA, w)
            # certificate and pricing over the whole support
            thr = (cA + np.einsum("qsr,qr->qs", G, g)).min(axis=1)
            thr = thr - 1e-12 * max(vrange, 1.0)
            rmin, cand = self._price(vs, g, thr, k_add)
            gnorm = np.sqrt(np.einsum("qr,qr->q", g, g))
            dv = rmin - np.einsum("qr,qr->q", bb, g) - ro * gnorm
            if _TRACE:
                _STATS["rounds"].append((len(open_), sw))
            better = prim < best_p[open_]
            ii = open_[better]
            best_pool = _widen(best_pool, sw, -2)
            best_w = _widen(best_w, sw, 0.0)
            best_p[ii] = prim[better]
            best_w[ii] = _widen(w[better], best_w.shape[1], 0.0)
            newbp = np.concatenate([np.full((len(ii), 1), -1, dtype=np.intp), Pq[better]], axis=1)
            best_pool[ii] = _widen(newbp, best_pool.shape[1], -2)
            gain = dv > best_d[open_]
            best_g[open_[gain]] = g[gain]
            best_d[open_] = np.maximum(best_d[open_], dv)
            done = best_p[open_] - best_d[open_] <= atol
            done |= np.all(cand < 0, axis=1)
            keep = ~done
            if np.any(keep):
                newp = _replace_slots(Pq[keep], w[keep, 1:], cand[keep], m, self.max_pool - 1)
                pool = _widen(pool, newp.shape[1], -1)
                pool = np.where(pool < 0, pool[:, :1], pool)
                pool[open_[keep]] = newp
            open_ = open_[keep]
        return rows, best_p, best_d, best_pool, best_w, best_g
