"""Construction (b): the CME abstracted to an interval MDP on cells, solved robustly.

:func:`solve_imdp` partitions the safe box ``S`` into a regular grid of cells and adds
absorbing sinks: *outside* (value 0: the state left ``S``) and, for reach-avoid,
*target* (value 1: the target was reached).  For each cell ``c`` and action ``a`` the
embedding's weights β(x, a) at several points ``x`` of the cell (every combination of
``cell_points`` evenly spaced coordinates per axis, ends included, and the centre) are
clipped at 0, renormalised and summed per successor (the data's next states binned:
the cell they fall in, else a sink), giving cell masses ``p̂(c' | x, a)``; with the Kish
effective size ``n_eff = (Σβ)² / Σβ²`` of those weights each mass gets a two-sided
Clopper–Pearson interval at the per-interval level α
(:func:`kdrc.solvers.interval.cp_interval`).  Across the points of the cell the
interval is the hull: ``l = min_x l(x)``, ``u = max_x u(x)``, meant to hold for every
``x`` in the cell, not only the points.

Robust value iteration on the cells (Gracia & Lahijanian 2025; IntervalMDP.jl) then
takes at each stage and (cell, action) the worst law of the interval polytope by
O-maximisation (:func:`kdrc.solvers.interval.omax`) and the best action per cell,
ties broken by the nominal cell model's Q-value (the masses at the centre, its own
values).  The robust value
at a state is the value of its cell (0 outside ``S``; 1 in the target for
reach-avoid); the policy is piecewise constant on the cells.

Why it bounds the truth (when every interval holds): by induction, if ``V_{k+1}(c)``
lies below the true value of the policy at every ``x ∈ c``, then at ``x ∈ c`` the true
law of the successor cell lies in the interval polytope, so
``V^π_k(x) ≥ Σ_c' T(c' | x, a) V_{k+1}(c') ≥ min_{p ∈ P(c, a)} Σ p V_{k+1} = V_k(c)``.
The intervals are not simultaneous: as for ``calibrated`` the per-interval level is
calibrated to the final coverage, by measurement (``benchmarks/coverage.py``), not
derived; see ``docs/certificates.md``.

Safety and reach-avoid problems with a :class:`~kdrc.core.problems.Box` safe set only
(the cells tile it); cost problems are refused.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import sparse

from kdrc.ambiguity.calibrated import backup_level, min_transitions
from kdrc.ambiguity.calibration import check_confidence, check_level
from kdrc.core.errors import InputError
from kdrc.core.problems import Box, Problem, ReachAvoidProblem, SafetyProblem
from kdrc.core.provenance import run_metadata
from kdrc.core.validation import as_matrix, check_is_fitted
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import Delta
from kdrc.solvers.band import kish
from kdrc.solvers.interval import cp_interval, omax

__all__ = ["MAX_CELLS", "IMDPResult", "IntervalMDP", "solve_imdp"]

#: Default cap on the number of cells: the abstraction keeps two (C, M, C + 2) float64
#: arrays of interval bounds (2 · 2500 · 2 · 2502 · 8 B ≈ 200 MB at C = 2500, M = 2).
MAX_CELLS = 2500

#: Cells whose points are solved at a time (bounds the query Gram and weights held).
BLOCK = 256

CONSTRUCTION = (
    "interval MDP on cells: Clopper-Pearson intervals (Kish n_eff of the CME weights) on "
    "the cell masses, hull over points of each cell, O-maximisation"
)


@dataclass(frozen=True)
class IntervalMDP:
    """Specification of construction (b), the interval MDP on cells (see the module).

    Parameters
    ----------
    confidence : float
        Stated confidence in (0, 1) that the robust value lies below the true value of
        the returned policy.
    cells : int or tuple of int
        Cells per axis of the regular grid on the safe box (one int: every axis).
        Default 30: the best of 15, 30, 60, 120 on the TCL (docs/certificates.md);
        a resolution to choose by such a study for another system.
    level : float, optional
        Two-sided miss probability α in (0, 1) of each Clopper–Pearson interval; None
        (default): :func:`kdrc.ambiguity.calibrated.backup_level` of the confidence
        (the rule of ``calibrated``: 0.2 at 0.95).
    cell_points : int
        Evenly spaced points per axis of a cell, ends included (>= 2); the centre is
        always added.  The interval of a cell is the hull over all of them.
    max_cells : int
        Refuse grids with more cells than this (memory: see :data:`MAX_CELLS`).
    weights : {"clip", "signed"}
        How the signed CME weights become cell masses (see :func:`_masses`): clipped at 0
        and renormalised (default), or summed signed with negative sums set to 0.
    hull : {"box", "points"}
        ``"box"`` (default): one interval set per cell, ``[min_x l(x), max_x u(x)]`` over
        its points, meant to hold for every x in the cell.  ``"points"``: the set of each
        point kept, the worst case the minimum over the points (a union of polytopes,
        not their box hull): tighter, and it bounds the truth at every x whose law of
        the successor cell is a mixture of the points' laws (approximately so inside a
        small cell), not for every law in the box; it keeps one set per point (memory
        times the points per cell, which ``max_cells`` does not count).
    """

    confidence: float = 0.95
    cells: int | tuple[int, ...] = 30
    level: float | None = None
    cell_points: int = 3
    max_cells: int = MAX_CELLS
    weights: str = "clip"
    hull: str = "box"
    name: str = field(default="interval-mdp", init=False)

    def __post_init__(self) -> None:
        check_confidence(self.confidence)
        if self.level is not None:
            check_level(self.level, "per-interval")
        cells = (self.cells,) if np.ndim(self.cells) == 0 else tuple(self.cells)
        for c in cells:
            if isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 1:
                raise InputError(f"cells must be integers >= 1 per axis, got {self.cells!r}")
        object.__setattr__(self, "cells", cells[0] if len(cells) == 1 else cells)
        cp = self.cell_points
        if isinstance(cp, bool) or not isinstance(cp, int | np.integer) or cp < 2:
            raise InputError(f"cell_points must be an integer >= 2, got {cp!r}")
        if self.hull not in ("box", "points"):
            raise InputError(f"hull must be 'box' or 'points', got {self.hull!r}")
        if self.weights not in ("clip", "signed"):
            raise InputError(f"weights must be 'clip' or 'signed', got {self.weights!r}")
        mc = self.max_cells
        if isinstance(mc, bool) or not isinstance(mc, int | np.integer) or mc < 1:
            raise InputError(f"max_cells must be an integer >= 1, got {mc!r}")

    @property
    def alpha(self) -> float:
        """The per-interval level α used."""
        return float(self.level) if self.level is not None else backup_level(self.confidence)

    def shape(self, dim: int) -> tuple[int, ...]:
        """Cells per axis in ``dim`` dimensions (refusing too many cells)."""
        cells = (self.cells,) * dim if np.ndim(self.cells) == 0 else tuple(self.cells)
        if len(cells) != dim:
            raise InputError(
                f"cells = {self.cells!r} gives {len(cells)} axes; the states have {dim}"
            )
        total = math.prod(int(c) for c in cells)
        if total > self.max_cells:
            raise InputError(
                f"interval-mdp: cells = {self.cells!r} makes {total} cells, more than "
                f"max_cells = {self.max_cells} (the abstraction holds (cells, actions, "
                "cells + 2) interval bounds: memory grows with the square of the cell "
                "count); choose fewer cells per axis, or raise max_cells"
            )
        return tuple(int(c) for c in cells)


@dataclass(frozen=True, eq=False)
class IMDPResult:
    """Values and policy of the interval MDP on cells (piecewise constant on cells).

    Attributes
    ----------
    problem : SafetyProblem or ReachAvoidProblem
    spec : IntervalMDP
    lower, upper : (d,) arrays
        The box the cells tile (the safe set).
    shape : tuple of int
        Cells per axis (C = their product, in C order: the last axis fastest).
    cell_values : (N + 1, C) array
        Robust value of each cell at each stage.
    cell_policy : (N, C) int array
        Index into ``problem.actions`` of each cell's action at each stage.
    nominal_cell_values : (N + 1, C) array
        Optimal values of the nominal cell model (the masses at the cell centres).
    points : (G, d) array
        Output points; ``values`` (1, N + 1, G) and ``policy_index`` (1, N, G) there
        (the layout of :class:`~kdrc.control.result.DPResult`, one "radius").
    metadata, diagnostics : dict
        The construction, its level and grid; effective sizes and interval widths met.
    """

    problem: Problem
    spec: IntervalMDP
    lower: np.ndarray
    upper: np.ndarray
    shape: tuple[int, ...]
    cell_values: np.ndarray
    cell_policy: np.ndarray
    nominal_cell_values: np.ndarray
    points: np.ndarray
    values: np.ndarray
    policy_index: np.ndarray
    metadata: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)

    radii: tuple[float, ...] = (0.0,)

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    def cell_index(self, states) -> np.ndarray:
        """Flat cell index of each state (−1 outside the box): (n,)."""
        X = as_matrix(states, "states", self.lower.size)
        return _cell_index(X, self.lower, self.upper, self.shape)

    def _check_stage(self, stage, top: int) -> int:
        if isinstance(stage, bool) or int(stage) != stage or not 0 <= stage <= top:
            raise InputError(f"stage must be an integer in 0..{top}, got {stage!r}")
        return int(stage)

    def value(self, states, stage: int = 0) -> np.ndarray:
        """Robust value at ``states`` and ``stage``: its cell's value (0 outside the safe
        set; 1 in the target for reach-avoid, and at the terminal stage the problem's
        terminal value): (n,)."""
        k = self._check_stage(stage, self.horizon)
        X = as_matrix(states, "states", self.lower.size)
        terms = self.problem.terms(X)
        if k == self.horizon:
            return terms.terminal.astype(float)
        idx = self.cell_index(X)
        v = np.where(idx >= 0, self.cell_values[k][np.maximum(idx, 0)], 0.0)
        v = np.where(terms.inside, v, 0.0)
        if terms.target is not None:
            v = np.where(terms.target, 1.0, v)
        return v

    def policy(self, stage: int, states) -> np.ndarray:
        """Actions at ``stage`` (0..N-1): the action of each state's cell (states outside
        the box: the nearest cell's): (n, p)."""
        k = self._check_stage(stage, self.horizon - 1)
        X = as_matrix(states, "states", self.lower.size)
        Xc = np.clip(X, self.lower, self.upper)
        idx = _cell_index(Xc, self.lower, self.upper, self.shape)
        return self.problem.action_array[self.cell_policy[k][idx]]

    def policy_fn(self, radius: float | None = None) -> Callable[[int, np.ndarray], np.ndarray]:
        """The policy as a callable ``(stage, states) -> actions`` (for rollouts)."""
        return lambda stage, states: self.policy(stage, states)

    def __repr__(self) -> str:
        return (
            f"IMDPResult({type(self.problem).__name__}, horizon {self.horizon}, cells "
            f"{'×'.join(map(str, self.shape))}, level {self.spec.alpha:g}, "
            f"mean stage-0 cell value {self.cell_values[0].mean():.4f})"
        )


