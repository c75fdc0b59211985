"""Cell probabilities of independent noise coordinates on a tensor grid, and their contraction.

The machinery of :func:`kdrc.reference.grid_nd.grid_dp_nd`: the 1-D noise laws
of a system's coordinates, one :class:`_Axis` per coordinate (its cells, cdf
and the band of cells the noise reaches), banded rows (:class:`_Banded`) and
the expectation of a grid value, ``E[V(cell of x+)]``, as one (banded) matrix
product and batched row-wise contractions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import special

from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.core.validation import check_finite
from kdrc.reference._common import _noise_window

#: Bytes of the temporaries of one chunk of source cells.
_ND_CHUNK_BYTES = 32 * 1024**2


def _marginals(system, dim: int) -> tuple[Any, ...]:
    """The 1-D noise laws of the coordinates of an additive-noise system."""
    noise = getattr(system, "noise", None)
    marg = getattr(noise, "marginals", None)
    if marg is not None:
        marg = tuple(marg)
        if len(marg) != dim:
            raise ShapeError(f"the noise has {len(marg)} coordinates, the state {dim}")
    elif noise is not None and callable(getattr(noise, "cdf", None)):
        marg = (noise,) * dim  # one univariate law applied to every coordinate
    else:
        raise InputError(
            "grid_dp_nd needs noise with independent coordinates: system.noise.marginals "
            "(a sequence of scipy univariate laws) or a univariate law with cdf"
        )
    for m in marg:
        if not callable(getattr(m, "cdf", None)):
            raise InputError("every noise marginal needs a cdf")
    return marg


def _means(system, X: np.ndarray, action: np.ndarray) -> np.ndarray:
    f = np.asarray(system.mean_next(X, action[None, :]), dtype=float)
    if f.shape != X.shape:
        raise ShapeError(f"system.mean_next returned shape {f.shape} for states {X.shape}")
    check_finite(f, "system.mean_next")
    return f


def _cdf_fn(marginal) -> Callable[[np.ndarray], np.ndarray]:
    """The marginal's cdf; ``scipy.special.ndtr`` directly for a frozen normal (2x faster)."""
    dist = getattr(marginal, "dist", None)
    if getattr(dist, "name", None) == "norm":
        loc, scale = float(marginal.mean()), float(marginal.std())
        return lambda z: special.ndtr((z - loc) / scale)
    return lambda z: np.asarray(marginal.cdf(z), dtype=float)


