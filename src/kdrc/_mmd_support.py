"""Exact worst-case expectations over an MMD ball of distributions on a finite support.

Problem
-------
Support points ``z_1..z_m`` with kernel Gram ``K`` (or a low-rank factor ``F``
with ``K ≈ F Fᵀ``), CME weights ``β`` of a query (any real vector: it need not
sum to one and may have negative entries), the values ``v`` of a function on
the support and a radius ``ε >= 0``::

    inf (or sup)  wᵀv   s.t.  w ∈ Δ_m  (w >= 0, Σ w = 1),   ‖Fᵀ(w − β)‖ <= ε.

``‖Fᵀ(w − β)‖`` is the MMD between the distribution ``w`` on the support and the
(signed) embedding ``Σ β_i k(·, z_i)``.

Duality
-------
With ``b = Fᵀβ`` and ``u = Fᵀw`` the constraint is ``‖u − b‖ <= ε``.  Writing it
as ``max_{‖y‖<=1} yᵀ(u − b) <= ε`` and ``g = λ y`` gives the dual, an
unconstrained concave maximisation in ``r`` variables (the kernel-DRO dual of
Zhu et al. 2021, in the factor's coordinates)::

    inf_w wᵀv  >=  D(g) := min_j (v_j + F_j g) − bᵀg − ε ‖g‖      for every g ∈ R^r,

with equality at the optimum when the problem is feasible.  ``F g`` is the
witness function ``h = Σ_k g_k F_{:,k}`` evaluated on the support.  Any ``g``
therefore certifies a lower bound, and any feasible ``w`` an upper bound; both
are reported, with their gap.

Algorithm
---------
The optimal ``w`` is sparse (at most ``r + 1`` atoms, in practice tens): mass
near the ``β`` bump, shifted towards small ``v``, plus a little mass on the
global minimisers of ``v``.  Each query is solved by column generation:

1. a *restricted* problem on a pool of ``s`` candidate columns (support points
   plus one aggregate column: the projection ``w_p`` of ``β`` onto the simplex,
   which keeps the restricted problem feasible) is solved by a batched
   primal-dual interior-point method (Mehrotra predictor-corrector) in the
   pool's kernel coordinates: per query one ``s × s`` Newton system
   ``2λ K_AA + diag(z/w) + (λ/σ) ∇q ∇qᵀ``, all queries stacked in one
   ``numpy.linalg.solve``;
2. its multiplier ``λ`` of the ball constraint gives the dual point
   ``g = 2λ (u − b)``; one matrix product ``F g`` over all support points
   evaluates the exact certificate ``D(g)`` and the reduced costs
   ``v_j + F_j g``;
3. queries whose gap exceeds ``tol`` get the most negative reduced-cost points
   (at most one per *cell*: the support is partitioned by nearest pivot of the
   factor, so that near-duplicate points do not crowd the pool) in place of
   pool columns of zero weight, and are solved again.

A feasible primal point is enforced exactly at the end (clip to the simplex and,
if the ball is violated by round-off, mix with ``w_p`` along the segment).

Infeasibility
-------------
The set is empty when ``ε < ε_min(β) = min_{w∈Δ} ‖Fᵀ(w − β)‖`` (``β`` far from
every distribution on the support, e.g. CME weights summing to 0.5, or a query
far from the data).  A safety dynamic programme needs a number, and an empty
ambiguity set would make the robust infimum ``+∞``.  The default behaviour
(``on_infeasible="restore"``) is to solve at the smallest feasible radius,
``ε_used = ε̄_min (1 + restore_margin)``, where ``ε̄_min >= ε_min`` is the MMD of
the computed projection ``w_p``: the answer is the worst case over all
distributions on the support that are (within the margin) as close to the
embedding as any distribution can be.  It is continuous and monotone in ``ε``
(constant for ``ε <= ε_min``), lies in ``[min v, max v]``, and at ``ε = 0`` is
the value of ``v`` under the closest distributions on the support.  Such queries
are flagged (``restored``) and ``eps_used`` reports the radius.  The
alternatives are ``"nan"`` (values NaN for those queries) and ``"raise"``.

Low-rank factors
----------------
With a pivoted-Cholesky factor the residual ``R = K − F Fᵀ`` is positive
semidefinite with ``max_i R_ii <= tol``, so ``‖Fᵀx‖² <= xᵀKx <=
‖Fᵀx‖² + tol ‖x‖₁²``: the factor's ball contains the exact ball, and is contained
in the exact ball of radius ``sqrt(ε² + tol (1 + ‖β‖₁)²)``.  Solving with the
factor is conservative in both senses (the infimum is lower, the supremum
higher than with the exact ``K``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .errors import InputError, NumericalError, ShapeError

_TRACE = False
Sense = Literal["inf", "sup"]
OnInfeasible = Literal["restore", "nan", "raise"]

__all__ = [
    "SupportProblem",
    "SupportSolution",
    "pivoted_cholesky",
    "support_worst_case",
]


# ---------------------------------------------------------------------------
# Low-rank factor
# ---------------------------------------------------------------------------


def _kernel_diag(kernel, Z: np.ndarray) -> np.ndarray:
    diag = getattr(kernel, "diag", None)
    if callable(diag):
        return np.asarray(diag(Z), dtype=float).reshape(-1)
    return np.array([float(kernel.matrix(Z[i : i + 1], Z[i : i + 1])[0, 0]) for i in range(len(Z))])


def pivoted_cholesky(
    kernel, Z, tol: float = 1e-10, max_rank: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Low-rank factor ``K ≈ F Fᵀ`` of a kernel Gram matrix by pivoted Cholesky.

    Only the ``rank`` pivot columns ``kernel.matrix(Z, Z[[j]])`` are evaluated;
    the ``m × m`` Gram matrix is never formed.

    Parameters
    ----------
    kernel : Kernel
        Any object with ``matrix(X, Y)`` (and optionally ``diag(X)``).
    Z : (m, d) or (m,) array
        Support points.
    tol : float
        Stop when the largest residual diagonal entry ``(K − F Fᵀ)_ii`` is at most
        ``tol`` times the largest diagonal entry of ``K``.
    max_rank : int, optional
        Upper bound on the rank (default ``m``).

    Returns
    -------
    F : (m, r) array
        The factor; ``F[pivots]`` is lower triangular.  ``K − F Fᵀ`` is positive
        semidefinite with diagonal at most ``tol · max(diag K)``.
    pivots : (r,) int array
        The pivot indices, in the order chosen.

    Raises
    ------
    InputError
        If ``tol`` is negative or ``max_rank`` is not positive.
    """
    Z = np.asarray(Z, dtype=float)
    if Z.ndim == 1:
        Z = Z[:, None]
    if Z.ndim != 2:
        raise ShapeError(f"Z: expected a 2-D array (m, d), got shape {Z.shape}")
    if not np.isfinite(tol) or tol < 0:
        raise InputError(f"tol must be a finite number >= 0, got {tol!r}")
    m = Z.shape[0]
    max_rank = m if max_rank is None else int(max_rank)
    if max_rank < 1:
        raise InputError(f"max_rank must be >= 1, got {max_rank!r}")
    max_rank = min(max_rank, m)
    d = _kernel_diag(kernel, Z).copy()
    if d.shape != (m,) or not np.all(np.isfinite(d)):
        raise NumericalError("kernel diagonal is not finite")
    scale = float(d.max()) if m else 0.0
    F = np.zeros((m, max_rank))
    pivots: list[int] = []
    thresh = tol * scale
    for k in range(max_rank):
        j = int(np.argmax(d))
        if d[j] <= thresh or d[j] <= 0.0:
            break
        col = np.asarray(kernel.matrix(Z, Z[j : j + 1]), dtype=float).reshape(m)
        col -= F[:, :k] @ F[j, :k]
        piv = np.sqrt(d[j])
        col /= piv
        col[pivots] = 0.0  # exact zeros above the diagonal of F[pivots]
        F[:, k] = col
        pivots.append(j)
        d -= col * col
        d[j] = 0.0
        np.maximum(d, 0.0, out=d)
    r = len(pivots)
    return np.ascontiguousarray(F[:, :r]), np.asarray(pivots, dtype=np.intp)


