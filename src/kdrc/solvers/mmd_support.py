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

import numpy as np

from kdrc.kernels.lowrank import pivoted_cholesky  # re-exported: the support factor
from kdrc.solvers._support_problem import SupportProblem
from kdrc.solvers._support_records import RADIUS_FLOOR as RADIUS_FLOOR
from kdrc.solvers._support_records import OnInfeasible, Sense, SupportSolution

__all__ = [
    "SupportProblem",
    "SupportSolution",
    "pivoted_cholesky",
    "support_worst_case",
]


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