def _cell_index(X: np.ndarray, lower, upper, shape) -> np.ndarray:
    """Flat C-order cell index of each row of ``X`` (−1 outside the closed box)."""
    shape_a = np.asarray(shape)
    width = (np.asarray(upper) - np.asarray(lower)) / shape_a
    with np.errstate(invalid="ignore"):
        k = np.floor((X - lower) / width).astype(np.int64)
    k = np.minimum(k, shape_a - 1)  # the upper faces belong to the last cells
    inside = np.all((X >= lower) & (X <= upper), axis=1)
    k = np.where(inside[:, None], np.maximum(k, 0), 0)
    flat = np.ravel_multi_index(tuple(k.T), tuple(shape)) if X.shape[0] else k[:, 0]
    return np.where(inside, flat, -1)


def _check_problem(problem: Problem, dim: int) -> Box:
    if not isinstance(problem, SafetyProblem | ReachAvoidProblem):
        raise InputError(
            f"interval-mdp solves safety and reach-avoid problems, got {type(problem).__name__} "
            "(for a cost use calibrated)"
        )
    box = problem.safe_set
    if not isinstance(box, Box):
        raise InputError(
            "interval-mdp tiles the safe set with cells and needs it as a Box, got "
            f"{type(box).__name__}"
        )
    if box.dim != dim:
        raise InputError(f"the safe set has dimension {box.dim}, the data {dim}")
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    if np.any(hi <= lo):
        raise InputError(f"the safe box has zero width on axis {int(np.argmax(hi <= lo))}")
    return box


