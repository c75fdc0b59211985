"""Worst-case expectations over a moment-based ambiguity set on a finite support.

The moment set of Yang (2018), restricted to distributions ``μ`` on the support
points ``z_1..z_m`` (recorded next states) around a nominal mean ``m̂`` and
covariance ``Σ̂`` of the next state at a query ``(x, a)``::

    D_{b,c} = { μ ∈ Δ_m :  |E_μ[z] − m̂| <= b  (componentwise),
                           E_μ[(z − m̂)(z − m̂)ᵀ] ⪯ c Σ̂ }.

``inf`` (or ``sup``) of ``E_μ[v] = Σ_j μ_j v_j`` over ``D_{b,c}``:

* ``d = 1``: a linear programme in ``μ`` (one equality, three inequalities),
  solved exactly for all queries at once (``batch="simplex"``, the default):
  a revised simplex on the four rows, vectorised over the queries, with
  column generation over the sorted support.  Its dual is a two-variable
  concave maximisation: for every ``α`` and ``κ >= 0``
  ``inf >= D(α, κ) = min_j [v_j + α d_j + κ d_j²] − b|α| − κ c σ̂²``
  (``d_j = z_j − m̂``), with equality at the optimum; an optimal ``μ`` has at
  most three atoms.  Pricing evaluates ``D`` at the simplex duals over all
  support points, skipping blocks of sorted points whose lower bound
  (least value plus least of the quadratic over the block) cannot improve
  it, so every returned value is *certified*: it is the value of a feasible
  ``μ`` (the returned weights) and a dual point bounds it from the other
  side within ``tol`` (1e-9 of the range of ``v`` by default; the
  ``bound`` and ``gap`` of :class:`MomentSolution`).  Queries are taken in
  order of ``m̂``: every 32nd, then every 4th, then the rest, each starting
  from the optimal basis of its nearest solved neighbour (or, with a
  :class:`MomentWarmStart`, from the previous call's); a query the simplex
  does not certify is re-solved by HiGHS (:func:`scipy.optimize.linprog`,
  also ``batch="loop"``, the reference).
* ``d > 1``: the covariance bound is a linear matrix inequality in ``μ``.
  ``method="directions"`` (the default without cvxpy) imposes it only along a
  finite set of unit directions ``u`` (the eigenvectors of ``Σ̂`` and the
  normalised sums and differences of pairs of them, plus optional random ones):
  ``Σ_j μ_j (uᵀ(z_j − m̂))² <= c uᵀΣ̂u``.  These are *necessary* conditions for
  the LMI, so the feasible set is an **outer** approximation of ``D_{b,c}``:
  the infimum is lower (and the supremum higher) than the exact one.  For a
  safety probability computed as a worst-case infimum this is the
  *conservative* side (a lower bound of the exact robust value stays a lower
  bound); an inner (sufficient) approximation would be optimistic.  With more
  directions the relaxation tightens monotonically to the exact set.
  ``method="sdp"`` solves the exact LMI with cvxpy (Clarabel or SCS).

Infeasibility: ``D_{b,c}`` is empty when no distribution on the support has a
mean within ``b`` of ``m̂`` and second moments within ``c Σ̂`` (e.g. ``m̂``
outside the hull of the support, or a support too coarse near ``m̂``).  With
``on_infeasible="restore"`` (default) the set is enlarged minimally: ``b`` is
replaced by ``b + t σ`` and ``c`` by ``c + t`` (``σ`` the per-dimension nominal
standard deviations), with the smallest ``t >= 0`` that makes it non-empty
(in closed form for ``d = 1``, from the least second moment of a
distribution on the support with the mean tolerance ``b + t σ``; one extra LP
for ``d > 1``), enlarged by a relative 1e-9 (plus 1e-12) against rounding,
which is conservative in both senses; ``"nan"`` returns
NaN and ``"raise"`` raises :class:`~kdrc.core.errors.InputError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.solvers._moment_1d import MomentWarmStart, _lp_1d
from kdrc.solvers._moment_highs import _block_cg, _phase1, _solve_one

__all__ = ["MomentSolution", "MomentWarmStart", "moment_directions", "moment_worst_case"]

Sense = Literal["inf", "sup"]
Method = Literal["auto", "lp", "directions", "sdp"]
Batch = Literal["auto", "simplex", "block", "loop"]


@dataclass(frozen=True)
class MomentSolution:
    """Detailed result of :func:`moment_worst_case` (``full_output=True``).

    Attributes
    ----------
    values : (q,) array
        Worst-case expectations.
    weights : (q, m) array
        Optimal distributions on the support.
    relax : (q,) array
        The restoration ``t`` (0 where the set was non-empty).
    method : str
        ``"lp"``, ``"directions"`` or ``"sdp"``.
    bound : (q,) array or None
        ``batch="simplex"`` (the exact ``d = 1`` LP): a certificate of each
        value from the other side, the dual bound ``D(α, κ)`` (a lower bound
        of the infimum for ``sense="inf"``, an upper bound of the supremum for
        ``"sup"``); ``values`` are attained by the feasible ``weights``, so the
        exact optimum lies between the two.
    gap : (q,) array or None
        ``|values − bound|``, at most ``tol`` times the range of ``v``.
    """

    values: np.ndarray
    weights: np.ndarray
    relax: np.ndarray
    method: str
    bound: np.ndarray | None = None
    gap: np.ndarray | None = None


def moment_directions(cov: np.ndarray, n_random: int = 0, seed: int = 0) -> np.ndarray:
    """Unit directions for the directional relaxation of ``E[(z−m̂)(z−m̂)ᵀ] ⪯ c Σ̂``.

    The eigenvectors ``e_i`` of ``cov``, the normalised ``(e_i ± e_j)/√2`` for
    ``i < j``, and ``n_random`` random unit vectors (seeded).

    Returns
    -------
    (n_dir, d) array
    """
    cov = np.asarray(cov, dtype=float)
    d = cov.shape[0]
    _, E = np.linalg.eigh(0.5 * (cov + cov.T))
    dirs = [E[:, i] for i in range(d)]
    for i in range(d):
        for j in range(i + 1, d):
            dirs.append((E[:, i] + E[:, j]) / np.sqrt(2.0))
            dirs.append((E[:, i] - E[:, j]) / np.sqrt(2.0))
    if n_random > 0:
        R = np.random.default_rng(seed).standard_normal((n_random, d))
        dirs.extend(R / np.linalg.norm(R, axis=1, keepdims=True))
    return np.asarray(dirs)


def _check(v, Z, mean, cov, b, c):
    v = np.asarray(v, dtype=float).reshape(-1)
    Z = np.asarray(Z, dtype=float)
    if Z.ndim == 1:
        Z = Z[:, None]
    if Z.ndim != 2:
        raise ShapeError(f"Z must be (m, d) or (m,), got shape {Z.shape}")
    m, d = Z.shape
    if v.shape != (m,):
        raise ShapeError(f"v must have {m} entries (one per support point), got {v.shape}")
    mean = np.asarray(mean, dtype=float)
    if mean.ndim == 0:
        mean = mean.reshape(1, 1)
    elif mean.ndim == 1:
        mean = mean[:, None] if d == 1 else mean[None, :]
    if mean.ndim != 2 or mean.shape[1] != d:
        raise ShapeError(f"mean must be (q, {d}), got shape {np.shape(mean)}")
    q = mean.shape[0]
    cov = np.asarray(cov, dtype=float)
    if d == 1 and cov.ndim <= 1:
        cov = np.broadcast_to(cov.reshape(-1, 1, 1), (q, 1, 1)) if cov.size > 1 else cov
    if cov.ndim == 0:
        cov = cov.reshape(1, 1)
    if cov.ndim == 2:
        cov = np.broadcast_to(cov, (q, d, d))
    if cov.shape != (q, d, d):
        raise ShapeError(f"cov must be ({d}, {d}) or ({q}, {d}, {d}), got shape {cov.shape}")
    for name, arr in (("v", v), ("Z", Z), ("mean", mean), ("cov", cov)):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name} contains non-finite values")
    b_arr = np.asarray(b, dtype=float)
    if not np.all(np.isfinite(b_arr)) or np.any(b_arr < 0):
        raise InputError(f"b must be >= 0 (mean tolerance), got {b!r}")
    b_arr = np.broadcast_to(b_arr, (d,)).astype(float) if b_arr.ndim <= 1 else None
    if b_arr is None:
        raise ShapeError(f"b must be a scalar or a length-{d} vector")
    c = float(c)
    if not np.isfinite(c) or c < 1.0:
        raise InputError(f"c must be >= 1 (covariance inflation factor), got {c!r}")
    sym = np.abs(cov - cov.transpose(0, 2, 1)).max(initial=0.0)
    if sym > 1e-8 * max(1.0, float(np.abs(cov).max(initial=0.0))):
        raise InputError("cov must be symmetric")
    ev = np.linalg.eigvalsh(cov)
    if np.any(ev[:, 0] <= 0):
        raise InputError("cov must be positive definite (every query)")
    return v, Z, mean, np.ascontiguousarray(cov), b_arr, c


def _solve_sdp(vs, Z, mean_i, cov_i, b, c):  # pragma: no cover - needs cvxpy
    import cvxpy as cp

    m = Z.shape[0]
    D = Z - mean_i[None, :]
    mu = cp.Variable(m, nonneg=True)
    S = sum(mu[j] * np.outer(D[j], D[j]) for j in range(m))
    cons = [cp.sum(mu) == 1, cp.abs(D.T @ mu) <= b, c * cov_i - S >> 0]
    prob = cp.Problem(cp.Minimize(vs @ mu), cons)
    solvers = cp.installed_solvers()
    solver = "CLARABEL" if "CLARABEL" in solvers else ("SCS" if "SCS" in solvers else None)
    prob.solve(solver=solver)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    return np.clip(np.asarray(mu.value, dtype=float), 0.0, None)


def moment_worst_case(
    v,
    Z,
    mean,
    cov,
    b: float,
    c: float,
    *,
    sense: Sense = "inf",
    method: Method = "auto",
    directions: np.ndarray | None = None,
    batch: Batch = "auto",
    block_size: int = 256,
    on_infeasible: Literal["restore", "nan", "raise"] = "restore",
    full_output: bool = False,
    tol: float = 1e-9,
    warm: MomentWarmStart | None = None,
) -> np.ndarray | MomentSolution:
    """Worst-case expectation of ``v`` over the moment set ``D_{b,c}`` on a finite support.

    Parameters
    ----------
    v : (m,) array
        Function values on the support points.
    Z : (m, d) or (m,) array
        Support points (e.g. recorded next states).
    mean : (q, d), (q,) (d = 1) or (d,) array
        Nominal means ``m̂`` of the queries.
    cov : (q, d, d), (d, d), (q,) or scalar (d = 1)
        Nominal covariances ``Σ̂`` (positive definite).
    b : float or (d,) array
        Mean tolerance (>= 0), componentwise.
    c : float
        Covariance inflation (>= 1).
    sense : {"inf", "sup"}
    method : {"auto", "lp", "directions", "sdp"}
        ``"auto"``: the exact LP for ``d = 1``, the directional relaxation for
        ``d > 1``.  ``"sdp"`` needs cvxpy.
    directions : (n_dir, d) array, optional
        Unit directions for ``"directions"`` (default :func:`moment_directions`
        of each query's ``cov``).
    batch : {"auto", "simplex", "block", "loop"}
        How the LPs are solved.  ``"simplex"`` (the ``"auto"`` choice for the
        exact ``d = 1`` LP): a revised simplex on the four-row LP, vectorised
        over all queries, with column generation over the sorted support
        (pricing skips blocks of support points by a bound); each value is
        certified by a feasible distribution and a dual bound within ``tol``
        (see the module docstring), and a query it does not certify is re-solved
        by HiGHS.  ``"block"`` (the ``"auto"`` choice for ``d > 1``): column
        generation with the restricted LPs of ``block_size`` queries solved as
        one sparse block-diagonal HiGHS LP.  ``"loop"``: one HiGHS LP over the
        whole support per query (the reference).
    on_infeasible : {"restore", "nan", "raise"}
        See the module docstring.
    full_output : bool
        Return a :class:`MomentSolution` instead of the values.
    tol : float
        ``batch="simplex"``: the certified gap between each value and its dual
        bound, relative to the range of ``v``.
    warm : MomentWarmStart, optional
        ``batch="simplex"``: start from the optimal bases of the previous call
        made with the same object (same support and means), and store this
        call's.  Speed only; the certified values do not depend on it beyond
        ``tol``.

    Returns
    -------
    (q,) array or MomentSolution

    Raises
    ------
    InputError
        If ``b < 0``, ``c < 1``, shapes disagree, ``cov`` is not positive
        definite, or (``on_infeasible="raise"``) a set is empty.
    """
    if sense not in ("inf", "sup"):
        raise InputError(f"sense must be 'inf' or 'sup', got {sense!r}")
    if method not in ("auto", "lp", "directions", "sdp"):
        raise InputError(f"method must be 'auto', 'lp', 'directions' or 'sdp', got {method!r}")
    if batch not in ("auto", "simplex", "block", "loop"):
        raise InputError(f"batch must be 'auto', 'simplex', 'block' or 'loop', got {batch!r}")
    if on_infeasible not in ("restore", "nan", "raise"):
        raise InputError(
            f"on_infeasible must be 'restore', 'nan' or 'raise', got {on_infeasible!r}"
        )
    tol = float(tol)
    if not np.isfinite(tol) or tol <= 0:
        raise InputError(f"tol must be > 0, got {tol!r}")
    v, Z, means, covs, b_arr, c = _check(v, Z, mean, cov, b, c)
    m, d = Z.shape
    q = means.shape[0]
    if method == "auto":
        method = "lp" if d == 1 else "directions"
    if method == "lp" and d > 1:
        raise InputError("method='lp' is exact only for d = 1; use 'directions' or 'sdp'")
    if batch == "auto":
        batch = "simplex" if method == "lp" else "block"
    if batch == "simplex" and method != "lp":
        raise InputError("batch='simplex' solves the exact d = 1 LP (method='lp')")
    vs = v if sense == "inf" else -v
    if batch == "simplex":
        vals, atoms, wts, dense, relax, bound = _lp_1d(
            vs, Z[:, 0], means[:, 0], covs[:, 0, 0], float(b_arr[0]), c, on_infeasible, tol, warm
        )
        lo, hi = float(vs.min()), float(vs.max())
        vals = np.clip(vals, lo, hi)
        gap = np.abs(vals - bound)
        if sense == "sup":
            vals, bound = -vals, -bound
        if not full_output:
            return vals
        weights = np.zeros((q, m))
        rows = np.repeat(np.arange(q), 4)
        keep = atoms.ravel() >= 0
        np.add.at(weights, (rows[keep], atoms.ravel()[keep]), wts.ravel()[keep])
        for i, x in dense.items():
            weights[i] = x
        return MomentSolution(
            values=vals, weights=weights, relax=relax, method=method, bound=bound, gap=gap
        )
    values = np.full(q, np.nan)
    weights = np.zeros((q, m)) if full_output else None
    relax = np.zeros(q)
    fixed_dirs = None if directions is None else np.asarray(directions, dtype=float)
    if fixed_dirs is not None:
        if fixed_dirs.ndim != 2 or fixed_dirs.shape[1] != d:
            raise ShapeError(f"directions must be (n_dir, {d}), got {fixed_dirs.shape}")
        fixed_dirs = fixed_dirs / np.linalg.norm(fixed_dirs, axis=1, keepdims=True)

    def dirs_for(i):
        if d == 1 and method == "lp":
            return None
        return fixed_dirs if fixed_dirs is not None else moment_directions(covs[i])

    def keep_weights(i, w):
        if weights is not None:
            weights[i] = w

    if method == "sdp":
        for i in range(q):
            w = _solve_sdp(vs, Z, means[i], covs[i], b_arr, c)
            if w is None:
                if on_infeasible == "raise":
                    raise InputError(f"query {i}: the moment set is empty (SDP infeasible)")
                continue
            w = w / w.sum()
            keep_weights(i, w)
            values[i] = float(vs @ w)
    else:
        pending = list(range(q))
        if batch == "block":
            for start in range(0, q, max(1, int(block_size))):
                idx = np.arange(start, min(start + block_size, q))
                dirs_b = None
                if not (d == 1 and method == "lp"):
                    dirs_b = np.stack([dirs_for(i) for i in idx])
                W, val, infeas = _block_cg(vs, Z, means[idx], covs[idx], b_arr, c, dirs_b)
                ok = ~infeas
                if weights is not None:
                    weights[idx[ok]] = W[ok]
                values[idx[ok]] = val[ok]
        for i in [p for p in pending if np.isnan(values[p])]:
            dirs = dirs_for(i)
            res = _solve_one(vs, Z, means[i], covs[i], b_arr, c, dirs)
            if res.status == 2:  # infeasible
                if on_infeasible == "raise":
                    raise InputError(
                        f"query {i}: no distribution on the support satisfies the moment "
                        f"constraints (b={b!r}, c={c!r}, mean={means[i].tolist()})"
                    )
                if on_infeasible == "nan":
                    continue
                t = _phase1(Z, means[i], covs[i], b_arr, c, dirs)
                relax[i] = t * (1.0 + 1e-9) + 1e-12
                sig = np.sqrt(np.diag(covs[i]))
                res = _solve_one(
                    vs, Z, means[i], covs[i], b_arr + relax[i] * sig, c + relax[i], dirs
                )
            if res.status != 0:
                raise NumericalError(f"query {i}: moment LP failed: {res.message}")
            keep_weights(i, res.x)
            values[i] = float(res.x @ vs)
    lo, hi = float(vs.min()), float(vs.max())
    values = np.where(np.isnan(values), np.nan, np.clip(values, lo, hi))
    if sense == "sup":
        values = -values
    if full_output:
        return MomentSolution(values=values, weights=weights, relax=relax, method=method)
    return values
