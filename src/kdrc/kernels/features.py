"""Finite-dimensional feature maps that approximate kernels: Nyström and random Fourier.

A feature map ``phi`` gives ``k(x, x') ≈ phi(x) · phi(x')`` with r features, so
that an embedding on m points needs O(m r) memory and no m × m array.

* :class:`Nystrom` — landmarks chosen by pivoted Cholesky (greedy, rank
  revealing; the default), k-means, or uniformly at random, from a random
  subsample of the data; ``phi(x) = k(x, L) K_LL^{-1/2}`` (eigenvalues below
  ``1e-12 × max`` dropped).  Exact on the span of the landmarks.
* :class:`RandomFourier` — ``phi(x) = sqrt(2/r) cos(W x + b)`` with W drawn from
  the kernel's spectral density (Gaussian: normal; Laplacian: Cauchy; Matérn ν:
  Student t with 2ν degrees of freedom); only for shift-invariant kernels.

Every random draw takes a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from kdrc.core.errors import InputError
from kdrc.core.validation import as_matrix
from kdrc.kernels.base import (
    DEFAULT_BLOCK_BYTES,
    Gaussian,
    Kernel,
    Laplacian,
    Matern32,
    Matern52,
    row_blocks,
)
from kdrc.kernels.lowrank import pivoted_cholesky


@dataclass(frozen=True)
class Nystrom:
    """Nyström approximation of rank at most ``rank``.

    Parameters
    ----------
    rank : int
        Number of landmarks (pivoted Cholesky may stop earlier when the
        residual is below ``tol``).
    landmarks : {"pivoted-cholesky", "kmeans", "uniform"}
    subsample : int
        Landmarks are chosen from a random subsample of at most this many points.
    tol : float
        Pivoted Cholesky stops when the largest residual diagonal is below
        ``tol × max diag``.
    seed : int
    """

    rank: int = 500
    landmarks: Literal["pivoted-cholesky", "kmeans", "uniform"] = "pivoted-cholesky"
    subsample: int = 20000
    tol: float = 1e-10
    seed: int = 0
    type: Literal["nystrom"] = "nystrom"

    def __post_init__(self) -> None:
        if int(self.rank) != self.rank or self.rank < 1:
            raise InputError(f"nystrom rank must be an integer >= 1, got {self.rank!r}")
        if self.landmarks not in ("pivoted-cholesky", "kmeans", "uniform"):
            raise InputError(
                f"nystrom landmarks must be 'pivoted-cholesky', 'kmeans' or 'uniform', "
                f"got {self.landmarks!r}"
            )


@dataclass(frozen=True)
class RandomFourier:
    """Random Fourier features (shift-invariant state kernels only)."""

    features: int = 500
    seed: int = 0
    type: Literal["random-fourier"] = "random-fourier"

    def __post_init__(self) -> None:
        if int(self.features) != self.features or self.features < 1:
            raise InputError(
                f"random-fourier features must be an integer >= 1, got {self.features!r}"
            )


Approximation = Nystrom | RandomFourier


def approximation_from_dict(spec: dict, where: str = "approximation") -> Approximation:
    """Build an approximation spec from ``{"type": "nystrom", "rank": 500, ...}``."""
    spec = dict(spec)
    kind = spec.pop("type", None)
    cls = {"nystrom": Nystrom, "random-fourier": RandomFourier}.get(kind)
    if cls is None:
        raise InputError(f"{where}.type must be 'nystrom' or 'random-fourier', got {kind!r}")
    allowed = [f for f in cls.__dataclass_fields__ if f != "type"]
    unknown = sorted(set(spec) - set(allowed))
    if unknown:
        raise InputError(f"{where}: unknown key(s) {unknown} for {kind!r}; allowed: {allowed}")
    return cls(**spec)


@dataclass(frozen=True, eq=False)
class FeatureMap:
    """A fitted feature map ``phi(x) = k(x, L) W`` (Nyström) or ``c cos(x W + b)`` (RFF)."""

    kind: str
    kernel: Kernel
    landmarks: np.ndarray | None
    W: np.ndarray
    b: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return self.W.shape[1]

    def transform(self, X, max_bytes: int = DEFAULT_BLOCK_BYTES) -> np.ndarray:
        """Features of the rows of ``X``: (n, r), computed in blocks of bounded memory."""
        X = as_matrix(X, "states", self.kernel.dim)
        out = np.empty((X.shape[0], self.dim))
        width = self.landmarks.shape[0] if self.landmarks is not None else self.dim
        for sl in row_blocks(X.shape[0], width, max_bytes):
            if self.kind == "nystrom":
                out[sl] = self.kernel.matrix(X[sl], self.landmarks) @ self.W
            else:
                z = X[sl] @ self.W
                z += self.b
                out[sl] = np.sqrt(2.0 / self.dim) * np.cos(z)
        return out


def _inverse_sqrt(K: np.ndarray, rel_cut: float = 1e-12) -> np.ndarray:
    s, U = np.linalg.eigh(K)
    keep = s > rel_cut * max(float(s.max()), 0.0)
    return U[:, keep] / np.sqrt(s[keep])


def fit_feature_map(spec: Approximation, kernel: Kernel, X: np.ndarray) -> FeatureMap:
    """Fit a feature map for ``kernel`` on the points ``X`` (n, d)."""
    X = as_matrix(X, "states", kernel.dim)
    rng = np.random.default_rng(spec.seed)
    if isinstance(spec, Nystrom):
        n = X.shape[0]
        sub = X[rng.choice(n, size=spec.subsample, replace=False)] if n > spec.subsample else X
        r = min(spec.rank, sub.shape[0])
        if spec.landmarks == "pivoted-cholesky":
            _, piv = pivoted_cholesky(kernel, sub, tol=spec.tol, max_rank=r)
            L = sub[piv]
        elif spec.landmarks == "kmeans":
            from scipy.cluster.vq import kmeans2  # only here: scipy.cluster is slow to import

            L, _ = kmeans2(sub, r, seed=rng, minit="++")
        else:
            L = sub[rng.choice(sub.shape[0], size=r, replace=False)]
        W = _inverse_sqrt(kernel.matrix(L, L))
        return FeatureMap("nystrom", kernel, np.ascontiguousarray(L), W)
    if isinstance(spec, RandomFourier):
        d, r = X.shape[1], spec.features
        if isinstance(kernel, Gaussian):
            scale = np.sqrt(2.0 * np.broadcast_to(np.asarray(kernel.gamma, float), (d,)))
            W = rng.normal(size=(d, r)) * scale[:, None]
        elif isinstance(kernel, Laplacian | Matern32 | Matern52):
            ls = np.broadcast_to(np.asarray(kernel.length_scale, float), (d,))
            dof = {Laplacian: 1.0, Matern32: 3.0, Matern52: 5.0}[type(kernel)]
            # multivariate Student t with 2ν dof: normal / sqrt(chi2 / dof)
            g = rng.normal(size=(d, r))
            u = rng.chisquare(dof, size=r) / dof
            W = g / np.sqrt(u)[None, :] / ls[:, None]
        else:
            raise InputError(
                f"random-fourier features need a shift-invariant state kernel "
                f"(gaussian, laplacian, matern32, matern52), got {type(kernel).__name__}"
            )
        b = rng.uniform(0.0, 2.0 * np.pi, size=r)
        return FeatureMap("random-fourier", kernel, None, W, b)
    raise InputError(f"unknown approximation {spec!r}")


def exact_features(kernel: Kernel, points: np.ndarray) -> FeatureMap:
    """Exact finite features of ``kernel`` on the span of ``points`` (e.g. a finite action
    set): ``phi(a) = k(a, P) K_PP^{-1/2}``, exact for any ``a`` in ``points``."""
    P = np.ascontiguousarray(points)
    return FeatureMap("nystrom", kernel, P, _inverse_sqrt(kernel.matrix(P, P)))


@dataclass(frozen=True, eq=False)
class FeatureCME:
    """The CME on the low-rank path: ridge regression in feature space.

    With pair features ``Φ_Y`` (state features combined with exact action
    features), ``E[f(X+) | y] ≈ Φ_Y(y) c`` where ``c = (λI + Φ_YᵀΦ_Y)^{-1} Φ_Yᵀ f(X+)``
    (the Woodbury form of ``k_Y(y, Y)(K_Y + λI)^{-1} f``).  Memory O(m r), no m × m
    array.  ``combine="product"`` uses ``Φ_Y = Φ_X ⊗ Φ_A`` (row-wise Kronecker; with a
    delta action kernel this places Φ_X in the block of the action), ``"sum"`` uses
    ``[Φ_X, Φ_A]``.
    """

    state_map: FeatureMap
    action_map: FeatureMap
    FX: np.ndarray  # (m, r) state features of the data
    FA: np.ndarray  # (m, r_A) action features of the data
    combine: str
    lam: float
    inner: tuple  # Cholesky factor of λI + Φ_YᵀΦ_Y

    @classmethod
    def fit(
        cls, spec: Approximation, kernel, X: np.ndarray, A: np.ndarray, lam: float
    ) -> FeatureCME:
        import scipy.linalg as sla

        state_map = fit_feature_map(spec, kernel.state, X)
        acts = np.unique(A, axis=0)
        action_map = exact_features(kernel.action, acts)
        FX, FA = state_map.transform(X), action_map.transform(A)
        G = _pair_gram_features(FX, FA, kernel.combine)
        G[np.diag_indices_from(G)] += lam
        inner = sla.cho_factor(G, lower=True, check_finite=False)
        return cls(state_map, action_map, FX, FA, kernel.combine, lam, inner)

    @property
    def rank(self) -> int:
        r, ra = self.FX.shape[1], self.FA.shape[1]
        return r * ra if self.combine == "product" else r + ra

    def coefficients(self, V: np.ndarray) -> np.ndarray:
        """``c = (λI + Φ_YᵀΦ_Y)^{-1} Φ_Yᵀ V``: (rank, R)."""
        import scipy.linalg as sla

        return sla.cho_solve(
            self.inner, _phi_t(self.FX, self.FA, V, self.combine), check_finite=False
        )

    def evaluate(self, FQ: np.ndarray, actions: np.ndarray, c: np.ndarray) -> np.ndarray:
        """``Φ_Y(q, a_j) c`` for query state features FQ (n, r) and actions (M, p): (n, M, R)."""
        FAq = self.action_map.transform(actions)  # (M, r_A)
        r, ra = self.FX.shape[1], self.FA.shape[1]
        out = np.empty((FQ.shape[0], actions.shape[0], c.shape[1]))
        for j in range(actions.shape[0]):
            if self.combine == "product":
                coef = np.einsum("str,t->sr", c.reshape(r, ra, -1), FAq[j])
                out[:, j, :] = FQ @ coef
            else:
                out[:, j, :] = FQ @ c[:r] + FAq[j] @ c[r:]
        return out

    def data_features_times(self, W: np.ndarray) -> np.ndarray:
        """``Φ_Y(X, A) W`` for W (rank, k): (m, k)."""
        r, ra = self.FX.shape[1], self.FA.shape[1]
        if self.combine == "product":
            W3 = W.reshape(r, ra, -1)
            return sum(self.FA[:, t : t + 1] * (self.FX @ W3[:, t, :]) for t in range(ra))
        return self.FX @ W[:r] + self.FA @ W[r:]


def _pair_gram_features(FX: np.ndarray, FA: np.ndarray, combine: str) -> np.ndarray:
    """``Φ_YᵀΦ_Y`` without forming Φ_Y (row blocks bound the temporaries)."""
    m, r = FX.shape
    ra = FA.shape[1]
    if combine == "product":
        G = np.zeros((r, ra, r, ra))
        for sl in row_blocks(m, r, DEFAULT_BLOCK_BYTES):
            fx, fa = FX[sl], FA[sl]
            for t in range(ra):
                for u in range(t, ra):
                    w = fa[:, t] * fa[:, u]
                    if not np.any(w):
                        continue
                    blk = fx.T @ (w[:, None] * fx)
                    G[:, t, :, u] += blk
                    if u != t:
                        G[:, u, :, t] += blk
        return G.reshape(r * ra, r * ra)
    top = np.hstack([FX.T @ FX, FX.T @ FA])
    bottom = np.hstack([FA.T @ FX, FA.T @ FA])
    return np.vstack([top, bottom])


def _phi_t(FX: np.ndarray, FA: np.ndarray, V: np.ndarray, combine: str) -> np.ndarray:
    """``Φ_Yᵀ V`` without forming Φ_Y: (rank, R)."""
    if combine == "product":
        parts = [FX.T @ (FA[:, t : t + 1] * V) for t in range(FA.shape[1])]  # each (r, R)
        return np.stack(parts, axis=1).reshape(FX.shape[1] * FA.shape[1], V.shape[1])
    return np.vstack([FX.T @ V, FA.T @ V])