def _check_counts(cme: ConditionalMeanEmbedding, actions: np.ndarray, alpha: float) -> None:
    """Refuse an action with too few transitions to certify anything (delta action kernel)."""
    kernel = cme.kernel_
    if not (kernel.combine == "product" and isinstance(kernel.action, Delta)):
        return
    need = min_transitions(alpha / 2.0)
    data = cme.transitions_.actions
    for a in actions.reshape(actions.shape[0], -1):
        count = int(np.all(data == a[None, :], axis=1).sum())
        if count < need:
            raise InputError(
                f"interval-mdp: action {a.tolist()} has {count} transition(s) in the data; "
                f"the intervals at level α = {alpha:.3g} need at least {need} for a cell's "
                "staying mass to be certified above 1/2 (record more transitions that take "
                "it, or remove it from the problem's actions)"
            )


def _offsets(cell_points: int, dim: int) -> np.ndarray:
    """Relative positions in [0, 1]^d of the points of a cell (ends, evenly spaced, and
    the centre, which comes first)."""
    axis = np.linspace(0.0, 1.0, int(cell_points))
    combos = [np.array(o) for o in itertools.product(axis, repeat=dim)]
    centre = np.full(dim, 0.5)
    rest = [o for o in combos if not np.allclose(o, centre)]
    return np.vstack([centre, *rest]) if rest else centre[None, :]


