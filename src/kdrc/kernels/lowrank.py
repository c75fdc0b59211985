"""Rank-revealing factorisation of regularised kernel Gram matrices.

``factorize_kernel`` factorises ``K + λI`` for a kernel Gram matrix ``K`` on
points ``Z``.  It first runs a pivoted Cholesky decomposition ``K ≈ F Fᵀ``
(evaluating only the pivot columns) and stops when the trace of the residual
``E = K − F Fᵀ`` (a PSD matrix, so ``‖E‖₂ ≤ tr E``) falls below
``rtol · λ``: solves with ``F Fᵀ + λI`` then differ from solves with ``K + λI``
by a relative amount of order ``rtol`` (default 1e-8), i.e. the result is exact
to that stated tolerance.  Smooth kernels on low-dimensional data have a small
numerical rank r, and the factorisation costs O(m r²) instead of O(m³) and
O(m r) memory; if the rank exceeds ``max_rank_fraction · m`` the dense Cholesky
factorisation (with jitter retry) is used instead.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from kdrc.core.errors import InputError, NumericalError, ShapeError

#: Default relative tolerance of the low-rank path (see module docstring).
DEFAULT_RTOL = 1e-8
#: Use the dense path when the numerical rank exceeds this fraction of m.
DEFAULT_MAX_RANK_FRACTION = 0.25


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


@dataclass(frozen=True, eq=False)
class LowRankSolver:
    """Solves with ``F Fᵀ + λI`` by the Woodbury identity, O(m r) per right-hand side.

    ``(F Fᵀ + λI)^{-1} B = (B − F (λI + FᵀF)^{-1} Fᵀ B) / λ``.
    """

    F: np.ndarray
    lam: float
    inner: tuple[np.ndarray, bool]
    residual_trace: float
    jitter: float = 0.0

    @property
    def rank(self) -> int:
        return self.F.shape[1]

    @classmethod
    def from_factor(cls, F: np.ndarray, lam: float) -> LowRankSolver:
        """Solver for ``F Fᵀ + lam I`` given the factor F (m, r)."""
        inner = F.T @ F
        inner[np.diag_indices_from(inner)] += lam
        return cls(F, lam, sla.cho_factor(inner, lower=True, check_finite=False), float("nan"))

    def ridge_norm_sq(self, V: np.ndarray) -> np.ndarray:
        """``vᵀα − λ‖α‖²`` with ``α = (F Fᵀ + λI)^{-1} v`` for each column of V.

        Equals ``‖(λI + FᵀF)^{-1} Fᵀ v‖²`` (substitute the Woodbury form), which
        needs one pass over F and has no cancellation.
        """
        w = sla.cho_solve(self.inner, self.F.T @ V, check_finite=False)
        return np.einsum("ir,ir->r", w, w)

    def solve(self, B: np.ndarray) -> np.ndarray:
        B = np.asarray(B, dtype=float)
        FtB = self.F.T @ B
        out = self.F @ sla.cho_solve(self.inner, FtB, check_finite=False)
        np.subtract(B, out, out=out)  # (B − F X) / λ in place: one array, not three
        out /= self.lam
        return out


@dataclass(frozen=True, eq=False)
class DenseSolver:
    """Cholesky factor of a dense ``K + (λ + jitter) I``."""

    factor: tuple[np.ndarray, bool]
    lam: float
    jitter: float

    rank = None

    def solve(self, B: np.ndarray) -> np.ndarray:
        return sla.cho_solve(self.factor, B, check_finite=False)


def dense_factor(
    build: Callable[[], np.ndarray], lam: float, *, max_tries: int = 4, what: str = "Gram"
) -> DenseSolver:
    """Build a Gram matrix with ``build()`` and factorise ``G + lam I``, retrying with jitter.

    If the Cholesky factorisation fails (the matrix is numerically not positive
    definite), it is retried up to ``max_tries`` times with a jitter added to the
    diagonal, starting at ``1e-10 × mean(diag)`` and growing tenfold; the jitter
    used is recorded.  ``build`` is called again for each retry, since a failed
    factorisation leaves the matrix partially overwritten.  If every try fails,
    :class:`NumericalError`.
    """
    jitter, scale = 0.0, 1.0
    for attempt in range(max_tries + 1):
        if attempt:  # the jitter of this retry: 1e-10 · |mean diag|, then tenfold
            jitter = 1e-10 * scale if attempt == 1 else 10.0 * jitter
        G = build()
        diag = np.einsum("ii->i", G)
        if attempt == 0:
            scale = abs(float(np.mean(diag))) if diag.size else 1.0
            scale = scale if scale > 0 else 1.0
        diag += lam + jitter
        try:
            c = sla.cho_factor(G, lower=True, overwrite_a=True, check_finite=False)
            return DenseSolver(c, lam, jitter)
        except np.linalg.LinAlgError:
            continue
    raise NumericalError(
        f"Cholesky factorisation of the {what} + {lam:g} I failed even with jitter {jitter:g}; "
        "increase the regularisation"
    )


def factorize_kernel(
    kernel,
    Z: np.ndarray,
    lam: float,
    build_dense: Callable[[], np.ndarray],
    *,
    rtol: float = DEFAULT_RTOL,
    max_rank_fraction: float = DEFAULT_MAX_RANK_FRACTION,
    what: str = "Gram",
) -> LowRankSolver | DenseSolver:
    """Factorise ``K(Z, Z) + lam I``: low-rank to tolerance ``rtol`` when cheap, else dense.

    Parameters
    ----------
    kernel
        Object with ``matrix(X, Y)`` and ``diag(X)`` on the rows of ``Z``.
    build_dense : callable
        Builds the dense Gram matrix (used when the numerical rank is large).
    """
    m = Z.shape[0]
    max_rank = int(max_rank_fraction * m)
    if max_rank >= 16:
        diag = np.asarray(kernel.diag(Z), dtype=float)
        scale = float(diag.max()) if m else 1.0
        # max residual diagonal <= tol * scale  implies  tr(E) <= m * tol * scale
        tol = rtol * lam / (m * scale) if scale > 0 else 0.0
        F, _ = pivoted_cholesky(kernel, Z, tol=tol, max_rank=max_rank)
        resid = float(diag.sum() - np.einsum("ij,ij->", F, F))
        if F.shape[1] < max_rank:
            inner = F.T @ F
            inner[np.diag_indices_from(inner)] += lam
            try:
                c = sla.cho_factor(inner, lower=True, check_finite=False)
            except np.linalg.LinAlgError:  # pragma: no cover - inner is SPD for lam > 0
                c = None
            if c is not None:
                return LowRankSolver(F, lam, c, max(resid, 0.0))
    return dense_factor(build_dense, lam, what=what)


@dataclass(frozen=True)
class PairKernel:
    """A state-action kernel seen as a kernel on stacked rows ``[x, a]``."""

    kernel: object
    state_dim: int

    def matrix(self, Z1: np.ndarray, Z2: np.ndarray) -> np.ndarray:
        d = self.state_dim
        k = self.kernel
        return k.combine_blocks(
            k.state.matrix(Z1[:, :d], Z2[:, :d]), k.action.matrix(Z1[:, d:], Z2[:, d:])
        )

    def diag(self, Z: np.ndarray) -> np.ndarray:
        d = self.state_dim
        k = self.kernel
        return k.combine_blocks(k.state.diag(Z[:, :d]), k.action.diag(Z[:, d:]))
