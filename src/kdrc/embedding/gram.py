"""Gram matrices of the conditional mean embedding and their factors.

The action blocks on which ``K_Y`` is block diagonal, the (block) Cholesky factor
of ``K_Y + λ I``, Gram matrices built in row blocks, the dense factor of one block
as a restored embedding rebuilds it, and the query Gram the dynamic programme reuses.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kdrc.core.errors import NumericalError
from kdrc.kernels.base import DEFAULT_BLOCK_BYTES, Delta, Kernel, StateActionKernel, row_blocks
from kdrc.kernels.lowrank import DenseSolver, LowRankSolver


def action_groups(kernel: StateActionKernel, A: np.ndarray) -> list[np.ndarray] | None:
    """Index groups on which ``K_Y`` is block diagonal, or None.

    With ``combine="product"`` and a delta action kernel, ``K_Y`` is block
    diagonal over the distinct actions: each block is factorised on its own
    (M blocks of size m/M cost about M² times less than one of size m).
    """
    if kernel.combine == "product" and isinstance(kernel.action, Delta):
        _, inv = np.unique(A, axis=0, return_inverse=True)
        inv = np.asarray(inv).reshape(-1)
        if inv.max() > 0:
            return [np.flatnonzero(inv == g) for g in range(int(inv.max()) + 1)]
    return None


@dataclass(frozen=True, eq=False)
class BlockCholesky:
    """Cholesky factors of a (possibly block-diagonal) ``K + λ I``."""

    groups: tuple[slice, ...] | None
    factors: tuple[LowRankSolver | DenseSolver, ...]

    @property
    def jitter(self) -> float:
        return max(f.jitter for f in self.factors)

    def solve(self, B: np.ndarray) -> np.ndarray:
        if self.groups is None:
            return self.factors[0].solve(B)
        out = np.empty(np.shape(B))
        for g, f in zip(self.groups, self.factors, strict=True):
            out[g] = f.solve(B[g])
        return out


def _pair_gram(kernel: StateActionKernel, X, A, max_bytes: int = DEFAULT_BLOCK_BYTES) -> np.ndarray:
    """Gram matrix of state-action pairs, built in row blocks into one array."""
    m = X.shape[0]
    out = np.empty((m, m))
    for sl in row_blocks(m, m, max_bytes):
        out[sl] = kernel.combine_blocks(
            kernel.state.matrix(X[sl], X), kernel.action.matrix(A[sl], A)
        )
    return out


def state_gram(kernel: Kernel, Q, X, max_bytes: int = DEFAULT_BLOCK_BYTES) -> np.ndarray:
    """Gram matrix ``K(Q, X)`` built in row blocks (bounded temporaries)."""
    out = np.empty((Q.shape[0], X.shape[0]))
    for sl in row_blocks(Q.shape[0], X.shape[0], max_bytes):
        out[sl] = kernel.matrix(Q[sl], X)
    return out


def _dense_block(
    kernel: StateActionKernel, X: np.ndarray, A: np.ndarray, lam: float, jitter: float
) -> DenseSolver:
    """The dense factor of one block, as :func:`kdrc.kernels.lowrank.dense_factor` made it
    in ``fit`` (the same Gram matrix plus ``lam + jitter`` on the diagonal)."""
    import scipy.linalg as sla

    G = _pair_gram(kernel, X, A)
    diag = np.einsum("ii->i", G)
    diag += lam + jitter
    try:
        c = sla.cho_factor(G, lower=True, overwrite_a=True, check_finite=False)
    except np.linalg.LinAlgError:
        raise NumericalError(
            f"restoring a dense block: the state-action Gram + {lam:g} I (jitter {jitter:g}) "
            "is not positive definite"
        ) from None
    return DenseSolver(c, lam, jitter)


@dataclass(eq=False)
class QueryGram:
    """A query Gram matrix ``k_X^in(Q, X)`` with a cache for quantities derived from it.

    The dynamic programme builds one per query block and passes it to every
    stage, so that what depends only on the queries is computed once.  On the
    low-rank path ``matrix`` is None and ``features`` holds the query features.
    """

    matrix: np.ndarray | None
    features: np.ndarray | None = None
    m: int | None = None
    cache: dict = field(default_factory=dict)
    states: np.ndarray | None = None  # the query states, when known

    @property
    def shape(self) -> tuple[int, int]:
        """(number of queries, number of data points m)."""
        if self.matrix is not None:
            return self.matrix.shape
        return (self.features.shape[0], int(self.m))
