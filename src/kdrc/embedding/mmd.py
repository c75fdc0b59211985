"""Empirical kernel mean embeddings and the maximum mean discrepancy (MMD) of two samples."""

from __future__ import annotations

import numpy as np

from kdrc.core.errors import ShapeError
from kdrc.core.validation import as_matrix
from kdrc.kernels.base import Kernel


def mean_embedding(kernel: Kernel, samples, points) -> np.ndarray:
    """Empirical kernel mean embedding of ``samples`` evaluated at ``points``.

    Returns ``mu(z) = (1/n) sum_i k(x_i, z)`` for each row ``z`` of ``points``.
    """
    S = as_matrix(samples, "samples", kernel.dim)
    P = as_matrix(points, "points", S.shape[1])
    if S.shape[0] == 0:
        raise ShapeError("samples is empty")
    return kernel.matrix(P, S).mean(axis=1)


def mmd(kernel: Kernel, X, Y, *, unbiased: bool = False) -> float:
    """Maximum mean discrepancy between the sample sets ``X`` and ``Y``.

    Parameters
    ----------
    kernel : Kernel
    X : (n, d) array
    Y : (m, d) array
    unbiased : bool
        If False (default), the biased (V-statistic) estimate, which is the
        RKHS distance between the two empirical embeddings: always >= 0 and 0
        for identical samples.  If True, the unbiased U-statistic estimate of
        MMD^2 (which can be negative) is computed and its signed square root
        ``sign(u) sqrt(|u|)`` is returned.

    Returns
    -------
    float
    """
    X = as_matrix(X, "X", kernel.dim)
    Y = as_matrix(Y, "Y", X.shape[1])
    n, m = X.shape[0], Y.shape[0]
    Kxx, Kyy, Kxy = kernel.matrix(X, X), kernel.matrix(Y, Y), kernel.matrix(X, Y)
    if unbiased:
        if n < 2 or m < 2:
            raise ShapeError("the unbiased MMD needs at least 2 samples in each set")
        sxx = (Kxx.sum() - np.trace(Kxx)) / (n * (n - 1))
        syy = (Kyy.sum() - np.trace(Kyy)) / (m * (m - 1))
        u = sxx + syy - 2.0 * Kxy.mean()
        return float(np.sign(u) * np.sqrt(abs(u)))
    sq = Kxx.mean() + Kyy.mean() - 2.0 * Kxy.mean()
    return float(np.sqrt(max(sq, 0.0)))