@dataclass(frozen=True, eq=False)
class _Axis:
    """One coordinate of the grid: edges, noise cdf and the noise's mass window."""

    edges: np.ndarray
    cdf: Callable[[np.ndarray], np.ndarray]
    window: tuple[float, float]
    clamp: bool

    @property
    def cells(self) -> int:
        return self.edges.shape[0] - 1

    def band(self, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell probabilities on the band of cells the noise reaches from each mean.

        ``P[s, k] = cdf(e_{j0_s + k + 1} - mu_s) - cdf(e_{j0_s + k} - mu_s)``; outside
        the band the mass is below ``2 * _TAIL`` (zero for a compact noise).

        Returns
        -------
        band : (n, K) array
        j0 : (n,) int array
            First cell of each row's band.
        """
        cells = self.cells
        e = self.edges.astype(float).copy()
        if self.clamp:
            e[0], e[-1] = -np.inf, np.inf
        lo_w, hi_w = self.window
        if np.isfinite(hi_w - lo_w) and mu.size:
            h = (self.edges[-1] - self.edges[0]) / cells
            ja = np.floor((mu + lo_w - self.edges[0]) / h)
            jb = np.floor((mu + hi_w - self.edges[0]) / h)
            K = int(min(cells, np.max(jb - ja) + 3))
            j0 = np.clip(ja - 1, 0, cells - K).astype(np.int64)
        else:
            K, j0 = cells, np.zeros(mu.shape[0], dtype=np.int64)
        C = self.cdf(e[j0[:, None] + np.arange(K + 1)[None, :]] - mu[:, None])
        P = np.diff(C, axis=1)
        if not np.all(np.isfinite(P)):
            raise NumericalError("the noise cdf returned a non-finite value")
        return np.clip(P, 0.0, 1.0, out=P), j0

    def dense(self, mu: np.ndarray) -> np.ndarray:
        """Cell probabilities (n, cells)."""
        P, j0 = self.band(mu)
        if P.shape[1] == self.cells:
            return P
        out = np.zeros((mu.shape[0], self.cells))
        np.put_along_axis(out, j0[:, None] + np.arange(P.shape[1])[None, :], P, axis=1)
        return out

    def width(self) -> int:
        """Number of cells of a row's band (``cells`` for a noise of unbounded window)."""
        lo_w, hi_w = self.window
        if not np.isfinite(hi_w - lo_w):
            return self.cells
        h = (self.edges[-1] - self.edges[0]) / self.cells
        return int(min(self.cells, np.ceil((hi_w - lo_w) / h) + 3))

    def first(self, mu: np.ndarray) -> np.ndarray | _Banded:
        """Cell probabilities for the first (matrix-product) contraction: banded rows
        grouped by their first cell when the band is narrow, else dense."""
        P, j0 = self.band(mu)
        if 2 * P.shape[1] > self.cells:
            return self.dense(mu)
        order = np.argsort(j0, kind="stable")
        js = j0[order]
        cut = np.flatnonzero(np.diff(js)) + 1
        starts = np.concatenate([[0], cut, [js.size]])
        return _Banded(P[order], order, starts, js[starts[:-1]], (mu.shape[0], self.cells))


@dataclass(frozen=True, eq=False)
class _Banded:
    """Rows whose probabilities lie on ``K`` consecutive cells, grouped by the first cell.

    ``self @ V`` is then one small matrix product per group, ``P_g (n_g, K) @
    V[j0_g : j0_g + K]``: ``K / cells`` of the dense work.
    """

    P: np.ndarray  # (n, K), rows sorted by first cell
    order: np.ndarray  # (n,) original row of each sorted row
    starts: np.ndarray  # (g + 1,) group boundaries in the sorted rows
    j0: np.ndarray  # (g,) first cell of each group
    shape: tuple[int, int]

    @property
    def nbytes(self) -> int:
        return self.P.nbytes + self.order.nbytes + self.starts.nbytes + self.j0.nbytes

    def __matmul__(self, V: np.ndarray) -> np.ndarray:
        out = np.empty((self.shape[0], V.shape[1]))
        K = self.P.shape[1]
        for a, b, j in zip(self.starts[:-1], self.starts[1:], self.j0, strict=True):
            out[self.order[a:b]] = self.P[a:b] @ V[j : j + K]
        return out


def _axes(system, edges: tuple[np.ndarray, ...], clamp: bool) -> tuple[_Axis, ...]:
    marg = _marginals(system, len(edges))
    return tuple(
        _Axis(e, _cdf_fn(m), _noise_window(m), clamp) for e, m in zip(edges, marg, strict=True)
    )


def _axis_order(axes: tuple[_Axis, ...]) -> tuple[int, ...]:
    """Contraction order: the axis with the narrowest relative band first."""
    first = int(np.argmin([ax.width() / ax.cells for ax in axes]))
    return (first, *[i for i in range(len(axes)) if i != first])


def _factors(axes: tuple[_Axis, ...], mu: np.ndarray, order: tuple[int, ...]) -> list:
    """Cell-probability factors of the rows of ``mu``, in contraction ``order``."""
    return [axes[order[0]].first(mu[:, order[0]])] + [axes[i].dense(mu[:, i]) for i in order[1:]]


def _contract(factors: list, V: np.ndarray) -> np.ndarray:
    """``sum_{j1..jd} V[j1, ..., jd] prod_i factors[i][s, j_i]`` for each row s.

    ``V`` has its axes in the factors' order.  The first contraction is one
    (banded or dense) matrix product; the rest are batched row-wise
    contractions (the cell probabilities of independent noise coordinates form
    a rank-1 tensor per source cell).
    """
    s = factors[0].shape[0]
    T = factors[0] @ V.reshape(V.shape[0], -1)  # (s, n2 * ... * nd)
    for P in factors[1:-1]:
        T = np.einsum("sjr,sj->sr", T.reshape(s, P.shape[1], -1), P)
    if len(factors) > 1:
        return np.einsum("sj,sj->s", T, factors[-1])
    return T.reshape(s)


def _chunk_rows(shape: tuple[int, ...]) -> int:
    per_row = 8 * (int(np.prod(shape[1:])) + sum(shape) + 2 * len(shape))
    return max(1, _ND_CHUNK_BYTES // per_row)


def _expect_nd(mu: np.ndarray, axes: tuple[_Axis, ...], V: np.ndarray) -> np.ndarray:
    """``E[V(cell of x+)]`` for next-state means ``mu`` (n, d), in row chunks."""
    order = _axis_order(axes)
    Vp = np.ascontiguousarray(np.transpose(V, order))
    out = np.empty(mu.shape[0])
    step = _chunk_rows(Vp.shape)
    for s in range(0, mu.shape[0], step):
        sl = slice(s, min(s + step, mu.shape[0]))
        out[sl] = _contract(_factors(axes, mu[sl], order), Vp)
    return out
