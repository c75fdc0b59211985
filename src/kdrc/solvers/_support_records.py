"""What the support solvers share: input checks, the radius floor and the result record.

Used by :class:`~kdrc.solvers.mmd_support.SupportProblem` and
:class:`~kdrc.solvers.support_path.SupportPath`: the kernel factor of the
support (:func:`_as_factor`), the checks of ``solve``'s arguments, the
conservative side of a bound, and :class:`SupportSolution`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from kdrc.core.errors import InputError, ShapeError

if TYPE_CHECKING:
    from kdrc.solvers._support_problem import SupportProblem

#: Smallest radius solved (a numerical floor: thinner balls defeat the IPM).
RADIUS_FLOOR = 1e-7
Sense = Literal["inf", "sup"]
OnInfeasible = Literal["restore", "nan", "raise"]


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
