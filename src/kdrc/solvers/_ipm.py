"""Batched interior-point methods of the support solver (:mod:`kdrc.solvers.mmd_support`).

- :func:`_simplex_lsq`: the simplex least-squares QP ``min ‖Gᵀw − u0‖²`` over
  ``w ∈ Δ_s`` (the projections of the embeddings onto the distributions on the
  support), and :func:`_polish_projection`, its exact KKT refinement;
- :func:`_socp_ipm`: the cone programme ``min cᵀw`` over ``w ∈ Δ_s`` with
  ``‖R w + â‖ <= 1`` (the restricted worst-case problems);
- :class:`_SPDSystem`: the factored stacks of SPD Newton matrices both use.

All work on stacks of problems (the leading axis is the query).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs

#: Diagnostics (benchmarks): IPM iterations, and with
#: :data:`kdrc.solvers._support_problem._TRACE` per-round pool sizes.
_STATS: dict = {"ipm_iters": 0, "ipm_calls": 0, "rounds": []}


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