def _masses(cme, actions, X, binner: sparse.csr_matrix, weights: str = "clip"):
    """Cell masses (n, M, K) and Kish sizes (n, M) of the weights at the query states ``X``;
    ``binner`` (K, m) maps each transition to its successor.

    ``weights = "clip"``: negative weights set to 0 and the rest renormalised, then summed
    per successor; ``n_eff`` the Kish size of those weights.  ``"signed"``: the signed,
    normalised weights summed per successor, negative sums set to 0 and the masses
    renormalised; ``n_eff`` the Kish size of the signed weights (as for ``calibrated``),
    smaller, since the negative part adds to Σβ².  On the TCL at m = 7000 the negative
    part is about 0.19 of the weights' mass; clipping it moves it into the tails (the
    nominal cell model loses 11 % of its value, against 3 % for ``"signed"``), but the
    smaller n_eff of ``"signed"`` widens the intervals by more (docs/certificates.md).
    """
    gram = cme.query_gram(X)
    blocks = cme.weight_blocks(actions, gram=gram)
    n, M, K = X.shape[0], actions.shape[0], binner.shape[0]
    P = np.zeros((n, M, K))
    ness = np.zeros((n, M))
    for j, (idx, B) in enumerate(blocks):
        if not idx.size:
            continue
        B = np.asarray(B, dtype=float)  # (len(idx), n)
        if weights == "clip":
            B = np.maximum(B, 0.0)
            s = B.sum(axis=0)
            B[:, s > 0] /= s[s > 0]
        ness[:, j] = kish(B, axis=0)
        Pj = np.maximum((binner[:, idx] @ B).T, 0.0)  # (n, K)
        s = Pj.sum(axis=1)
        ok = s > 0
        Pj[ok] /= s[ok, None]
        ness[~ok, j] = 0.0  # no mass anywhere: the interval [0, 1]
        P[:, j, :] = Pj
    return P, ness