def _factor_from_gram(K: np.ndarray) -> np.ndarray:
    """Factor ``F`` with ``F Fᵀ = K`` up to round-off (eigenvalues below 1e-14·max dropped)."""
    K = np.asarray(K, dtype=float)
    if K.ndim != 2 or K.shape[0] != K.shape[1]:
        raise ShapeError(f"K must be a square matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError("K contains non-finite values")
    Ks = 0.5 * (K + K.T)
    lam, V = np.linalg.eigh(Ks)
    top = max(float(lam[-1]), 0.0) if lam.size else 0.0
    if lam.size and lam[0] < -1e-8 * max(top, 1.0):
        raise InputError(f"K is not positive semidefinite (smallest eigenvalue {lam[0]:.3g})")
    keep = lam > 1e-14 * max(top, 1e-300)
    if not np.any(keep):
        return np.zeros((K.shape[0], 1))
    return np.ascontiguousarray(V[:, keep] * np.sqrt(lam[keep]))


# ---------------------------------------------------------------------------
# Batched interior-point method for the restricted problems
# ---------------------------------------------------------------------------


def _ipm(
    G: np.ndarray,
    c: np.ndarray | None,
    u0: np.ndarray,
    a: np.ndarray | None,
    *,
    w0: np.ndarray | None = None,
    maxit: int = 60,
    tol: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Solve a batch of small problems over the simplex by a primal-dual IPM.

    In ball mode ``w0`` should be a strictly feasible start (the slack of the
    ball starts at ``1 − q(w0)``); later iterates may violate the ball by the
    curvature of ``q`` (second order in the step), which vanishes at
    convergence.

    Each query stops at ``tol`` (on the largest of the relative dual residual,
    the primal residuals and the mean complementarity) or when that measure
    has not improved for four iterations; the best iterate is returned.

    With ``e = Gᵀw − u0`` and ``q(w) = ‖e‖² + 2 aᵀe``:

    * ball mode (``c`` given): ``min cᵀw  s.t.  w ∈ Δ_s,  q(w) <= 1``;
    * projection mode (``c=None``, ``a`` ignored): ``min ‖Gᵀw − u0‖²  s.t.  w ∈ Δ_s``.

    Writing the ball ``‖Gᵀw − b‖² <= ρ²`` about the projection ``u0 = u_p``
    with ``a = u_p − b`` and dividing by ``ρ² − ‖a‖²`` keeps the constraint
    well scaled even when ``ρ`` barely exceeds the smallest feasible radius
    ``‖a‖``.  Components of the gradients along ``1`` are absorbed by the
    multiplier of ``Σ w = 1`` (they would otherwise swamp the Newton matrix
    when ``b`` lies off the affine hull of the columns).

    ``G`` is (q, s, r), ``c`` (q, s), ``u0`` and ``a`` (q, r); the caller scales
    ``c`` to order one.

    Returns
    -------
    w : (q, s)   primal weights (interior, on the simplex up to round-off)
    lam : (q,)   multiplier of the ball (zeros in projection mode)
    nu : (q,)    multiplier of ``Σ w = 1`` (for the gradients projected on 1⊥)
    ok : (q,)    whether the stopping test was met
    """
    q, s, _ = G.shape
    ball = c is not None
    Kq = G @ G.transpose(0, 2, 1)
    w = np.full((q, s), 1.0 / s) if w0 is None else np.array(w0, dtype=float)
    z = np.ones((q, s))
    nu = np.zeros(q)
    lam = np.ones(q) if ball else np.zeros(q)
    if not ball:
        c = np.zeros((q, s))
        a = np.zeros_like(u0)
        kap = 1.0
    else:
        kap = 0.0

    def _qfun(Gx, ux, ax, wx):
        ex = np.einsum("qsr,qs->qr", Gx, wx) - ux
        return np.einsum("qr,qr->q", ex, ex + 2.0 * ax)

    sig = np.maximum(1.0 - _qfun(G, u0, a, w), 1e-12) if ball else np.ones(q)
    n_comp = s + (1 if ball else 0)
    act = np.arange(q)
    eye = np.eye(s, dtype=bool)
    best = np.full(q, np.inf)
    stall = np.zeros(q, dtype=np.intp)
    bw, blam, bnu = w.copy(), lam.copy(), nu.copy()

    def _step(x, dx):
        neg = dx < 0
        ratio = np.where(neg, -x / np.where(neg, dx, -1.0), np.inf)
        return ratio.min(axis=-1) if ratio.ndim > 1 else ratio

    for _ in range(maxit):
        if act.size == 0:
            break
        Ga, ua, aa, ca, Ka = G[act], u0[act], a[act], c[act], Kq[act]
        wa, za, nua, lama, siga = w[act], z[act], nu[act], lam[act], sig[act]
        e = np.einsum("qsr,qs->qr", Ga, wa) - ua
        qv = np.einsum("qr,qr->q", e, e + 2.0 * aa)
        gq = 2.0 * np.einsum("qsr,qr->qs", Ga, e + aa)
        gmean = gq.mean(axis=1)
        gq -= gmean[:, None]
        coef = kap + lama
        r_d = ca + coef[:, None] * gq - za - nua[:, None]
        r_e = wa.sum(axis=1) - 1.0
        comp = np.einsum("qs,qs->q", wa, za)
        if ball:
            r_q = qv + siga - 1.0
            comp = comp + lama * siga
        else:
            r_q = np.zeros_like(qv)
        mu = comp / n_comp
        scale_d = 1.0 + np.abs(ca).max(axis=1) + coef * np.abs(gq).max(axis=1)
        merit = np.maximum.reduce(
            [np.abs(r_d).max(axis=1) / scale_d, np.abs(r_e), np.abs(r_q), mu]
        )
        # keep the best iterate: past its attainable accuracy the Newton
        # systems lose precision and the multipliers may wander
        improved = merit < best[act]
        ia = act[improved]
        best[ia] = merit[improved]
        bw[ia], blam[ia], bnu[ia] = wa[improved], lama[improved], nua[improved]
        stall[act] = np.where(improved, 0, stall[act] + 1)
        conv = (merit <= tol) | ((stall[act] >= 4) & (best[act] <= 1e-6))
        if np.any(conv):
            keep = ~conv
            act = act[keep]
            if act.size == 0:
                break
            Ka = Ka[keep]
            wa, za, nua, lama, siga = wa[keep], za[keep], nua[keep], lama[keep], siga[keep]
            gq, gmean, coef = gq[keep], gmean[keep], coef[keep]
            r_d, r_e, r_q, mu = r_d[keep], r_e[keep], r_q[keep], mu[keep]
        # exact ∇qᵀdw = gqᵀdw − gmean r_e, since 1ᵀdw = −r_e
        r_q2 = r_q - gmean * r_e
        M = (2.0 * coef)[:, None, None] * Ka
        M[:, eye] += np.minimum(za / wa, 1e200)
        if ball:
            M += (lama / siga)[:, None, None] * gq[:, :, None] * gq[:, None, :]
        M[:, eye] += 1e-14 * (1.0 + np.abs(M[:, eye]).max(axis=1))[:, None]

        def _solve(rc, rl, M=M, wa=wa, za=za, gq=gq, lama=lama, siga=siga, r_d=r_d, r_e=r_e, r_q2=r_q2):
            rhs = -r_d + rc / wa
            if ball:
                rhs = rhs - gq * ((rl + lama * r_q2) / siga)[:, None]
            sol = _batched_solve(M, np.stack([rhs, np.ones_like(rhs)], axis=2))
            x, y = sol[:, :, 0], sol[:, :, 1]
            dnu = (-r_e - x.sum(axis=1)) / y.sum(axis=1)
            dw = x + dnu[:, None] * y
            dz = (rc - za * dw) / wa
            if ball:
                dsig = -r_q2 - np.einsum("qs,qs->q", gq, dw)
                dlam = (rl - lama * dsig) / siga
            else:
                dsig = np.zeros_like(siga)
                dlam = np.zeros_like(lama)
            return dw, dz, dnu, dlam, dsig

        def _alpha(dw, dz, dlam, dsig, wa=wa, za=za, lama=lama, siga=siga):
            al = np.minimum(_step(wa, dw), _step(za, dz))
            if ball:
                al = np.minimum(al, np.minimum(_step(lama, dlam), _step(siga, dsig)))
            return al

        # predictor
        rc = -wa * za
        rl = -lama * siga if ball else np.zeros_like(lama)
        dw, dz, dnu, dlam, dsig = _solve(rc, rl)
        a_aff = np.minimum(1.0, _alpha(dw, dz, dlam, dsig))
        comp_aff = np.einsum("qs,qs->q", wa + a_aff[:, None] * dw, za + a_aff[:, None] * dz)
        if ball:
            comp_aff = comp_aff + (lama + a_aff * dlam) * (siga + a_aff * dsig)
        mu_aff = np.maximum(comp_aff, 0.0) / n_comp
        cen = np.clip((mu_aff / np.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
        # corrector
        rc = cen[:, None] * mu[:, None] - wa * za - dw * dz
        rl = cen * mu - lama * siga - dlam * dsig if ball else np.zeros_like(lama)
        dw, dz, dnu, dlam, dsig = _solve(rc, rl)
        al = np.minimum(1.0, 0.99 * _alpha(dw, dz, dlam, dsig))
        w[act] = wa + al[:, None] * dw
        z[act] = za + al[:, None] * dz
        nu[act] = nua + al * dnu
        if ball:
            lam[act] = lama + al * dlam
            sig[act] = siga + al * dsig
    return bw, blam, bnu, best <= tol


def _barrier_ball(
    G: np.ndarray,
    c: np.ndarray,
    u0: np.ndarray,
    a: np.ndarray,
    w0: np.ndarray,
    *,
    gap_tol: float = 1e-10,
    maxit: int = 80,
    mu_t: float = 12.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched primal log-barrier method for ``min cᵀw  s.t.  w ∈ Δ_s,  q(w) <= 1``.

    ``q(w) = ‖e‖² + 2 aᵀe`` with ``e = Gᵀw − u0`` (see :func:`_ipm` for why the
    ball is written about the projection).  Newton steps on
    ``t cᵀw − Σ log w_j − log(1 − q(w))`` restricted to ``Σ w = 1``, with a
    backtracking line search that keeps every iterate strictly feasible; ``t``
    grows by ``mu_t`` once a query is centred, until ``(s + 1) / t <= gap_tol``
    (``c`` is scaled to ``[0, 1]`` by the caller, so this is the gap of the
    restricted problem).  ``w0`` must be strictly feasible.

    Returns
    -------
    w : (q, s)   final iterates (strictly feasible)
    lam : (q,)   ball multipliers ``1 / (t (1 − q(w)))`` (the central-path estimate)
    t : (q,)     final barrier parameters
    """
    q, s, _ = G.shape
    K2 = 2.0 * (G @ G.transpose(0, 2, 1))
    w = np.array(w0, dtype=float)
    t = np.full(q, (s + 1.0))
    t_end = (s + 1.0) / gap_tol
    act = np.arange(q)
    eye = np.eye(s, dtype=bool)

    def _parts(Gx, ux, ax, wx):
        ex = np.einsum("qsr,qs->qr", Gx, wx) - ux
        return ex, np.einsum("qr,qr->q", ex, ex + 2.0 * ax)

    def _f(tx, cx, wx, qx):
        with np.errstate(invalid="ignore", divide="ignore"):
            return tx * np.einsum("qs,qs->q", cx, wx) - np.log(wx).sum(axis=1) - np.log1p(-qx)

    for _ in range(maxit):
        if act.size == 0:
            break
        Ga, ua, aa, ca, Ka = G[act], u0[act], a[act], c[act], K2[act]
        wa, ta = w[act], t[act]
        e, qv = _parts(Ga, ua, aa, wa)
        sb = 1.0 - qv
        gq = 2.0 * np.einsum("qsr,qr->qs", Ga, e + aa)
        gq -= gq.mean(axis=1, keepdims=True)
        grad = ta[:, None] * ca - 1.0 / wa + gq / sb[:, None]
        grad -= grad.mean(axis=1, keepdims=True)
        H = Ka / sb[:, None, None]
        H += gq[:, :, None] * gq[:, None, :] / (sb * sb)[:, None, None]
        H[:, eye] += 1.0 / (wa * wa)
        H[:, eye] += 1e-14 * (1.0 + np.abs(H[:, eye]).max(axis=1))[:, None]
        sol = _batched_solve(H, np.stack([-grad, np.ones_like(grad)], axis=2))
        x, y = sol[:, :, 0], sol[:, :, 1]
        dw = x - (x.sum(axis=1) / y.sum(axis=1))[:, None] * y
        dec = -np.einsum("qs,qs->q", grad, dw)
        centred = dec <= 1e-8
        # line search: positivity, the ball, and Armijo on the barrier function
        neg = dw < 0
        amax = np.where(neg, -wa / np.where(neg, dw, -1.0), np.inf).min(axis=1)
        al = np.minimum(1.0, 0.99 * amax)
        f0 = _f(ta, ca, wa, qv)
        moving = ~centred
        for _bt in range(40):
            wn = wa + al[:, None] * dw
            _, qn = _parts(Ga, ua, aa, wn)
            ok = (qn < 1.0) & np.all(wn > 0, axis=1)
            fn = np.where(ok, _f(ta, ca, np.where(wn > 0, wn, 1.0), np.minimum(qn, 0.5)), np.inf)
            ok &= fn <= f0 - 0.25 * al * dec
            redo = moving & ~ok
            if not np.any(redo):
                break
            al = np.where(redo, 0.5 * al, al)
        else:
            al = np.where(moving & ~ok, 0.0, al)
        al = np.where(centred, 0.0, al)
        w[act] = wa + al[:, None] * dw
        # centred (or stuck) queries move along the central path
        stuck = moving & (al == 0.0)
        grow = centred | stuck
        done = grow & (ta >= t_end)
        t[act] = np.where(grow & ~done, ta * mu_t, ta)
        act = act[~done]
    e, qv = _parts(G, u0, a, w)
    lam = 1.0 / (t * np.maximum(1.0 - qv, 1e-300))
    return w, lam, t


def _batched_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``numpy.linalg.solve`` on a stack, falling back to least squares on singular members."""
    try:
        return np.linalg.solve(A, B)
    except np.linalg.LinAlgError:
        out = np.empty(B.shape)
        for i in range(A.shape[0]):
            try:
                out[i] = np.linalg.solve(A[i], B[i])
            except np.linalg.LinAlgError:
                out[i] = np.linalg.lstsq(A[i], B[i], rcond=None)[0]
        return out


def _polish_projection(G: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Refine simplex least-squares solutions on their support (exact KKT solve).

    Returns the refined weights where they stay nonnegative and do not increase
    the objective, else the input weights.
    """
    q, s, _ = G.shape
    supp = w > 1e-9 * w.max(axis=1, keepdims=True)
    K = G @ G.transpose(0, 2, 1)
    Gb = np.einsum("qsr,qr->qs", G, b)
    A = np.zeros((q, s + 1, s + 1))
    A[:, :s, :s] = np.where(supp[:, :, None] & supp[:, None, :], 2.0 * K, 0.0)
    idx = np.arange(s)
    A[:, idx, idx] += np.where(supp, 1e-13 * (1.0 + np.abs(K[:, idx, idx])), 1.0)
    A[:, :s, s] = np.where(supp, -1.0, 0.0)
    A[:, s, :s] = np.where(supp, 1.0, 0.0)
    rhs = np.zeros((q, s + 1))
    rhs[:, :s] = np.where(supp, 2.0 * Gb, 0.0)
    rhs[:, s] = 1.0
    sol = _batched_solve(A, rhs[:, :, None])[:, :s, 0]
    sol = np.where(supp, sol, 0.0)
    good = np.all(np.isfinite(sol), axis=1) & np.all(sol >= 0.0, axis=1)
    sol = np.where(good[:, None], sol, w)
    sol = np.maximum(sol, 0.0)
    sol /= sol.sum(axis=1, keepdims=True)

    def obj(x):
        e = np.einsum("qsr,qs->qr", G, x) - b
        return np.einsum("qr,qr->q", e, e)

    better = obj(sol) <= obj(w)
    return np.where(better[:, None], sol, w)


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SupportSolution:
    """Certified solutions of a batch of worst-case problems on a finite support.

    For ``sense="inf"``: ``dual <= optimum <= primal``; for ``sense="sup"``:
    ``primal <= optimum <= dual``.  ``values`` is the *conservative* side, the
    dual bound (a lower bound of an infimum, an upper bound of a supremum),
    clipped to ``[min v, max v]``.

    Attributes
    ----------
    values : (q,) array
        Certified conservative bound on the optimum.
    primal : (q,) array
        Objective at a feasible distribution ``w`` (see :meth:`weights`).
    dual : (q,) array
        Dual bound ``D(g)`` (for ``sup``: ``-D`` of the negated problem).
    gap : (q,) array
        ``|primal − dual|``.
    eps_used : (q,) array
        Radius of the ball actually solved (``> eps`` where restored).
    restored : (q,) bool array
        True where ``eps`` was below the smallest feasible radius (or could not
        be certified feasible) and the radius was raised to ``eps_used``.
    eps_min : (q,) array
        MMD of the computed projection of the embedding onto the distributions
        on the support: an upper bound on the smallest feasible radius.
    eps_min_lower : (q,) array
        A certified lower bound on the smallest feasible radius.
    converged : (q,) bool array
        ``gap <= tol · max(1, max v − min v)``.
    sense : {"inf", "sup"}
    pool : (q, s) int array
        Support indices of the pool columns (column 0 is the projection, ``-1``).
    pool_weights : (q, s) array
        Weights of the pool columns in the primal solution.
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
    sense: str
    pool: np.ndarray
    pool_weights: np.ndarray
    problem: SupportProblem = field(repr=False)

    def weights(self, rows=None) -> np.ndarray:
        """Dense primal distributions ``w`` (rows of a (q, m) array; or the selected rows)."""
        rows = np.arange(self.pool.shape[0]) if rows is None else np.atleast_1d(rows)
        return self.problem._dense_weights(self.pool[rows], self.pool_weights[rows], rows)


# ---------------------------------------------------------------------------
# The problem
# ---------------------------------------------------------------------------


def _as_factor(K, factor, m: int) -> np.ndarray:
    if (K is None) == (factor is None):
        raise InputError("give exactly one of K (Gram matrix) and factor (K ≈ F Fᵀ)")
    if factor is not None:
        F = np.asarray(factor, dtype=float)
        if F.ndim != 2:
            raise ShapeError(f"factor must be a 2-D array (m, r), got shape {F.shape}")
        if not np.all(np.isfinite(F)):
            raise InputError("factor contains non-finite values")
    else:
        F = _factor_from_gram(K)
    if F.shape[0] != m:
        raise ShapeError(f"the kernel factor has {F.shape[0]} rows, beta has {m} columns")
    return np.ascontiguousarray(F)


def _cells(F: np.ndarray, n_cells: int) -> np.ndarray:
    """Partition of the support into cells (nearest of ``n_cells`` spread-out points).

    Returns a (n_cells', L) table of point indices padded with ``m``.
    """
    m, r = F.shape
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


def _replace_slots(pool: np.ndarray, weights: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Put the valid candidates (``>= 0``, not already pooled) in the lowest-weight slots."""
    pool = pool.copy()
    inpool = (cand[:, :, None] == pool[:, None, :]).any(axis=2)
    valid = (cand >= 0) & ~inpool
    # compact valid candidates to the front of each row
    o = np.argsort(~valid, axis=1, kind="stable")
    cand = np.take_along_axis(cand, o, axis=1)
    valid = np.take_along_axis(valid, o, axis=1)
    k = min(cand.shape[1], pool.shape[1])
    slots = np.argsort(weights, axis=1, kind="stable")[:, :k]
    rows = np.arange(pool.shape[0])
    for i in range(k):
        ok = valid[:, i]
        pool[rows[ok], slots[ok, i]] = cand[ok, i]
    return pool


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
        Columns per restricted problem (one is the projection).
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
        self.chunk = max(1, int(chunk))
        if not np.isfinite(restore_margin) or restore_margin < 0:
            raise InputError(f"restore_margin must be >= 0, got {restore_margin!r}")
        self.restore_margin = float(restore_margin)
        self.b = B @ self.F
        self.beta_sum = B.sum(axis=1)
        self.beta_l1 = np.abs(B).sum(axis=1)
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
        P = self._projection()
        out = np.zeros((len(rows), self.m))
        for i, row in enumerate(rows):
            np.add.at(out[i], pool[i, 1:], pw[i, 1:])
            np.add.at(out[i], P["idx"][row], pw[i, 0] * P["w"][row])
        return out

    # -- projection onto the distributions on the support ------------------

    def _projection(self, max_rounds: int = 12) -> dict:
        """Closest distributions on the support to each embedding (cached)."""
        if self._proj is not None:
            return self._proj
        q, m, r = self.q, self.m, self.r
        sp = min(self.pool_size, m)
        F = self.F
        idx_all = np.zeros((q, sp), dtype=np.intp)
        w_all = np.zeros((q, sp))
        up_all = np.zeros((q, r))
        hi_all = np.zeros(q)
        lo_all = np.zeros(q)
        for start in range(0, q, self.chunk):
            rows = np.arange(start, min(start + self.chunk, q))
            b = self.b[rows]
            c = b @ F.T
            if sp < m:
                pool = np.argpartition(-c, sp - 1, axis=1)[:, :sp]
            else:
                pool = np.broadcast_to(np.arange(m), (len(rows), m)).copy()
            best_d = np.full(len(rows), np.inf)
            best_lo = np.zeros(len(rows))
            best_pool = pool.copy()
            best_w = np.full((len(rows), sp), 1.0 / sp)
            best_u = np.zeros((len(rows), r))
            open_ = np.arange(len(rows))
            for _ in range(max_rounds):
                if open_.size == 0:
                    break
                P = pool[open_]
                G = F[P]
                bb = b[open_]
                e0 = G.mean(axis=1) - bb
                s0 = np.sqrt(np.maximum(np.einsum("qr,qr->q", e0, e0), 1e-300))
                w, _, _, _ = _ipm(G / s0[:, None, None], None, bb / s0[:, None], None, tol=1e-12)
                w = np.maximum(w, 0.0)
                w /= w.sum(axis=1, keepdims=True)
                w = _polish_projection(G, bb, w)
                u = np.einsum("qsr,qs->qr", G, w)
                e = bb - u
                dist = np.sqrt(np.einsum("qr,qr->q", e, e))
                safe = np.where(dist > 0, dist, 1.0)
                d = e / safe[:, None]
                pooled = np.einsum("qsr,qr->qs", G, d).max(axis=1)
                rmin, cand = self._price(None, -d, -pooled - 1e-13, 8)
                lo = np.where(dist > 0, np.einsum("qr,qr->q", bb, d) + rmin, 0.0)
                gap_p = np.where(dist > 0, -rmin - np.einsum("qr,qr->q", u, d), 0.0)
                improve = dist < best_d[open_]
                ii = open_[improve]
                best_d[ii] = dist[improve]
                best_pool[ii] = P[improve]
                best_w[ii] = w[improve]
                best_u[ii] = u[improve]
                best_lo[open_] = np.maximum(best_lo[open_], lo)
                done = (gap_p <= 1e-10 * np.maximum(dist, 1e-12)) | np.all(cand < 0, axis=1)
                done |= best_d[open_] - best_lo[open_] <= 1e-12
                keep = ~done
                pool[open_[keep]] = _replace_slots(P[keep], w[keep], cand[keep])
                open_ = open_[keep]
            idx_all[rows] = best_pool
            w_all[rows] = best_w
            up_all[rows] = best_u
            hi_all[rows] = best_d
            lo_all[rows] = np.minimum(best_lo, best_d)
        self._proj = {"idx": idx_all, "w": w_all, "u": up_all, "hi": hi_all, "lo": lo_all}
        return self._proj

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
        max_rounds: int = 10,
        k_add: int = 8,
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

        Returns
        -------
        SupportSolution
        """
        if sense not in ("inf", "sup"):
            raise InputError(f"sense must be 'inf' or 'sup', got {sense!r}")
        if on_infeasible not in ("restore", "nan", "raise"):
            raise InputError(
                f"on_infeasible must be 'restore', 'nan' or 'raise', got {on_infeasible!r}"
            )
        if not np.isfinite(tol) or tol <= 0:
            raise InputError(f"tol must be a finite number > 0, got {tol!r}")
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape != (self.m,):
            raise ShapeError(f"v must have {self.m} entries (one per support point), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise InputError("v contains non-finite values")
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
        rho = np.where(
            restored, P["hi"] * (1.0 + self.restore_margin) + 1e-12, eps_arr
        )
        rho = np.maximum(rho, 1e-12)
        vs = v if sense == "inf" else -v
        out = self._solve_inf(vs, rho, tol, warm, max_rounds, k_add)
        primal, dual, pool, pw = out
        vmin, vmax = float(vs.min()), float(vs.max())
        gap = np.maximum(primal - dual, 0.0)
        converged = gap <= tol * max(vmax - vmin, 1e-300)
        values = np.clip(dual, vmin, vmax)
        if sense == "sup":
            primal, dual, values = -primal, -dual, -values
        if on_infeasible == "nan":
            values = np.where(restored, np.nan, values)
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
            problem=self,
        )

    def _solve_inf(self, vs, rho, tol, warm, max_rounds, k_add):
        q, m, s = self.q, self.m, self.pool_size
        F = self.F
        P = self._projection()
        vmin, vmax = float(vs.min()), float(vs.max())
        vrange = vmax - vmin
        atol = tol * max(vrange, 1e-300)
        vp_all = np.einsum("qs,qs->q", P["w"], vs[P["idx"]])
        jstar = int(np.argmin(vs))
        # global low-value representatives, one per cell, best first
        T = self.cells
        vpad = np.append(vs, np.inf)
        cell_arg = vpad[T].argmin(axis=1)
        cell_pts = T[np.arange(T.shape[0]), cell_arg]
        far = cell_pts[np.argsort(vs[cell_pts], kind="stable")]
        primal = np.empty(q)
        dual = np.empty(q)
        pool_out = np.full((q, s), -1, dtype=np.intp)
        pw_out = np.zeros((q, s))
        warm_pool = None
        if warm is not None and warm.pool.shape[0] == q and warm.problem.m == m:
            wp_ = warm.pool[:, 1:]
            o = np.argsort(-warm.pool_weights[:, 1:], axis=1, kind="stable")
            warm_pool = np.take_along_axis(wp_, o, axis=1)
        for start in range(0, q, self.chunk):
            rows = np.arange(start, min(start + self.chunk, q))
            n = len(rows)
            b = self.b[rows]
            rr = rho[rows]
            up = P["u"][rows]
            vp = vp_all[rows]
            # candidate pools: warm pool, projection support, global low values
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
            best_p = np.full(n, np.inf)
            best_d = np.full(n, -np.inf)
            best_pool = np.concatenate([np.full((n, 1), -1, dtype=np.intp), pool], axis=1)
            best_w = np.zeros((n, s))
            best_w[:, 0] = 1.0
            # the projection itself is feasible; argmin v is optimal if within the ball
            best_p[:] = vp
            best_d[:] = vmin
            e_star = F[jstar][None, :] - b
            trivial = np.einsum("qr,qr->q", e_star, e_star) <= rr * rr
            best_p[trivial] = vmin
            best_w[trivial] = 0.0
            best_w[trivial, 1] = 1.0
            best_pool[trivial, 1] = jstar
            open_ = np.nonzero(~trivial & (best_p - best_d > atol))[0]
            for _ in range(max_rounds):
                if open_.size == 0:
                    break
                Pq = pool[open_]
                G = np.concatenate([up[open_][:, None, :], F[Pq]], axis=1)
                cA = np.concatenate([vp[open_][:, None], vs[Pq]], axis=1)
                bb, ro = b[open_], rr[open_]
                cmin = cA.min(axis=1)
                crange = np.maximum(cA.max(axis=1) - cmin, 1e-12 * max(vrange, 1e-300))
                cs = (cA - cmin[:, None]) / crange[:, None]
                # the ball about the projection: ‖u − u_p‖² + 2 aᵀ(u − u_p) <= ρ² − ‖a‖²
                a_p = up[open_] - bb
                R2 = np.maximum(ro**2 - np.einsum("qr,qr->q", a_p, a_p), 1e-300)
                sR = np.sqrt(R2)
                Gs, us, as_ = G / sR[:, None, None], up[open_] / sR[:, None], a_p / sR[:, None]
                # strictly feasible start: mostly the projection (column 0, q = 0)
                e_u = Gs.mean(axis=1) - us
                q_u = np.einsum("qr,qr->q", e_u, e_u + 2.0 * as_)
                delta = np.clip(0.5 / np.maximum(q_u, 1e-300), 1e-12, 0.5)
                w0 = np.repeat((delta / s)[:, None], s, axis=1)
                w0[:, 0] += 1.0 - delta
                w, lam, _, _ = _ipm(Gs, cs, us, as_, w0=w0)
                u_ipm = np.einsum("qsr,qs->qr", G, w)
                g = (crange * 2.0 * lam / R2)[:, None] * (u_ipm - bb)
                # exact feasibility of the primal point
                w = np.maximum(w, 0.0)
                w /= w.sum(axis=1, keepdims=True)
                e = np.einsum("qsr,qs->qr", G, w) - bb
                e0 = up[open_] - bb
                theta = _mix_into_ball(e, e0, ro)
                w = (1.0 - theta)[:, None] * w
                w[:, 0] += theta
                prim = np.einsum("qs,qs->q", cA, w)
                # certificate and pricing over the whole support
                thr = (cA + np.einsum("qsr,qr->qs", G, g)).min(axis=1)
                thr = thr - 1e-12 * max(vrange, 1.0)
                rmin, cand = self._price(vs, g, thr, k_add)
                gnorm = np.sqrt(np.einsum("qr,qr->q", g, g))
                dv = rmin - np.einsum("qr,qr->q", bb, g) - ro * gnorm
                if _TRACE:
                    print("lam_orig", crange * lam / R2, "u-b", np.linalg.norm(u_ipm - bb, axis=1), "rho", ro, "crange", crange, "cmin", cmin)
                    print("round", _, "prim", prim, "dual", dv, "ncand", (cand >= 0).sum(1), "lam", lam, "thr", thr, "rmin", rmin)
                better = prim < best_p[open_]
                ii = open_[better]
                best_p[ii] = prim[better]
                best_w[ii] = w[better]
                best_pool[ii, 1:] = Pq[better]
                best_pool[ii, 0] = -1
                best_d[open_] = np.maximum(best_d[open_], dv)
                done = best_p[open_] - best_d[open_] <= atol
                done |= np.all(cand < 0, axis=1)
                keep = ~done
                pool[open_[keep]] = _replace_slots(Pq[keep], w[keep, 1:], cand[keep])
                open_ = open_[keep]
            primal[rows] = best_p
            dual[rows] = np.minimum(best_d, best_p)
            pool_out[rows] = best_pool
            pw_out[rows] = best_w
        return primal, dual, pool_out, pw_out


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


def support_worst_case(
    v,
    beta,
    eps,
    *,
    K=None,
    factor=None,
    sense: Sense = "inf",
    tol: float = 1e-6,
    warm: SupportSolution | None = None,
    on_infeasible: OnInfeasible = "restore",
    pool_size: int = 32,
) -> SupportSolution:
    """Worst-case expectation of ``v`` over an MMD ball of distributions on a finite support.

    Solves, for each query ``i``, ``inf`` (or ``sup``) of ``wᵀv`` over
    distributions ``w`` on the support with ``‖Fᵀ(w − β_i)‖ <= eps``, with
    certified primal and dual bounds (see :mod:`kdrc._mmd_support`).

    Parameters
    ----------
    v : (m,) array
        Function values on the support.
    beta : (q, m) or (m,) array
        CME weights of the queries.
    eps : float or (q,) array
        Radius (>= 0).
    K : (m, m) array, optional
        Gram matrix of the support (exact; small ``m``).
    factor : (m, r) array, optional
        Low-rank factor ``K ≈ F Fᵀ`` (e.g. :func:`pivoted_cholesky`).
    sense : {"inf", "sup"}
    tol : float
        Target certified gap, relative to ``max v − min v``.
    warm : SupportSolution, optional
        Previous solution on the same support; when its problem has the same
        factor and embeddings, the cached projections are reused too.
    on_infeasible : {"restore", "nan", "raise"}
        See the module docstring; ``"restore"`` solves at the smallest feasible radius.
    pool_size : int
        Columns per restricted problem.

    Returns
    -------
    SupportSolution
    """
    prob = None
    if warm is not None:
        wp = warm.problem
        B = np.asarray(beta, dtype=float)
        B = B[None, :] if B.ndim == 1 else B
        same_f = factor is not None and (
            factor is wp.F or (np.shape(factor) == wp.F.shape and np.array_equal(factor, wp.F))
        )
        if same_f and B.shape == (wp.q, wp.m) and np.array_equal(B @ wp.F, wp.b):
            prob = wp
    if prob is None:
        prob = SupportProblem(beta, K=K, factor=factor, pool_size=pool_size)
    return prob.solve(v, eps, sense=sense, tol=tol, warm=warm, on_infeasible=on_infeasible)
