"""Estimate of the RKHS norm of a function known at points (the paper's eq. for ‖f‖_H).

``alpha = (K' + λ' I)^{-1} f(X')`` and ``‖f‖_H ≈ sqrt(alphaᵀ K' alpha)``.  Since
``K' = (K' + λ'I) − λ'I``, ``alphaᵀ K' alpha = fᵀ alpha − λ' ‖alpha‖²``, so one
factorisation and one solve give the norm of many functions at once.  With a
low-rank factor ``K' ≈ F Fᵀ`` this equals ``‖(λ'I + FᵀF)^{-1} Fᵀ f‖²``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kdrc.core.errors import InputError, NotFittedError, ShapeError
from kdrc.core.validation import as_matrix, positive
from kdrc.embedding.gram import state_gram
from kdrc.kernels.base import Kernel
from kdrc.kernels.features import Approximation, fit_feature_map
from kdrc.kernels.lowrank import (
    DEFAULT_MAX_RANK_FRACTION,
    DenseSolver,
    LowRankSolver,
    factorize_kernel,
)


@dataclass
class RKHSNorm:
    """RKHS-norm estimator of functions known at ``points``.

    Parameters
    ----------
    kernel : Kernel, optional
        Defaults to the embedding's output kernel when built by an ambiguity set.
    points : (k, d) array, optional
        Where the functions are known; defaults to the data's next states.
    regularization : float, optional
        λ' (added to the Gram diagonal); defaults to the embedding's λ_eff.
    """

    kernel: Kernel | None = None
    points: np.ndarray | None = None
    regularization: float | None = None
    _factor: LowRankSolver | DenseSolver | None = field(default=None, init=False, repr=False)

    def fit(
        self,
        points=None,
        kernel: Kernel | None = None,
        regularization: float | None = None,
        approximation: Approximation | None = None,
        dense: bool = False,
    ) -> RKHSNorm:
        """Factorise ``K' + λ'I`` once; arguments fill in what the spec left open.

        With ``approximation`` (Nyström or random Fourier features Ψ of the kernel
        at the points), ``K' ≈ ΨΨᵀ`` and no k × k array is formed.  ``dense``
        forces the dense Cholesky factorisation (otherwise rank-revealing, exact to
        a relative 1e-8, see :mod:`kdrc.kernels.lowrank`).
        """
        k = self.kernel or kernel
        P = self.points if self.points is not None else points
        lam = self.regularization if self.regularization is not None else regularization
        if k is None or P is None or lam is None:
            raise InputError("RKHSNorm.fit needs a kernel, points and a regularization")
        lam = positive(lam, "RKHS-norm regularization λ'")
        P = as_matrix(P, "norm points", k.dim)
        self.kernel_, self.points_, self.lambda_ = k, P, lam
        if approximation is not None:
            F = fit_feature_map(approximation, k, P).transform(P)
            self._factor = LowRankSolver.from_factor(F, lam)
        else:
            self._factor = factorize_kernel(
                k,
                P,
                lam,
                lambda: state_gram(k, P, P),
                max_rank_fraction=0.0 if dense else DEFAULT_MAX_RANK_FRACTION,
                what="RKHS-norm Gram",
            )
        return self

    def norm(self, values) -> np.ndarray:
        """‖f‖_H estimates for each column of ``values`` (k,) or (k, R)."""
        if self._factor is None:
            raise NotFittedError("RKHSNorm is not fitted")
        V = np.asarray(values, dtype=float)
        squeeze = V.ndim == 1
        V = V.reshape(V.shape[0], -1)
        if V.shape[0] != self.points_.shape[0]:
            raise ShapeError(
                f"values has {V.shape[0]} rows, the norm has {self.points_.shape[0]} points"
            )
        if isinstance(self._factor, LowRankSolver):
            sq = self._factor.ridge_norm_sq(V)
        else:
            alpha = self._factor.solve(V)
            sq = np.einsum("ir,ir->r", V, alpha) - self.lambda_ * np.einsum(
                "ir,ir->r", alpha, alpha
            )
        out = np.sqrt(np.maximum(sq, 0.0))
        return out[0] if squeeze else out

    @property
    def factor_(self) -> np.ndarray | None:
        """The low-rank factor F with ``K' ≈ F Fᵀ`` when one was used, else None."""
        return getattr(self._factor, "F", None)