def solve_imdp(
    problem: Problem,
    cme: ConditionalMeanEmbedding,
    spec: IntervalMDP | None = None,
    *,
    points=None,
) -> IMDPResult:
    """Solve ``problem`` on the interval-MDP abstraction of ``cme`` (construction (b)).

    Parameters
    ----------
    problem : SafetyProblem or ReachAvoidProblem
        With a :class:`~kdrc.core.problems.Box` safe set, which the cells tile.
    cme : ConditionalMeanEmbedding
        Fitted on the transitions.
    spec : IntervalMDP, optional
        Cells, confidence, level (default ``IntervalMDP()``: 30 cells per axis, 0.95).
    points : (G, d) array, optional
        Output points at which ``values`` and ``policy_index`` are tabulated.

    Returns
    -------
    IMDPResult
        ``values[0, k]`` at the output points are the stage-k robust values, lower
        bounds on the true value of the returned policy ``policy_fn()`` (measured,
        not proved: see ``docs/certificates.md``).

    Raises
    ------
    InputError
        A cost problem, a safe set that is not a box, too many cells, a confidence or
        level outside (0, 1), an action with too few transitions.
    """
    spec = IntervalMDP() if spec is None else spec
    if not isinstance(spec, IntervalMDP):
        raise InputError(f"spec must be an IntervalMDP, got {type(spec).__name__}")
    check_is_fitted(cme)
    tr = cme.transitions_
    d = tr.state_dim
    box = _check_problem(problem, d)
    shape = spec.shape(d)
    alpha = spec.alpha
    actions = problem.action_array
    _check_counts(cme, actions, alpha)
    lo, hi = np.asarray(box.lower, dtype=float), np.asarray(box.upper, dtype=float)
    width = (hi - lo) / np.asarray(shape)
    C, M, N = math.prod(shape), actions.shape[0], problem.horizon
    reach = isinstance(problem, ReachAvoidProblem)
    out_sink = C
    K = C + (2 if reach else 1)

    # successor of every transition: its cell, or a sink (outside S, or the target)
    succ = _cell_index(tr.next_states, lo, hi, shape)
    succ = np.where(succ < 0, out_sink, succ)
    if reach:
        succ = np.where(problem.target.contains(tr.next_states), C + 1, succ)
    binner = sparse.csr_matrix((np.ones(tr.m), (succ, np.arange(tr.m))), shape=(K, tr.m))

    corner = np.stack(np.unravel_index(np.arange(C), shape), axis=1)  # (C, d)
    offsets = _offsets(spec.cell_points, d)
    H = 1 if spec.hull == "box" else offsets.shape[0]  # interval sets kept per cell
    L = np.full((H, C, M, K), np.inf)
    U = np.full((H, C, M, K), -np.inf)
    Pc = np.zeros((C, M, K))
    ness_c = np.zeros((C, M))
    ness_min = np.full((C, M), np.inf)
    for o_i, off in enumerate(offsets):
        h = 0 if H == 1 else o_i
        X_all = lo + (corner + off) * width
        for start in range(0, C, BLOCK):
            sl = slice(start, min(C, start + BLOCK))
            P, ness = _masses(cme, actions, X_all[sl], binner, spec.weights)
            lower, upper = cp_interval(ness[..., None], P, alpha)
            np.minimum(L[h, sl], lower, out=L[h, sl])
            np.maximum(U[h, sl], upper, out=U[h, sl])
            np.minimum(ness_min[sl], ness, out=ness_min[sl])
            if o_i == 0:
                Pc[sl], ness_c[sl] = P, ness
    # the hull of sets that each contain a law (Σ l <= 1 <= Σ u at every point) keeps it

    # robust value iteration on the cells, and the nominal cell model beside it
    sink_vals = np.array([0.0, 1.0] if reach else [0.0])
    V = np.zeros((N + 1, C))
    Vn = np.zeros((N + 1, C))
    pol = np.zeros((N, C), dtype=np.int64)
    V[N] = Vn[N] = 0.0 if reach else 1.0
    for k in range(N - 1, -1, -1):
        v_next = np.concatenate([V[k + 1], sink_vals])
        vn_next = np.concatenate([Vn[k + 1], sink_vals])
        Q = omax(L, U, v_next).min(axis=0)  # (C, M): the worst over the kept sets
        Qtie = Pc @ vn_next  # the nominal cell model's Q breaks ties (all-zero rows too)
        best = Q.max(axis=1, keepdims=True)
        tied = Q >= best - 1e-12
        pol[k] = np.argmax(np.where(tied, Qtie, -np.inf), axis=1)
        V[k] = np.clip(np.take_along_axis(Q, pol[k][:, None], 1)[:, 0], 0.0, 1.0)
        Vn[k] = np.clip((Pc @ vn_next).max(axis=1), 0.0, 1.0)

    P_out = np.zeros((0, d)) if points is None else as_matrix(points, "points", d)
    res_points = P_out
    G = P_out.shape[0]
    values = np.zeros((1, N + 1, G))
    policy_index = np.zeros((1, N, G), dtype=np.int64)
    budget = 1.0 - L.sum(axis=-1)
    diagnostics = {
        "construction": CONSTRUCTION,
        "level": alpha,
        "confidence": float(spec.confidence),
        "cells": list(shape),
        "cell_width": width.tolist(),
        "points_per_cell": int(_offsets(spec.cell_points, d).shape[0]),
        "weights": spec.weights,
        "n_eff_centre_median": float(np.median(ness_c)),
        "n_eff_min": float(ness_min.min()),
        "free_mass_mean": float(budget.mean()),
        "interval_width_sum_mean": float((U - L).sum(axis=-1).mean()),
        "outside_upper_mean": float(U[..., out_sink].mean()),
        "hull": spec.hull,
        "outside_nominal_mean": float(Pc[:, :, out_sink].mean()),
    }
    result = IMDPResult(
        problem=problem,
        spec=spec,
        lower=lo,
        upper=hi,
        shape=shape,
        cell_values=V,
        cell_policy=pol,
        nominal_cell_values=Vn,
        points=res_points,
        values=values,
        policy_index=policy_index,
        metadata={
            **run_metadata(),
            "solver": "interval-mdp",
            "spec": {k: v for k, v in asdict(spec).items()},
        },
        diagnostics=diagnostics,
    )
    if G:
        for k in range(N + 1):
            values[0, k] = result.value(P_out, k)
        idx = result.cell_index(np.clip(P_out, lo, hi))
        policy_index[0] = pol[:, idx]
    return result
