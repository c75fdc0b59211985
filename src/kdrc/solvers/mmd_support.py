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
An optimal ``w`` has at most ``r + 1`` atoms (tens to ~150 for the TCL):
mass near the ``β`` bump shifted towards small ``v``, plus a little mass on
far minimisers of ``v``.  Each query is solved by column generation:

1. a *restricted* problem on a pool of columns (support points plus one
   aggregate column, the projection ``w_p`` of ``β`` onto the distributions on
   the support, which keeps it feasible) is reduced to a cone programme of
   the pool's size: with ``D = F_pool − u_p`` and ``a = u_p − b``,
   ``‖u − b‖ = ‖Dᵀw + a‖`` and a QR factorisation ``Dᵀ = QR`` leaves
   ``‖R w + Qᵀa‖ <= sqrt(ε² − ‖a_⊥‖²)``.  It is solved by a batched
   primal-dual interior-point method for the nonnegative orthant × one
   second-order cone (Mehrotra predictor-corrector, Nesterov-Todd scaling;
   per iteration and query one ``s × s`` SPD system, whose Cholesky factor
   serves both the predictor and the corrector);
2. its cone multiplier gives the dual point ``g`` (plus the optimal multiple of
   ``a_⊥``); one matrix product ``F g`` over all support points evaluates the
   exact certificate ``D(g)`` and the reduced costs ``v_j + F_j g``;
3. queries whose gap exceeds ``tol`` receive the most negative reduced-cost
   points (at most one per *cell*: the support is partitioned by nearest
   farthest-point centre in the RKHS, so near-duplicate points do not crowd the
   pool), first in columns of negligible weight, then by widening the pool
   (up to ``max_pool``), and are solved again.

A feasible primal point is enforced exactly at the end (clip to the simplex
and, if round-off left it outside the ball, mix with ``w_p`` along the
segment).  The projections ``w_p`` (a simplex least-squares problem per query,
solved by column generation with a batched QP interior-point method) are
computed once per :class:`SupportProblem` and reused by every ``solve``.

``solve(anchors=N)`` certifies most queries from ``N`` anchor queries (see
:meth:`SupportProblem.solve`); it trades column generation for one shared
matrix product per anchor and a tiny cone programme per query.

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
alternatives are ``"nan"`` (values NaN for those queries) and ``"raise"``
(raised only when infeasibility is certified, ``ε < eps_min_lower``).

Every radius is at least ``ε̄_min + RADIUS_FLOOR`` (``1e-7``): thinner balls have
no room for an interior-point method.  This enlarges the set (conservative in
both senses) by at most ``1e-7`` in MMD.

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
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs

from kdrc.core.errors import InputError, ShapeError
from kdrc.kernels.lowrank import pivoted_cholesky  # re-exported: the support factor

#: Diagnostics (benchmarks): IPM iterations, and with ``_TRACE`` per-round pool sizes.
_TRACE = False
#: Smallest radius solved (a numerical floor: thinner balls defeat the IPM).
RADIUS_FLOOR = 1e-7
_STATS: dict = {"ipm_iters": 0, "ipm_calls": 0, "rounds": []}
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


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Stacked ``A_i x_i`` (BLAS matmul; ``einsum`` would not use it)."""
    return (A @ x[:, :, None])[:, :, 0]


def _mtv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Stacked ``A_iᵀ x_i``."""
    return (x[:, None, :] @ A)[:, 0, :]


