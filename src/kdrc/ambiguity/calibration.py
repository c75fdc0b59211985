"""A radius from data: bootstrap of the conditional mean embedding's error.

``bootstrap_radius`` resamples the m transitions with replacement B times,
refits the embedding on each resample with the same kernel and λ, and measures
the RKHS distance between the resampled and the original embedding at a set
of query state-action pairs,

    d_b(y) = ‖ψ̂*_b(y) − ψ̂(y)‖_H = sqrt((w*_b − β)ᵀ L (w*_b − β)),

where β are the original weights, ``w*_b`` the resample's weights carried
back to the original sample indices (duplicates summed), and L the output
kernel's Gram matrix at the next states (used through a low-rank factor,
``L ≈ F Fᵀ``, so ``d = ‖Fᵀ(w* − β)‖``: Gram algebra, no sampling of functions).
The radius is the (1 − δ) quantile of ``max_y d_b(y)`` over replicates
(``uniform``, the default) or, per query, of ``d_b(y)``.

What it is: an estimate of the sampling variability of ψ̂ — the bootstrap's
approximation of the (1 − δ) quantile of ``sup_y ‖ψ̂(y) − E ψ̂(y)‖`` over data
sets of size m, at the queried pairs.  What it is not: a finite-sample
guarantee; it does not see the bias of ψ̂ (from λ, the kernel and the
normalisation), which the bootstrap cannot measure, nor points far from the
queried ones.  Whether the robust values it produces cover the truth is
measured, not assumed: see ``benchmarks/coverage.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from kdrc.core.errors import InputError
from kdrc.kernels.lowrank import pivoted_cholesky


@dataclass(frozen=True)
class RadiusCalibration:
    """Outcome of :func:`bootstrap_radius`.

    Attributes
    ----------
    radius : float
        The chosen ε.
    confidence : float
        1 − δ.
    distances : (B, q) array
        Bootstrap distances per replicate and query pair.
    per_query : (q,) array
        The (1 − δ) quantile per query pair.
    uniform : bool
    replicates : int
    seed : int
    """

    radius: float
    confidence: float
    distances: np.ndarray
    per_query: np.ndarray
    uniform: bool
    replicates: int
    seed: int

    def to_dict(self) -> dict:
        """Summary for metadata (no large arrays)."""
        return {
            "radius": self.radius,
            "confidence": self.confidence,
            "uniform": self.uniform,
            "replicates": self.replicates,
            "seed": self.seed,
            "per_query_max": float(self.per_query.max()),
            "per_query_median": float(np.median(self.per_query)),
        }


def check_confidence(confidence: float) -> float:
    """``confidence = 1 − δ`` must lie in (0, 1)."""
    c = float(confidence)
    if not np.isfinite(c) or not 0.0 < c < 1.0:
        raise InputError(
            f"confidence (1 − δ) must lie strictly between 0 and 1, got {confidence!r}"
        )
    return c


def check_level(level: float, what: str) -> float:
    """A per-backup (or per-interval) miss probability α must lie in (0, 1); ``what``
    names it in the message (e.g. ``"per-backup"``)."""
    lv = float(level)
    if not np.isfinite(lv) or not 0.0 < lv < 1.0:
        raise InputError(
            f"level (the {what} miss probability α) must lie strictly between "
            f"0 and 1, got {level!r}"
        )
    return lv


def default_queries(cme, n: int = 40, seed: int = 0) -> np.ndarray:
    """A random subset of the data's states (where the embedding is supported)."""
    X = cme.transitions_.states
    rng = np.random.default_rng(seed)
    return X[rng.choice(X.shape[0], size=min(n, X.shape[0]), replace=False)]


def bootstrap_radius(
    cme,
    actions,
    *,
    confidence: float = 0.95,
    replicates: int = 100,
    queries: np.ndarray | None = None,
    uniform: bool = True,
    seed: int = 0,
    rank_tol: float = 1e-8,
) -> RadiusCalibration:
    """Choose ε as a bootstrap quantile of the CME's error (see the module docstring).

    Parameters
    ----------
    cme : ConditionalMeanEmbedding
        A fitted embedding; each replicate is refitted with its kernel and λ.
    actions : (M, p) array
        Query actions (every query state is paired with each).
    confidence : float
        1 − δ, in (0, 1).
    replicates : int
        Number of bootstrap resamples B.
    queries : (q, d) array, optional
        Query states; default: 40 random data states.
    uniform : bool
        Quantile of the max over queries (True) or the max of per-query quantiles.
    seed : int
    """
    confidence = check_confidence(confidence)
    if int(replicates) != replicates or replicates < 2:
        raise InputError(f"replicates must be an integer >= 2, got {replicates!r}")
    tr = cme.transitions_
    m = tr.m
    Q = default_queries(cme, seed=seed) if queries is None else np.asarray(queries, float)
    acts = np.asarray(actions, dtype=float).reshape(len(actions), -1)
    F, _ = pivoted_cholesky(cme.output_kernel_, tr.next_states, tol=rank_tol, max_rank=min(m, 2000))
    base = cme.weights(Q, acts).reshape(-1, m)  # (q·M, m)
    refit = replace(
        cme,
        kernel=cme.kernel_,
        regularization=cme.lambda_eff_,
        convention="unscaled",
        bandwidth=None,
    )
    rng = np.random.default_rng(seed)
    D = np.empty((int(replicates), base.shape[0]))
    for b in range(int(replicates)):
        idx = rng.integers(0, m, size=m)
        boot = replace(refit).fit(tr.subset(idx))
        Wb = boot.weights(Q, acts).reshape(-1, m)  # weights on the resample's indices
        carried = np.zeros_like(base)
        for row in range(base.shape[0]):
            carried[row] = np.bincount(idx, weights=Wb[row], minlength=m)
        D[b] = np.linalg.norm((carried - base) @ F, axis=1)
    per_query = np.quantile(D, confidence, axis=0)
    radius = float(np.quantile(D.max(axis=1), confidence)) if uniform else float(per_query.max())
    return RadiusCalibration(radius, confidence, D, per_query, uniform, int(replicates), seed)
