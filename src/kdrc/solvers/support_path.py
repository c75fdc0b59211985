"""Worst cases over the exact support ball for a whole family of queries, certified from anchors.

A dynamic programme asks for the worst case of the same values ``v`` at every
support point and output point: thousands of queries whose embeddings
``c(x) = Fᵀβ(x)`` lie along a smooth path as the query state ``x`` moves.
:class:`SupportPath` solves only a few *anchor* queries exactly (the column
generation of :class:`kdrc.solvers.mmd_support.SupportProblem`) and certifies every
other query from its two neighbouring anchors along the path.

Certificates
------------
For any dual point ``g`` the bound ``D_q(g) = min_j (v_j + F_j g) − c_qᵀg −
ρ_q ‖g‖`` is a valid lower bound of query ``q``'s infimum.  Between anchors
``A`` and ``B`` the interpolated points ``g_t = (1 − t) g_A + t g_B`` share the
expensive part, ``h(g_t) = min_j (v_j + F_j g_t)`` (one matrix product per
``t`` for the whole interval), and cost ``O(r)`` per query.  Because the
infimum is a convex function of the embedding (its dual is a maximum of affine
functions of ``c``), and the optimal ``g`` moves smoothly along the path
between changes of the active atoms, the interpolated bound is within
``O(h²)`` of the optimum for anchors ``h`` apart.

The other bound is a feasible distribution: ``w_t = (1 − t) w_A + t w_B`` is a
distribution on the support, and its embedding misses the query's ball by
``O(h²)``; mixing it with the query's projection (its closest distribution on
the support, strictly inside the ball) along the segment ``(1 − s) w_t + s w_p``
with the smallest feasible ``s`` (a quadratic in ``s``) gives a feasible point.
Where that is not good enough, ``w_t`` is first corrected onto the ball by a
small change on the anchors' atoms (:meth:`SupportPath._corrected`).
The projections are certified the same way (interpolated projections bound the
smallest feasible radius from above, interpolated unit directions from below).

Refinement
----------
Queries whose certified gap exceeds ``tol`` split their interval: the worst
query becomes an anchor (all new anchors of a round are solved in one batch,
warm-started from the previous stage's solution, as anchors persist from one
call to the next, or from their neighbours' pools).  After ``max_rounds`` the
remaining queries are solved exactly.  Every reported bound is therefore a
certificate; only the work depends on how smooth the path is.  The order of
the queries only affects the speed: sorted states in one dimension, the
leading principal direction of the embeddings otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from kdrc.core.errors import InputError, ShapeError
from kdrc.solvers._colgen import _widen
from kdrc.solvers._support_records import _check_solve_args, _conservative
from kdrc.solvers.mmd_support import RADIUS_FLOOR, SupportProblem

__all__ = ["PathSolution", "SupportPath"]

#: Entries below this are flushed to zero before dense solves (avoids subnormal arithmetic).
_TINY = 1e-30
#: Anchors are solved to this fraction of ``tol``; the rest is left to the interpolation.
_ANCHOR_TOL = 0.25
#: Relative damping of the corrected points' affine-scaled systems.
_DAMP = 1e-4


@dataclass
class _Warm:
    """What :meth:`SupportProblem._solve_inf` reads from a previous solution."""

    pool: np.ndarray
    pool_weights: np.ndarray
    problem: SupportProblem


@dataclass
class PathSolution:
    """Certified worst cases of every query of a :class:`SupportPath`.

    ``dual <= optimum <= primal`` for ``sense="inf"`` (reversed for ``"sup"``);
    ``values`` is the conservative side (the dual bound) clipped to the range of
    ``v``.  ``anchor`` marks the queries solved exactly; the others are
    certified from their neighbouring anchors.
    """

    values: np.ndarray
    primal: np.ndarray
    dual: np.ndarray
    gap: np.ndarray
    eps_used: np.ndarray
    restored: np.ndarray
    eps_min: np.ndarray
    eps_min_lower: np.ndarray
    converged: np.ndarray
    anchor: np.ndarray
    sense: str
    rounds: int
    exact_solves: int


def _path_order(C: np.ndarray, states: np.ndarray | None) -> np.ndarray:
    """Queries ordered along a path: sorted 1-D states, else the leading principal direction."""
    if states is not None:
        S = np.asarray(states, dtype=float).reshape(C.shape[0], -1)
        if S.shape[1] == 1:
            return np.argsort(S[:, 0], kind="stable")
        X = S - S.mean(axis=0)
    else:
        X = C - C.mean(axis=0)
    if X.shape[0] < 2 or not np.any(X):
        return np.arange(C.shape[0])
    _, _, vt = np.linalg.svd(X[:: max(1, X.shape[0] // 2000)], full_matrices=False)
    return np.argsort(X @ vt[0], kind="stable")


class SupportPath:
    """All queries of one action on one support, certified from a few anchors.

    Parameters
    ----------
    beta : (q, m) array
        CME weights of the queries over the support points.
    factor : (m, r) array
        Support factor, ``K ≈ F Fᵀ``.
    states : (q, d) array, optional
        Query states, used only to order the queries along a path.
    n_init : int
        Anchors of the first call, spread evenly along the path.
    thetas : int
        Interpolation points per interval (both anchors included).
    projection_tol : float
        Relative accuracy of the smallest feasible radius where it decides the
        radius (restored queries).
    max_rounds : int
        Refinement rounds before the remaining queries are solved exactly.
    restore_margin : float
        As in :class:`SupportProblem`.
    """

    def __init__(
        self,
        beta,
        *,
        factor,
        states=None,
        n_init: int = 64,
        thetas: int = 9,
        projection_tol: float = 1e-3,
        max_rounds: int = 8,
        restore_margin: float = 1e-3,
    ) -> None:
        self.problem = SupportProblem(beta, factor=factor, restore_margin=restore_margin)
        P = self.problem
        q = P.q
        if int(n_init) < 2:
            raise InputError(f"n_init must be >= 2, got {n_init!r}")
        if int(thetas) < 2:
            raise InputError(f"thetas must be >= 2, got {thetas!r}")
        if states is not None and np.asarray(states).size % max(q, 1):
            raise ShapeError(f"states must have one row per query ({q}), got {np.shape(states)}")
        self.order = _path_order(P.b, states)
        self.pos = np.empty(q, dtype=np.intp)
        self.pos[self.order] = np.arange(q)
        self.thetas = np.linspace(0.0, 1.0, int(thetas))
        self.projection_tol = float(projection_tol)
        self.max_rounds = int(max_rounds)
        anchor = np.zeros(q, dtype=bool)
        spread = np.linspace(0, q - 1, min(int(n_init), q)).round().astype(np.intp)
        anchor[self.order[np.unique(spread)]] = True
        anchor[np.asarray(list(P._simplex_rows), dtype=np.intp)] = True
        self.anchor = anchor
        self._pool = np.full((q, 1), -2, dtype=np.intp)
        self._pw = np.zeros((q, 1))
        # projections of every query: (left row, right row, t) of the interpolation
        self._prep = (np.arange(q), np.arange(q), np.zeros(q))
        self._phi = np.full(q, np.inf)
        self._plo = np.zeros(q)
        self._rho: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}  # by eps.tobytes()
        self._atoms: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    # -- intervals ---------------------------------------------------------

    def _neighbours(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the nearest anchors before and after each row along the path."""
        apos = np.sort(self.pos[self.anchor])
        p = self.pos[rows]
        k = np.searchsorted(apos, p, side="right")
        left = apos[np.clip(k - 1, 0, len(apos) - 1)]
        right = apos[np.clip(k, 0, len(apos) - 1)]
        right = np.where(k >= len(apos), left, right)
        left = np.where(k == 0, right, left)
        return self.order[left], self.order[right]

    def _intervals(self, rows: np.ndarray):
        """Group rows by interval: (unique (left, right) pairs, inverse index)."""
        L, R = self._neighbours(rows)
        pairs, inv = np.unique(np.stack([L, R], axis=1), axis=0, return_inverse=True)
        return pairs, inv.reshape(-1)

    # -- projections -------------------------------------------------------

    def _project(self, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Radii and restored flags for ``eps`` (cached): ``ρ = max(ε, ε̄_min (1 + margin))``."""
        P = self.problem
        key = np.broadcast_to(np.asarray(eps, dtype=float), (P.q,)).copy()
        h = key.tobytes()
        if h in self._rho:
            return self._rho[h]
        for _ in range(self.max_rounds + 1):
            A = np.nonzero(self.anchor)[0]
            Pr = P._projection(rows=A)
            self._phi[A] = Pr["hi"][A]
            self._plo[A] = Pr["lo"][A]
            rows = np.nonzero(~self.anchor)[0]
            if rows.size:
                self._interpolate_projection(rows, Pr)
            bad = (key < self._phi) & (self._phi - self._plo > self.projection_tol * self._phi)
            bad &= ~self.anchor
            if not np.any(bad):
                break
            self._add_anchors(np.nonzero(bad)[0], self._phi - self._plo)
        else:  # what is left is computed exactly
            A = np.nonzero(bad)[0]
            self.anchor[A] = True
            Pr = P._projection(rows=A)
            self._phi[A] = Pr["hi"][A]
            self._plo[A] = Pr["lo"][A]
        L, R, t = self._prep
        A = np.nonzero(self.anchor)[0]
        L[A], R[A], t[A] = A, A, 0.0
        restored = key < self._phi
        rho = np.where(restored, self._phi * (1.0 + P.restore_margin), key)
        rho = np.maximum(rho, self._phi + RADIUS_FLOOR)
        self._rho[h] = (rho, restored)
        return rho, restored

    def _interpolate_projection(self, rows: np.ndarray, Pr: dict) -> None:
        """Upper and lower bounds on the smallest feasible radius from the neighbouring anchors."""
        P = self.problem
        F, b = P.F, P.b
        L, R = self._neighbours(rows)
        uL, uR, c = Pr["u"][L], Pr["u"][R], b[rows]
        d = uR - uL
        dd = np.einsum("qr,qr->q", d, d)
        t = np.where(dd > 0, np.einsum("qr,qr->q", c - uL, d) / np.where(dd > 0, dd, 1.0), 0.0)
        t = np.clip(t, 0.0, 1.0)
        e = uL + t[:, None] * d - c
        hi = np.sqrt(np.einsum("qr,qr->q", e, e))
        pl, pr, pt = self._prep
        better = hi < self._phi[rows]
        rb = rows[better]
        self._phi[rb] = hi[better]
        pl[rb], pr[rb], pt[rb] = L[better], R[better], t[better]
        # lower bounds: interpolated unit directions d = (b − u) / ‖b − u‖ of the anchors
        pairs, inv = self._intervals(rows)
        dirs = b - Pr["u"]
        nrm = np.sqrt(np.einsum("qr,qr->q", dirs, dirs))
        dirs = dirs / np.where(nrm > 0, nrm, 1.0)[:, None]
        T = self.thetas
        Dk = (1.0 - T)[None, :, None] * dirs[pairs[:, 0]][:, None, :] + T[None, :, None] * dirs[
            pairs[:, 1]
        ][:, None, :]
        Dn = np.sqrt(np.einsum("ktr,ktr->kt", Dk, Dk))
        Dk = Dk / np.where(Dn > 0, Dn, 1.0)[:, :, None]
        M = _blocked_extreme(F, Dk.reshape(-1, F.shape[1]), None, "max").reshape(Dk.shape[:2])
        lo = (np.einsum("qr,qtr->qt", c, Dk[inv]) - M[inv]).max(axis=1)
        self._plo[rows] = np.maximum(self._plo[rows], np.maximum(lo, 0.0))

    def _add_anchors(self, bad_rows: np.ndarray, score: np.ndarray) -> int:
        """Split the intervals holding ``bad_rows`` at their worst row."""
        _, inv = self._intervals(bad_rows)
        o = np.lexsort((-score[bad_rows], inv))  # by interval, worst first (stable)
        first = np.ones(o.size, dtype=bool)
        first[1:] = inv[o][1:] != inv[o][:-1]
        new = np.unique(bad_rows[o][first])
        new = new[~self.anchor[new]]
        self.anchor[new] = True
        return int(new.size)

    # -- the worst case ----------------------------------------------------

    def solve(
        self,
        v,
        eps: float,
        *,
        sense: str = "inf",
        tol: float = 1e-4,
        on_infeasible: str = "restore",
    ) -> PathSolution:
        """Certified worst cases of ``v`` over the support balls of every query.

        Parameters
        ----------
        v : (m,) array
            Values on the support points.
        eps : float or (q,) array
            Radius (>= 0).
        sense : {"inf", "sup"}
        tol : float
            Target certified gap, relative to ``max v − min v``.
        on_infeasible : {"restore", "nan", "raise"}
            As in :meth:`SupportProblem.solve`.

        Returns
        -------
        PathSolution
        """
        P = self.problem
        q, m = P.q, P.m
        v = _check_solve_args(v, m, sense, on_infeasible, tol)
        try:
            eps = np.broadcast_to(np.asarray(eps, dtype=float), (q,)).copy()
        except ValueError:
            raise ShapeError(  # noqa: B904 - the shape is the whole story
                f"eps must be a number or have {q} entries, got {np.shape(eps)}"
            )
        if not np.all(np.isfinite(eps)) or np.any(eps < 0):
            raise InputError("eps must be finite and >= 0")
        rho, restored = self._project(eps)
        if on_infeasible == "raise" and np.any(eps < self._plo):
            i = int(np.argmax(eps < self._plo))
            raise InputError(
                f"query {i}: no distribution on the support lies within eps={eps[i]:.6g} "
                f"of the embedding (smallest feasible radius >= {self._plo[i]:.6g})"
            )
        vs = v if sense == "inf" else -v
        vmin, vmax = float(vs.min()), float(vs.max())
        atol = tol * max(vmax - vmin, 1e-300)
        primal = np.full(q, np.inf)
        dual = np.full(q, -np.inf)
        g = np.zeros((q, P.r))
        U = np.zeros((q, P.r))
        solved = np.zeros(q, dtype=bool)
        exact = 0
        rounds = 0
        todo = np.nonzero(self.anchor)[0]
        for rounds in range(1, self.max_rounds + 2):
            if todo.size:
                exact += todo.size
                self._solve_exact(todo, vs, rho, _ANCHOR_TOL * tol, primal, dual, g, U)
                solved[todo] = True
            rows = np.nonzero(~self.anchor)[0]
            if rows.size == 0:
                break
            self._certify(rows, vs, rho, primal, dual, g, U, atol)
            gap = primal - dual
            bad = rows[gap[rows] > atol]
            if bad.size == 0:
                break
            if rounds > self.max_rounds:
                todo = bad
                self.anchor[bad] = True
            else:
                before = int(self.anchor.sum())
                self._add_anchors(bad, gap)
                todo = np.nonzero(self.anchor & ~solved)[0]
                if int(self.anchor.sum()) == before:
                    todo = bad
                    self.anchor[bad] = True
        dual = np.minimum(dual, primal)
        gap = np.maximum(primal - dual, 0.0)
        values, primal, dual = _conservative(
            primal, dual, vmin, vmax, sense, restored, on_infeasible
        )
        return PathSolution(
            values=values,
            primal=primal,
            dual=dual,
            gap=gap,
            eps_used=rho.copy(),
            restored=restored.copy(),
            eps_min=self._phi.copy(),
            eps_min_lower=np.minimum(self._plo, self._phi),
            converged=gap <= atol,
            anchor=self.anchor.copy(),
            sense=sense,
            rounds=rounds,
            exact_solves=exact,
        )

    def _solve_exact(self, rows, vs, rho, tol, primal, dual, g, U) -> None:
        """Column generation at ``rows``, warm-started from the last solution or the neighbours."""
        P = self.problem
        warm = _Warm(self._pool, self._pw, P)
        fresh = rows[np.all(self._pool[rows] < 0, axis=1)]
        seed = None
        if fresh.size:
            L, R = self._neighbours_excluding(fresh)
            w = self._pool.shape[1]
            seed = np.full((P.q, 2 * w), -1, dtype=np.intp)
            seed[fresh] = np.concatenate([self._pool[L], self._pool[R]], axis=1)
            seed = np.where(seed < 0, int(np.argmin(vs)), seed)
        with threadpool_limits(1):  # batches of small dense systems: one thread is faster here
            p, d, pool, pw, gg = P._solve_inf(
                vs, rho, tol, warm, 12, 16, rows_all=rows, seed_pool=seed
            )
        primal[rows] = p[rows]
        dual[rows] = np.minimum(d[rows], p[rows])
        g[rows] = gg[rows]
        width = max(self._pool.shape[1], pool.shape[1])
        self._pool = _widen(self._pool, width, -2)
        self._pw = _widen(self._pw, width, 0.0)
        self._pool[rows] = _widen(pool[rows], width, -2)
        self._pw[rows] = _widen(pw[rows], width, 0.0)
        # embeddings and atoms of the primal distributions
        Pr = P._projection(rows=rows)
        pr, wr = pool[rows], pw[rows]
        sel = pr >= 0
        U[rows] = np.einsum("qs,qsr->qr", np.where(sel, wr, 0.0), P.F[np.where(sel, pr, 0)])
        w0 = np.where(pr[:, 0] == -1, wr[:, 0], 0.0)
        U[rows] += w0[:, None] * Pr["u"][rows]
        for i, row in enumerate(rows):
            keep = sel[i] & (wr[i] > 0)
            idx = np.concatenate([pr[i, keep], Pr["idx"][row]])
            wts = np.concatenate([wr[i, keep], w0[i] * Pr["w"][row]])
            pos = wts > 0
            self._atoms[int(row)] = (idx[pos], wts[pos])

    def _neighbours_excluding(self, rows):
        """Nearest solved anchors (not ``rows`` themselves) on either side."""
        saved = self.anchor[rows].copy()
        self.anchor[rows] = False
        try:
            if not np.any(self.anchor):
                return rows, rows
            return self._neighbours(rows)
        finally:
            self.anchor[rows] = saved

    def _certify(self, rows, vs, rho, primal, dual, g, U, atol: float) -> None:
        """Bounds at non-anchor ``rows`` from the neighbouring anchors (kept if better)."""
        P = self.problem
        F, c = P.F, P.b[rows]
        pairs, inv = self._intervals(rows)
        T = self.thetas
        gL, gR = g[pairs[:, 0]], g[pairs[:, 1]]
        Gk = (1.0 - T)[None, :, None] * gL[:, None, :] + T[None, :, None] * gR[:, None, :]
        H = _blocked_extreme(F, Gk.reshape(-1, P.r), vs, "min").reshape(Gk.shape[:2])
        Gn = np.sqrt(np.einsum("ktr,ktr->kt", Gk, Gk))
        ro = rho[rows]
        D = (H[inv] - np.einsum("qr,qtr->qt", c, Gk[inv]) - ro[:, None] * Gn[inv]).max(axis=1)
        dual[rows] = np.maximum(dual[rows], np.maximum(D, float(vs.min())))
        # feasible points: interpolated anchor solutions mixed with the projection
        pl, pr_, pt = self._prep
        Lp, Rp, tp = pl[rows], pr_[rows], pt[rows]
        Pr = P._projection(rows=np.unique(np.concatenate([pairs.ravel(), Lp, Rp])))
        up = (1.0 - tp)[:, None] * Pr["u"][Lp] + tp[:, None] * Pr["u"][Rp]
        vp_anchor = _sparse_dot(Pr["idx"], Pr["w"], vs)
        vp = (1.0 - tp) * vp_anchor[Lp] + tp * vp_anchor[Rp]
        ep = up - c  # (n, r), ‖ep‖ < ρ
        target = ro * (1.0 - 1e-9)
        L, R = pairs[inv, 0], pairs[inv, 1]
        et = (1.0 - T)[None, :, None] * (U[L] - c)[:, None, :] + T[None, :, None] * (U[R] - c)[
            :, None, :
        ]
        Vt = (1.0 - T)[None, :] * primal[L][:, None] + T[None, :] * primal[R][:, None]
        nT = len(T)
        prim = _mix_value(
            et.reshape(-1, P.r),
            Vt.ravel(),
            np.repeat(ep, nT, axis=0),
            np.repeat(vp, nT),
            np.repeat(target, nT),
        )
        prim = prim.reshape(-1, nT).min(axis=1)
        inside = np.einsum("qr,qr->q", ep, ep) < target**2
        # the minimiser of v alone, where it lies in the ball
        jstar = int(np.argmin(vs))
        e_star = F[jstar][None, :] - c
        triv = np.einsum("qr,qr->q", e_star, e_star) <= target**2
        prim = np.where(triv, float(vs.min()), prim)
        prim = np.where(inside, np.minimum(prim, vp), prim)
        prim = np.minimum(primal[rows], prim)
        # the corrected points only where the cheap ones leave the gap above tol
        open_ = np.nonzero(prim - dual[rows] > atol)[0]
        if open_.size:
            sub = rows[open_]
            p2, i2 = np.unique(pairs[inv[open_]], axis=0, return_inverse=True)
            fix = self._corrected(
                sub, p2, i2.reshape(-1), vs, target[open_], ep[open_], vp[open_], U
            )
            prim[open_] = np.minimum(prim[open_], fix)
        primal[rows] = prim

    def _corrected(self, rows, pairs, inv, vs, target, ep, vp, U) -> np.ndarray:
        """Feasible points from the anchors' atoms, corrected onto the query's ball.

        For a query between anchors ``A`` and ``B`` with ``c_q`` nearest to
        ``(1 − t) c_A + t c_B``: ``w_t = (1 − t) w_A + t w_B`` plus a change
        ``Δw = w_t ⊙ Mᵀy`` on their atoms (affine scaling, so small atoms move
        little; ``M = [F_Sᵀ; 1ᵀ]`` keeps the total mass) that moves the
        embedding's residual either onto ``ρ`` times the anchors' interpolated
        residual direction or radially onto the ball.  ``M diag(w_t) Mᵀ`` is
        ``(1 − t) K_A + t K_B`` from two per-interval products; it is damped (a
        correction the atoms could only make with huge weights is not wanted)
        and solved at every ``t`` from one generalised eigendecomposition of
        the pencil per interval; each step is cut back to keep ``w >= 0`` and, if that
        leaves it outside the ball, mixed with the projection.  The best
        feasible value is returned (``inf`` where none is found).
        """
        out = np.full(len(rows), np.inf)
        with threadpool_limits(1):  # small dense solves: waking BLAS threads costs more
            self._corrected_loop(rows, pairs, inv, vs, target, ep, vp, U, out)
        return out

    def _corrected_loop(self, rows, pairs, inv, vs, target, ep, vp, U, out) -> None:
        P = self.problem
        F, b, r = P.F, P.b, P.r
        order = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[order], np.arange(len(pairs) + 1))
        for k in range(len(pairs)):
            mem = order[bounds[k] : bounds[k + 1]]
            if mem.size == 0:
                continue
            A, B = int(pairs[k, 0]), int(pairs[k, 1])
            iA, wA = self._atoms[A]
            iB, wB = self._atoms[B]
            S, invS = np.unique(np.concatenate([iA, iB]), return_inverse=True)
            wa = np.zeros(S.size)
            wb = np.zeros(S.size)
            np.add.at(wa, invS[: iA.size], wA)
            np.add.at(wb, invS[iA.size :], wB)
            FS = F[S]
            FS[np.abs(FS) < _TINY] = 0.0
            cq = b[rows[mem]]
            dc = b[B] - b[A]
            dd = float(dc @ dc)
            t = np.clip((cq - b[A]) @ dc / dd, 0.0, 1.0) if dd > 0 else np.zeros(mem.size)
            wt = (1.0 - t)[:, None] * wa[None, :] + t[:, None] * wb[None, :]
            et = wt @ FS - cq
            dirs = (1.0 - t)[:, None] * (U[A] - b[A])[None, :] + t[:, None] * (U[B] - b[B])[None, :]
            dn = np.sqrt(np.einsum("qr,qr->q", dirs, dirs))
            dirs = np.where(dn[:, None] > 0, dirs / np.where(dn > 0, dn, 1.0)[:, None], 0.0)
            tgt = target[mem]
            # candidate residual changes: onto ρ times the anchors' interpolated direction,
            # and the radial shrink of the residual onto the ball
            en = np.sqrt(np.einsum("qr,qr->q", et, et))
            shrink = np.minimum(tgt / np.where(en > 0, en, 1.0), 1.0) - 1.0
            deltas = (tgt[:, None] * dirs - et, shrink[:, None] * et)
            # affine scaling by w_t: K(t) = M diag(w_t) Mᵀ = (1 − t) K_A + t K_B, damped
            # (a correction the atoms can only make with huge weights is not wanted).
            # One generalised eigendecomposition of the damped pencil per interval,
            # VᵀK_A'V = I and VᵀK_B'V = Λ, gives K(t)⁻¹ = V ((1 − t) I + tΛ)⁻¹ Vᵀ at every t.
            M = np.vstack([FS.T, np.ones((1, S.size))])  # (r + 1, s)
            KA = (M * wa[None, :]) @ M.T
            KB = (M * wb[None, :]) @ M.T
            KA[np.abs(KA) < _TINY] = 0.0  # subnormal products would slow the solve 50-fold
            KB[np.abs(KB) < _TINY] = 0.0
            scale = max(float(np.trace(KA) + np.trace(KB)) / (2 * (r + 1)), 1e-300)
            diag = np.arange(r + 1)
            KA[diag, diag] += _DAMP * scale
            KB[diag, diag] += _DAMP * scale
            best = np.full(mem.size, np.inf)
            rhs = np.stack(
                [np.concatenate([d, np.zeros((mem.size, 1))], axis=1) for d in deltas], axis=2
            )  # (n, r + 1, 2)
            rhs[np.abs(rhs) < _TINY] = 0.0
            try:
                lam, V = scipy.linalg.eigh(KB, KA, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                lam = None
            if lam is not None:
                n1, nc = rhs.shape[1], rhs.shape[2]
                Z = (V.T @ rhs.transpose(1, 0, 2).reshape(n1, -1)).reshape(n1, -1, nc)
                Z /= ((1.0 - t)[None, :] + lam[:, None] * t[None, :])[:, :, None]
                Y = (V @ Z.reshape(n1, -1)).reshape(n1, -1, nc).transpose(1, 0, 2)
                for c in range(rhs.shape[2]):
                    dw = wt * (Y[:, :, c] @ M)  # (n, s)
                    ratio = np.where(dw < 0, wt / np.where(dw < 0, -dw, 1.0), np.inf)
                    alpha = np.minimum(1.0, ratio.min(axis=1))
                    w2 = wt + alpha[:, None] * dw
                    e2 = w2 @ FS - cq
                    val = np.maximum(w2, 0.0) @ vs[S]
                    best = np.minimum(best, _mix_value(e2, val, ep[mem], vp[mem], tgt))
            val0 = wt @ vs[S]
            best = np.minimum(best, _mix_value(et, val0, ep[mem], vp[mem], tgt))
            out[mem] = best


def _mix_value(e, val, ep, vp, target) -> np.ndarray:
    """Objective of the feasible mix ``(1 − s) w + s w_p`` with the smallest ``s``.

    ``e`` and ``ep`` are the residuals (embedding minus centre) of ``w`` and of the
    projection ``w_p`` (objective values ``val`` and ``vp``); ``inf`` where even
    the projection is not strictly inside the ball of radius ``target``.
    """
    dlt = ep - e
    a = np.einsum("qr,qr->q", dlt, dlt)
    bq = np.einsum("qr,qr->q", e, dlt)
    c0 = np.einsum("qr,qr->q", e, e) - target**2
    denom = -bq + np.sqrt(np.maximum(bq * bq - a * c0, 0.0))
    s = np.where(c0 <= 0, 0.0, c0 / np.where(denom > 0, denom, 1.0))
    inside = np.einsum("qr,qr->q", ep, ep) < target**2
    ok = (c0 <= 0) | (inside & (denom > 0) & (s <= 1.0))
    return np.where(ok, (1.0 - s) * val + s * vp, np.inf)


def _sparse_dot(idx: np.ndarray, w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``Σ_k w[i, k] v[idx[i, k]]`` for each row ``i``."""
    return np.einsum("qk,qk->q", w, v[idx])


def _blocked_extreme(F, G, v, kind: str, block: int = 256) -> np.ndarray:
    """``min_j (v_j + F_j g)`` (or ``max_j F_j g``) for each row ``g`` of ``G``, in blocks."""
    out = np.empty(G.shape[0])
    for s in range(0, G.shape[0], block):
        S = G[s : s + block] @ F.T
        if v is not None:
            S += v[None, :]
        out[s : s + block] = S.min(axis=1) if kind == "min" else S.max(axis=1)
    return out