def _simplex_lsq(
    G: np.ndarray, u0: np.ndarray, *, maxit: int = 60, tol: float = 1e-12
) -> np.ndarray:
    """Batched primal-dual IPM for ``min ‖Gᵀw − u0‖²  s.t.  w ∈ Δ_s``.

    Mehrotra predictor-corrector on the convex QP; per iteration one stacked
    ``s × s`` Cholesky factor of ``2 G Gᵀ + diag(z/w)``, used by both steps.
    Components of the gradient along ``1`` are absorbed by the multiplier of
    ``Σ w = 1`` (they would otherwise swamp the Newton matrix when ``u0`` lies
    off the affine hull of the columns).  Each query stops at ``tol`` or when
    it stalls; the best iterate is returned.  ``G`` is (q, s, r), ``u0`` (q, r), scaled by the
    caller so that the objective at the uniform weights is about one.
    """
    q, s, _ = G.shape
    K2 = 2.0 * (G @ G.transpose(0, 2, 1))
    w = np.full((q, s), 1.0 / s)
    z = np.ones((q, s))
    nu = np.zeros(q)
    act = np.arange(q)
    best = np.full(q, np.inf)
    stall = np.zeros(q, dtype=np.intp)
    bw = w.copy()

    def _step(x, dx):
        neg = dx < 0
        return np.where(neg, -x / np.where(neg, dx, -1.0), np.inf).min(axis=-1)

    for _it in range(maxit):
        if act.size == 0:
            break
        Ga, ua, Ka = G[act], u0[act], K2[act]
        wa, za, nua = w[act], z[act], nu[act]
        e = _mtv(Ga, wa) - ua
        gq = 2.0 * _mv(Ga, e)
        gq -= gq.mean(axis=1, keepdims=True)
        r_d = gq - za - nua[:, None]
        r_e = wa.sum(axis=1) - 1.0
        mu = np.einsum("qs,qs->q", wa, za) / s
        scale_d = 1.0 + np.abs(gq).max(axis=1)
        merit = np.maximum.reduce([np.abs(r_d).max(axis=1) / scale_d, np.abs(r_e), mu])
        improved = merit < best[act]
        best[act[improved]] = merit[improved]
        bw[act[improved]] = wa[improved]
        stall[act] = np.where(improved, 0, stall[act] + 1)
        stop = (merit <= tol) | ((stall[act] >= 4) & (best[act] <= 1e-6))
        if np.any(stop):
            keep = ~stop
            act = act[keep]
            if act.size == 0:
                break
            Ka, wa, za, nua = Ka[keep], wa[keep], za[keep], nua[keep]
            r_d, r_e, mu = r_d[keep], r_e[keep], mu[keep]
        M = Ka.copy()
        Md = M.reshape(len(act), -1)[:, :: s + 1]  # view of the diagonals
        Md += np.minimum(za / wa, 1e200)
        Md += 1e-14 * (1.0 + np.abs(Md).max(axis=1))[:, None]

        sysm = _SPDSystem(M)  # one factor for the predictor and the corrector

        def _solve(rc, sysm=sysm, wa=wa, za=za, r_d=r_d, r_e=r_e):
            rhs = -r_d + rc / wa
            x, y = sysm.solve(rhs)
            dnu = (-r_e - x.sum(axis=1)) / y.sum(axis=1)
            dw = x + dnu[:, None] * y
            dz = (rc - za * dw) / wa
            return dw, dz, dnu

        dw, dz, dnu = _solve(-wa * za)
        a_aff = np.minimum(1.0, np.minimum(_step(wa, dw), _step(za, dz)))
        mu_aff = (
            np.maximum(
                np.einsum("qs,qs->q", wa + a_aff[:, None] * dw, za + a_aff[:, None] * dz), 0.0
            )
            / s
        )
        cen = np.clip((mu_aff / np.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
        dw, dz, dnu = _solve(cen[:, None] * mu[:, None] - wa * za - dw * dz)
        al = np.minimum(1.0, 0.99 * np.minimum(_step(wa, dw), _step(za, dz)))
        w[act] = wa + al[:, None] * dw
        z[act] = za + al[:, None] * dz
        nu[act] = nua + al * dnu
    return bw


def _soc_scaling(s: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nesterov-Todd scaling of a batch of second-order-cone pairs.

    Returns ``beta`` (q,) and ``v`` (q, k+1) with ``W = beta (2 v vᵀ − J)``,
    ``W⁻¹ = (2 Jv (Jv)ᵀ − J) / beta`` and ``W z = W⁻¹ s``.
    """
    sJs = np.maximum(s[:, 0] ** 2 - np.einsum("qi,qi->q", s[:, 1:], s[:, 1:]), 1e-300)
    zJz = np.maximum(z[:, 0] ** 2 - np.einsum("qi,qi->q", z[:, 1:], z[:, 1:]), 1e-300)
    beta = (sJs / zJz) ** 0.25
    sn = s / np.sqrt(sJs)[:, None]
    zn = z / np.sqrt(zJz)[:, None]
    gam = np.sqrt(np.maximum((1.0 + np.einsum("qi,qi->q", sn, zn)) / 2.0, 1e-300))
    Jz = zn.copy()
    Jz[:, 1:] *= -1.0
    wbar = (sn + Jz) / (2.0 * gam)[:, None]
    v = wbar.copy()
    v[:, 0] += 1.0
    v /= np.sqrt(2.0 * (wbar[:, 0] + 1.0))[:, None]
    return beta, v


def _jmul(x: np.ndarray) -> np.ndarray:
    """``J x`` with ``J = diag(1, −1, …, −1)``."""
    out = x.copy()
    out[:, 1:] *= -1.0
    return out


def _w_apply(beta, v, x):
    return beta[:, None] * (2.0 * v * np.einsum("qi,qi->q", v, x)[:, None] - _jmul(x))


def _winv_apply(beta, v, x):
    Jv = _jmul(v)
    return (2.0 * Jv * np.einsum("qi,qi->q", Jv, x)[:, None] - _jmul(x)) / beta[:, None]


def _soc_div(lam: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``x`` with ``lam ∘ x = d`` in the Jordan algebra of the cone."""
    det = lam[:, 0] ** 2 - np.einsum("qi,qi->q", lam[:, 1:], lam[:, 1:])
    x0 = (lam[:, 0] * d[:, 0] - np.einsum("qi,qi->q", lam[:, 1:], d[:, 1:])) / det
    xb = (d[:, 1:] - x0[:, None] * lam[:, 1:]) / lam[:, 0:1]
    return np.concatenate([x0[:, None], xb], axis=1)


def _soc_mul(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    x0 = np.einsum("qi,qi->q", x, y)
    xb = x[:, 0:1] * y[:, 1:] + y[:, 0:1] * x[:, 1:]
    return np.concatenate([x0[:, None], xb], axis=1)


def _soc_step(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Largest ``α >= 0`` (capped at 1e30) with ``x + α dx`` in the cone (``x`` interior)."""
    a = dx[:, 0] ** 2 - np.einsum("qi,qi->q", dx[:, 1:], dx[:, 1:])
    b = 2.0 * (x[:, 0] * dx[:, 0] - np.einsum("qi,qi->q", x[:, 1:], dx[:, 1:]))
    c = np.maximum(x[:, 0] ** 2 - np.einsum("qi,qi->q", x[:, 1:], x[:, 1:]), 0.0)
    big = 1e30
    disc = b * b - 4.0 * a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = (-b - sq) / (2.0 * a)
        r2 = (-b + sq) / (2.0 * a)
        # roots of the quadratic; the cone is left at the smallest positive root
        cand = np.where((r1 > 0) & np.isfinite(r1), r1, big)
        cand = np.minimum(cand, np.where((r2 > 0) & np.isfinite(r2), r2, big))
        lin = np.where(np.abs(a) < 1e-300, np.where(b < 0, -c / b, big), big)
    alpha = np.where(disc >= 0, cand, big)
    alpha = np.where(np.abs(a) < 1e-300, lin, alpha)
    # also x0 + α dx0 >= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        a0 = np.where(dx[:, 0] < 0, -x[:, 0] / dx[:, 0], big)
    return np.minimum(alpha, a0)


def _socp_ipm(*args, **kwargs):
    """Batched cone IPM (see :func:`_socp_ipm_impl`), with floating-point warnings silenced.

    Queries that stall or diverge are dropped from the iteration, but their
    discarded trial steps may overflow; the best iterate of every query is kept.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _socp_ipm_impl(*args, **kwargs)


def _socp_ipm_impl(
    R: np.ndarray,
    ahat: np.ndarray,
    c: np.ndarray,
    w0: np.ndarray,
    *,
    tol: float = 1e-10,
    maxit: int = 50,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched primal-dual IPM for ``min cᵀw  s.t.  w ∈ Δ_s,  ‖R w + â‖ <= 1``.

    A conic formulation (nonnegative orthant × one second-order cone of
    dimension ``k + 1``) solved by Mehrotra's predictor-corrector with
    Nesterov-Todd scaling, as in CVXOPT's ``coneqp``; the cone constraint is
    handled exactly by the step to the boundary, so the curvature of the ball
    never derails the iteration.  Per iteration and query one ``s × s`` system
    ``diag(z/w) + Rᵀ W⁻² R`` (a Gram matrix plus a rank-one term) is factored
    once (:class:`_SPDSystem`) and serves both the predictor and the corrector.  ``w0`` should be
    strictly feasible (otherwise the cone slack starts lifted into the interior
    and the ball residual is driven to zero on the way); each query stops at
    ``tol`` (residuals and complementarity) or when it stalls, and its best
    iterate is returned.

    Returns
    -------
    w : (q, s)       primal weights
    z : (q, k + 1)   cone multiplier: ``c − Rᵀz̄ >= −y`` componentwise, so
                     ``−z̄`` is the dual point of the ball in R's coordinates
    merit : (q,)     final accuracy measure
    """
    q, k, s = R.shape
    x = np.array(w0, dtype=float)
    y = np.zeros(q)
    s_lp = x.copy()
    s_sc = np.concatenate([np.ones((q, 1)), _mv(R, x) + ahat], axis=1)
    # an infeasible start is allowed: lift the cone slack into the interior
    s_sc[:, 0] = np.maximum(1.0, 1.1 * np.sqrt(np.einsum("qi,qi->q", s_sc[:, 1:], s_sc[:, 1:])))
    z_lp = np.ones((q, s))
    z_sc = np.zeros((q, k + 1))
    z_sc[:, 0] = 1.0
    RtR = R.transpose(0, 2, 1) @ R
    cmax = 1.0 + np.abs(c).max(axis=1)
    best = np.full(q, np.inf)
    stall = np.zeros(q, dtype=np.intp)
    bx, bz = x.copy(), z_sc.copy()
    act = np.arange(q)
    n_deg = s + 1.0
    for _it in range(maxit):
        if act.size == 0:
            break
        Ra, ah, ca = R[act], ahat[act], c[act]
        xa, ya = x[act], y[act]
        sl, ss, zl, zs = s_lp[act], s_sc[act], z_lp[act], z_sc[act]
        # residuals
        Rtz = _mtv(Ra, zs[:, 1:])
        r_x = ca - zl - Rtz + ya[:, None]
        r_y = xa.sum(axis=1) - 1.0
        Rx = _mv(Ra, xa)
        rz_lp = sl - xa
        rz_sc = np.concatenate([(ss[:, 0] - 1.0)[:, None], ss[:, 1:] - Rx - ah], axis=1)
        gap = np.einsum("qs,qs->q", sl, zl) + np.einsum("qi,qi->q", ss, zs)
        mu = gap / n_deg
        merit = np.maximum.reduce(
            [
                np.abs(r_x).max(axis=1) / cmax[act],
                np.abs(r_y),
                np.abs(rz_lp).max(axis=1),
                np.abs(rz_sc).max(axis=1),
                gap,
            ]
        )
        improved = merit < best[act]
        ia = act[improved]
        best[ia] = merit[improved]
        bx[ia] = xa[improved]
        bz[ia] = zs[improved]
        stall[act] = np.where(improved, 0, stall[act] + 1)
        stop = (merit <= tol) | ((stall[act] >= 3) & (best[act] <= 1e-6))
        if np.any(stop):
            keep = ~stop
            act = act[keep]
            if act.size == 0:
                break
            Ra, ah, ca, xa, ya = Ra[keep], ah[keep], ca[keep], xa[keep], ya[keep]
            sl, ss, zl, zs = sl[keep], ss[keep], zl[keep], zs[keep]
            r_x, r_y, rz_lp, rz_sc, mu = r_x[keep], r_y[keep], rz_lp[keep], rz_sc[keep], mu[keep]
        # scalings
        beta, v = _soc_scaling(ss, zs)
        lam_lp = np.sqrt(sl * zl)
        lam_sc = _w_apply(beta, v, zs)
        Rv = _mtv(Ra, v[:, 1:])
        cv = 4.0 * (np.einsum("qi,qi->q", v, v) + 1.0)
        H = RtR[act]
        Rv *= np.sqrt(cv)[:, None]
        H += Rv[:, :, None] * Rv[:, None, :]
        H *= (1.0 / (beta * beta))[:, None, None]
        Hd = H.reshape(len(act), -1)[:, :: s + 1]  # view of the diagonals
        Hd += zl / sl
        Hd += 1e-13 * (1.0 + np.abs(Hd).max(axis=1))[:, None]
        sysh = _SPDSystem(H)  # one factor for the predictor and the corrector

        def _solve(
            d_lp,
            d_sc,
            sysh=sysh,
            beta=beta,
            v=v,
            lam_lp=lam_lp,
            lam_sc=lam_sc,
            sl=sl,
            zl=zl,
            Ra=Ra,
            r_x=r_x,
            r_y=r_y,
            rz_lp=rz_lp,
            rz_sc=rz_sc,
        ):
            # t = r_z + Wᵀ(λ \ d)
            t_lp = rz_lp + (d_lp / lam_lp) * np.sqrt(sl / zl)
            t_sc = rz_sc + _w_apply(beta, v, _soc_div(lam_sc, d_sc))
            # (WᵀW)⁻¹ t
            u_lp = (zl / sl) * t_lp
            u_sc = _winv_apply(beta, v, _winv_apply(beta, v, t_sc))
            rhs = -r_x + u_lp + _mtv(Ra, u_sc[:, 1:])
            X, Y = sysh.solve(rhs)
            dy = (X.sum(axis=1) + r_y) / Y.sum(axis=1)
            dx = X - dy[:, None] * Y
            # G dx = (−dx, (0, −R dx))
            Rdx = _mv(Ra, dx)
            Gdx_sc = np.concatenate([np.zeros((len(dx), 1)), -Rdx], axis=1)
            dz_lp = (zl / sl) * (-dx + t_lp)
            dz_sc = _winv_apply(beta, v, _winv_apply(beta, v, Gdx_sc + t_sc))
            ds_lp = -rz_lp + dx
            ds_sc = -rz_sc - Gdx_sc
            return dx, dy, dz_lp, dz_sc, ds_lp, ds_sc

        def _alpha(dz_lp, dz_sc, ds_lp, ds_sc, sl=sl, ss=ss, zl=zl, zs=zs):
            def lp(xv, dv):
                neg = dv < 0
                return np.where(neg, -xv / np.where(neg, dv, -1.0), np.inf).min(axis=1)

            return np.minimum.reduce(
                [lp(sl, ds_lp), lp(zl, dz_lp), _soc_step(ss, ds_sc), _soc_step(zs, dz_sc)]
            )

        # predictor
        d_lp = -lam_lp * lam_lp
        d_sc = -_soc_mul(lam_sc, lam_sc)
        dx, dy, dz_lp, dz_sc, ds_lp, ds_sc = _solve(d_lp, d_sc)
        a_aff = np.minimum(1.0, _alpha(dz_lp, dz_sc, ds_lp, ds_sc))
        sig = (1.0 - a_aff) ** 3
        # corrector (Mehrotra): scaled affine directions
        Ws_lp = ds_lp / np.sqrt(sl / zl)
        Wz_lp = dz_lp * np.sqrt(sl / zl)
        Ws_sc = _winv_apply(beta, v, ds_sc)
        Wz_sc = _w_apply(beta, v, dz_sc)
        e_sc = np.zeros_like(d_sc)
        e_sc[:, 0] = 1.0
        d_lp = (sig * mu)[:, None] - lam_lp * lam_lp - Ws_lp * Wz_lp
        d_sc = (sig * mu)[:, None] * e_sc - _soc_mul(lam_sc, lam_sc) - _soc_mul(Ws_sc, Wz_sc)
        dx, dy, dz_lp, dz_sc, ds_lp, ds_sc = _solve(d_lp, d_sc)
        al = np.minimum(1.0, 0.99 * _alpha(dz_lp, dz_sc, ds_lp, ds_sc))
        x[act] = xa + al[:, None] * dx
        y[act] = ya + al * dy
        s_lp[act] = sl + al[:, None] * ds_lp
        s_sc[act] = ss + al[:, None] * ds_sc
        z_lp[act] = zl + al[:, None] * dz_lp
        z_sc[act] = zs + al[:, None] * dz_sc
    _STATS["ipm_iters"] += _it + 1
    _STATS["ipm_calls"] += 1
    return bx, bz, best


def _spd_factor(A: np.ndarray) -> list[np.ndarray]:
    """Cholesky factors of a stack of symmetric positive definite matrices (``A`` is overwritten).

    One LAPACK ``potrf`` per member: the factor is reused for the predictor, the
    corrector and the simplex direction, at a third of the flops of the two LU
    factorisations that ``numpy.linalg.solve`` would do.  The Newton matrices of
    the interior-point methods are SPD in exact arithmetic; a member that
    round-off leaves indefinite is factored with a growing diagonal shift (an
    inexact Newton direction, which the next iteration's residuals correct),
    and one that is not finite by the absolute values of its diagonal.
    """
    out = []
    idx = np.arange(A.shape[-1])
    finite = np.isfinite(A).all(axis=(1, 2))

    def by_diagonal(d):
        d = np.abs(d)
        return np.diag(np.sqrt(np.where(np.isfinite(d), np.maximum(d, 1e-300), 1.0)))

    for Ai, ok in zip(A, finite, strict=True):
        if not ok:
            out.append(by_diagonal(np.diag(Ai)))
            continue
        d = np.diag(Ai).copy()
        c, info = _potrf(Ai.T, lower=1, clean=0, overwrite_a=1)  # symmetric: no copy
        if info != 0:
            # the strict upper triangle (of the Fortran view) still holds the matrix
            up = np.triu(c, 1)
            orig = up + up.T
            orig[idx, idx] = d
            shift = 1e-12 * (1.0 + float(np.abs(np.diag(orig)).max(initial=0.0)))
            for _ in range(8):
                trial = orig.copy(order="F")
                trial[idx, idx] += shift
                c, info = _potrf(trial, lower=1, clean=0, overwrite_a=1)
                if info == 0:
                    break
                shift *= 100.0
            if info != 0:
                c = by_diagonal(d)
        out.append(c)
    return out


def _spd_solve(L: list[np.ndarray], B: np.ndarray) -> np.ndarray:
    """Solve ``A_i X_i = B_i`` with the factors from :func:`_spd_factor` (LAPACK ``potrs``)."""
    X = np.empty(B.shape)
    for i, c in enumerate(L):
        X[i] = _potrs(c, B[i], lower=1)[0]
    return X


class _SPDSystem:
    """A factored stack of SPD Newton matrices ``A`` (overwritten) and ``A⁻¹1``.

    Both interior-point methods eliminate the simplex constraint ``Σ w = 1``
    with ``A⁻¹1``; it is solved together with the first right-hand side.
    """

    def __init__(self, A: np.ndarray) -> None:
        self.L = _spd_factor(A)
        self.ones: np.ndarray | None = None

    def solve(self, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A⁻¹ rhs, A⁻¹ 1)`` for ``rhs`` of shape (q, s)."""
        if self.ones is None:
            sol = _spd_solve(self.L, np.stack([rhs, np.ones_like(rhs)], axis=2))
            self.ones = sol[:, :, 1]
            return sol[:, :, 0], self.ones
        return _spd_solve(self.L, rhs[:, :, None])[:, :, 0], self.ones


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
    g : (q, r) array
        Dual points (witness coordinates in the factor's basis) certifying ``dual``.
    mix_rows, mix_weights : arrays
        For queries certified from anchors (``solve(anchors=...)``): the anchor
        rows whose solutions, with the projection (weight column 0), make the
        primal point; ``-1`` elsewhere.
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
    g: np.ndarray = field(repr=False)
    mix_rows: np.ndarray = field(repr=False)
    mix_weights: np.ndarray = field(repr=False)
    problem: SupportProblem = field(repr=False)

    def weights(self, rows=None) -> np.ndarray:
        """Dense primal distributions ``w`` (rows of a (q, m) array; or the selected rows)."""
        rows = np.arange(self.pool.shape[0]) if rows is None else np.atleast_1d(rows)
        out = self.problem._dense_weights(self.pool[rows], self.pool_weights[rows], rows)
        for i, row in enumerate(rows):
            anc = self.mix_rows[row]
            if np.any(anc >= 0):  # a mixture of anchor solutions and the projection
                mw = self.mix_weights[row]
                P = self.problem._projection(rows=[row])
                wi = np.zeros(self.problem.m)
                np.add.at(wi, P["idx"][row], mw[0] * P["w"][row])
                ok = anc >= 0
                A = self.problem._dense_weights(
                    self.pool[anc[ok]], self.pool_weights[anc[ok]], anc[ok]
                )
                out[i] = wi + mw[1:][ok] @ A
        return out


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


def _check_solve_args(v, m: int, sense: str, on_infeasible: str, tol: float) -> np.ndarray:
    """The checks shared by the solvers' ``solve``; returns ``v`` as a float (m,) array."""
    if sense not in ("inf", "sup"):
        raise InputError(f"sense must be 'inf' or 'sup', got {sense!r}")
    if on_infeasible not in ("restore", "nan", "raise"):
        raise InputError(
            f"on_infeasible must be 'restore', 'nan' or 'raise', got {on_infeasible!r}"
        )
    if not np.isfinite(tol) or tol <= 0:
        raise InputError(f"tol must be a finite number > 0, got {tol!r}")
    v = np.asarray(v, dtype=float).reshape(-1)
    if v.shape != (m,):
        raise ShapeError(f"v must have {m} entries (one per support point), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError("v contains non-finite values")
    return v


def _conservative(primal, dual, vmin, vmax, sense, restored, on_infeasible):
    """Values (the dual side clipped to the range of v), primal and dual in ``sense``'s sign."""
    values = np.clip(dual, vmin, vmax)
    if sense == "sup":
        primal, dual, values = -primal, -dual, -values
    if on_infeasible == "nan":
        values = np.where(restored, np.nan, values)
    return values, primal, dual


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
    anchors: int | None = None,
) -> SupportSolution:
    """Worst-case expectation of ``v`` over an MMD ball of distributions on a finite support.

    Solves, for each query ``i``, ``inf`` (or ``sup``) of ``wᵀv`` over
    distributions ``w`` on the support with ``‖Fᵀ(w − β_i)‖ <= eps``, with
    certified primal and dual bounds (see :mod:`kdrc.solvers.mmd_support`).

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
        Initial columns per restricted problem.
    anchors : int, optional
        Certify most queries from this many anchors (see :meth:`SupportProblem.solve`).

    Returns
    -------
    SupportSolution

    Notes
    -----
    A dynamic programme should rather build one :class:`SupportProblem` per
    action (the embeddings and projections are then computed once) and call
    its :meth:`~SupportProblem.solve` per stage.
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
    return prob.solve(
        v, eps, sense=sense, tol=tol, warm=warm, on_infeasible=on_infeasible, anchors=anchors
    )
