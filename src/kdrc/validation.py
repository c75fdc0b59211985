"""A solved result checked on the true system: what ``kdrc validate`` computes.

The policy of every radius is rolled out on the true system from the result's
output points (Monte Carlo, with confidence intervals) and, for 1-D and 2-D
states, its exact value and the optimum are computed by grid dynamic
programming (:func:`kdrc.reference.groundtruth.grid_dp` / ``grid_dp_nd``)::

    from kdrc import TCL, load_result
    from kdrc.validation import plan_validation

    plan = plan_validation(load_result("result/"), TCL(), rollouts=1000)
    report = plan.run(seed=0)
    header, rows = report.table()  # the rows of validation.csv

(Not to be confused with :mod:`kdrc.core.validation`, the checks of array inputs.)
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from kdrc.core.errors import InputError
from kdrc.core.problems import Box
from kdrc.reference.groundtruth import MonteCarloResult, grid_dp, grid_dp_nd, monte_carlo

__all__ = [
    "CERTIFIED_TOL",
    "DEFAULT_CELLS",
    "MC_BUDGET_SECONDS",
    "POLICY_BLOCK_BYTES",
    "POLICY_SECONDS_PER_STATE_WIDTH",
    "Validation",
    "ValidationPlan",
    "auto_rollouts",
    "exact_solver",
    "plan_validation",
    "validate_result",
]

#: Query-Gram bytes of one block of states whose policy is evaluated at once.
POLICY_BLOCK_BYTES = 32 * 2**20
#: Target seconds of the Monte Carlo policy evaluations when the rollouts are not given.
MC_BUDGET_SECONDS = 30.0
#: Measured cost of one policy evaluation per state and data point (2-core machine, one
#: BLAS thread, MMD ball): about 32 ns × m per state.
POLICY_SECONDS_PER_STATE_WIDTH = 3.2e-8
#: Slack of :meth:`Validation.certified` (the exact grid DP's own rounding is far below).
CERTIFIED_TOL = 1e-9
#: Default cells of the exact grid DP per state dimension.
DEFAULT_CELLS = {1: 2000, 2: 150}

#: ``solve(policy=None)``: the exact grid DP of a policy (or, without one, of the optimum).
ExactSolver = Callable[..., Any]


def auto_rollouts(points: int, horizon: int, width: int, radii: int) -> int:
    """Default number of rollouts per point: what fits :data:`MC_BUDGET_SECONDS` of policy
    evaluations if every trajectory stayed alive, between 50 and 1000.

    A policy evaluation costs about ``POLICY_SECONDS_PER_STATE_WIDTH × width`` per state
    (``width`` = m on the exact path, the number of features on the low-rank path), and
    every rollout of every point evaluates it once per stage and radius.
    """
    per_rollout = points * horizon * width * radii * POLICY_SECONDS_PER_STATE_WIDTH
    return int(np.clip(MC_BUDGET_SECONDS / max(per_rollout, 1e-12), 50, 1000))


def _additive(result) -> bool:
    """An :class:`~kdrc.control.additive.AdditiveResult`: its policy is a lookup of the grid
    DP's cell policy (no query Gram), the same at every call."""
    from kdrc.control.additive import AdditiveResult

    return isinstance(result, AdditiveResult)


def _block_rows(result) -> int:
    """States per block of a policy evaluation: :data:`POLICY_BLOCK_BYTES` of query Gram."""
    if _additive(result):
        return POLICY_BLOCK_BYTES // 8  # a cell lookup per state: no block is needed
    return max(64, POLICY_BLOCK_BYTES // max(1, result.cme.query_bytes(1)))


def _blocked_policy(result, radius_index: int, rows: int) -> Callable[[int, np.ndarray], Any]:
    """The policy of one radius as ``(stage, states) -> actions``, evaluated ``rows`` states
    at a time (bounded memory whatever the number of live states)."""
    from kdrc.distributed import evaluate

    if _additive(result):
        return result.policy_fn()

    def policy(stage: int, states: np.ndarray) -> np.ndarray:
        ev = evaluate(result, states, stage=stage, block_size=rows, scheduler="serial")
        return ev.policy(radius_index)

    return policy


class _PolicyTable:
    """The policies of every radius at repeated (stage, states) calls, computed once.

    The exact ground truth evaluates a policy at the same cell centres for every stage
    and radius; one blockwise evaluation gives all radii at once, so each (stage, set of
    states) costs one pass instead of one per radius.
    """

    def __init__(self, result, rows: int):
        self.result = result
        self.rows = rows
        self._cache: dict[tuple, np.ndarray] = {}

    def indices(self, stage: int, states: np.ndarray) -> np.ndarray:
        from kdrc.distributed import evaluate

        X = np.ascontiguousarray(states, dtype=float)
        key = (int(stage), X.shape, hashlib.sha1(X.tobytes()).hexdigest())
        if key not in self._cache:
            ev = evaluate(self.result, X, stage=stage, block_size=self.rows, scheduler="serial")
            self._cache[key] = ev.policy_index
        return self._cache[key]

    def policy(self, radius_index: int) -> Callable[[int, np.ndarray], np.ndarray]:
        if _additive(self.result):
            return self.result.policy_fn()
        acts = self.result.problem.action_array
        return lambda stage, states: acts[self.indices(stage, states)[:, radius_index]]


def _exact_box(problem, points: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box of the exact grid DP: the safe set, or (cost) the points' and data's range
    widened by half its width on each side."""
    s = problem.state_sets.get("safe_set")
    if s is None:  # a cost problem: the grid must hold where the states go
        lo = np.minimum(points.min(axis=0), states.min(axis=0))
        hi = np.maximum(points.max(axis=0), states.max(axis=0))
        w = np.where(hi > lo, hi - lo, 1.0)
        return lo - 0.5 * w, hi + 0.5 * w
    if not isinstance(s, Box):
        raise InputError("the exact ground truth needs a box safe set")
    return np.asarray(s.lower, dtype=float), np.asarray(s.upper, dtype=float)


def exact_solver(
    system: Any, problem: Any, points: np.ndarray, states: np.ndarray, cells: int | None
) -> tuple[ExactSolver | None, str, int | None]:
    """The exact ground truth of a problem on a known system, where there is one.

    Parameters
    ----------
    system : a system of :mod:`kdrc.reference.systems`
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    points : (G, d) array
        Output points (with ``states``, the range of a cost problem's grid).
    states : (m, d) array
        States of the data.
    cells : int or None
        Cells per state dimension (default :data:`DEFAULT_CELLS`).

    Returns
    -------
    (solve, description, cells)
        ``solve(policy=None)`` runs the grid DP (of ``policy``, or of the optimum);
        ``(None, reason, None)`` where there is none (3-D states and more, or a system
        that is only a simulator: no ``mean_next`` and ``noise``).
    """
    if not (hasattr(system, "mean_next") and hasattr(system, "noise")):
        return None, "none for a simulator without a known noise law (Monte Carlo only)", None
    d = int(system.state_dim)
    if d not in DEFAULT_CELLS:
        return None, f"none for {d}-D states (Monte Carlo only)", None
    c = int(cells) if cells is not None else DEFAULT_CELLS[d]
    lo, hi = _exact_box(problem, points, states)
    if d == 1:
        return (
            lambda policy=None: grid_dp(system, problem, lo[0], hi[0], cells=c, policy=policy),
            f"grid_dp, {c} cells",
            c,
        )
    return (
        lambda policy=None: grid_dp_nd(system, problem, lo, hi, c, policy=policy),
        f"grid_dp_nd, {c}×{c} cells",
        c,
    )


@dataclass(frozen=True, eq=False)
class Validation:
    """A result checked on the true system (from :meth:`ValidationPlan.run`).

    Attributes
    ----------
    problem : the result's problem
    state_names : tuple of str
    radii : tuple of float
    points : (G, d) array
        The result's output points, where every rollout starts.
    computed : (R, G) array
        The result's stage-0 values.
    monte_carlo : tuple of MonteCarloResult
        One per radius: rollouts of that radius's policy.
    policy_values : (R, G) array or None
        Exact values of each radius's policy (grid DP); None without an exact solver.
    optimal_values : (G,) array or None
        Exact optimal values.
    optimum_curve : ((501,), (501,)) arrays or None
        1-D states: the exact optimum on a fine grid over the points' range.
    rollouts : int
        Rollouts per point.
    rollouts_automatic : bool
        Whether ``rollouts`` was chosen by :func:`auto_rollouts`.
    seed : int
    exact : str
        The exact ground truth in words (or why there is none).
    cells : int or None
    policy_block_rows : int
        States per block of a policy evaluation.
    monte_carlo_seconds, exact_seconds : float
    """

    problem: Any
    state_names: tuple[str, ...]
    radii: tuple[float, ...]
    points: np.ndarray
    computed: np.ndarray
    monte_carlo: tuple[MonteCarloResult, ...]
    policy_values: np.ndarray | None
    optimal_values: np.ndarray | None
    optimum_curve: tuple[np.ndarray, np.ndarray] | None
    rollouts: int
    rollouts_automatic: bool
    seed: int
    exact: str
    cells: int | None
    policy_block_rows: int
    monte_carlo_seconds: float
    exact_seconds: float

    def certified(self, radius_index: int) -> np.ndarray:
        """Per point, whether the computed value is on the safe side of the truth.

        Safety and reach-avoid: the computed value lies at or below the exact value of
        the radius's policy (to :data:`CERTIFIED_TOL`); cost: at or above it.  Without
        an exact solver, against the Monte Carlo interval instead: at or below its
        lower end (cost: at or above its upper end), which a value can only pass when
        the rollouts confirm it.

        Returns
        -------
        (G,) bool array
        """
        c = self.computed[radius_index]
        if self.policy_values is not None:
            truth = self.policy_values[radius_index]
        else:
            mc = self.monte_carlo[radius_index]
            truth = mc.lower if self.problem.maximize else mc.upper
        if self.problem.maximize:
            return c <= truth + CERTIFIED_TOL
        return c >= truth - CERTIFIED_TOL

    def table(self) -> tuple[list[str], list[list]]:
        """Header and rows of ``validation.csv``: one row per radius and point.

        ``certified`` is 1 where the computed value is on the safe side of the truth
        (:meth:`certified`), else 0.
        """
        header = [
            "radius",
            *self.state_names,
            "computed",
            "mc_estimate",
            "mc_lower",
            "mc_upper",
            "policy_value",
            "optimal_value",
            "certified",
        ]
        ev, opt = self.policy_values, self.optimal_values
        rows = []
        for i, r in enumerate(self.radii):
            mc = self.monte_carlo[i]
            ok = self.certified(i)
            for g in range(self.points.shape[0]):
                rows.append(
                    [
                        r,
                        *self.points[g].tolist(),
                        self.computed[i, g],
                        mc.estimate[g],
                        mc.lower[g],
                        mc.upper[g],
                        ev[i, g] if ev is not None else None,
                        opt[g] if opt is not None else None,
                        int(ok[g]),
                    ]
                )
        return header, rows

    def settings(self) -> dict[str, Any]:
        """The settings and timings (for ``validation.json``)."""
        return {
            "rollouts": self.rollouts,
            "rollouts_automatic": self.rollouts_automatic,
            "seed": self.seed,
            "exact": self.exact,
            "cells": self.cells,
            "points": int(self.points.shape[0]),
            "policy_block_rows": self.policy_block_rows,
            "monte_carlo_seconds": round(self.monte_carlo_seconds, 3),
            "exact_seconds": round(self.exact_seconds, 3),
        }

    def summary(self) -> list[dict[str, float | None]]:
        """Per radius, averaged over the points.

        Returns
        -------
        list of dict
            ``radius``; ``mc_error``: mean ``|computed − Monte Carlo|``; ``coverage``: the
            fraction of points whose Monte Carlo confidence interval covers the computed
            value; ``exact_mc_error``: mean ``|exact value of the policy − Monte Carlo|``;
            ``gap``: mean gap of the policy to the optimum (>= 0).  The last two are None
            without an exact solver.  ``certified``: the share of points whose computed
            value is on the safe side of the truth (:meth:`certified`), and
            ``certified_by``: ``"exact"`` or ``"monte-carlo"``.
        """
        sign = 1.0 if self.problem.maximize else -1.0  # the gap is >= 0
        ev, opt = self.policy_values, self.optimal_values
        out: list[dict[str, float | None]] = []
        for i, r in enumerate(self.radii):
            c, mc = self.computed[i], self.monte_carlo[i]
            out.append(
                {
                    "radius": r,
                    "mc_error": float(np.mean(np.abs(c - mc.estimate))),
                    "coverage": float(np.mean(mc.covers(c))),
                    "exact_mc_error": (
                        float(np.mean(np.abs(ev[i] - mc.estimate))) if ev is not None else None
                    ),
                    "gap": float(sign * np.mean(opt - ev[i])) if ev is not None else None,
                    "certified": float(np.mean(self.certified(i))),
                    "certified_by": "exact" if ev is not None else "monte-carlo",
                }
            )
        return out

    def figure(self):
        """The figure of ``validation.png``: one panel per radius (a curve in 1-D, else a
        scatter of Monte Carlo against computed values)."""
        from kdrc.io.plots import plot_validation, plot_validation_scatter

        if self.points.shape[1] == 1:
            return plot_validation(
                self.points[:, 0],
                self.radii,
                self.computed,
                self.monte_carlo,
                self.policy_values,
                self.optimum_curve,
                self.problem,
                xlabel=self.state_names[0],
            )
        return plot_validation_scatter(
            self.radii, self.computed, self.monte_carlo, self.policy_values, self.problem
        )


@dataclass(frozen=True, eq=False)
class ValidationPlan:
    """What a validation will do (from :func:`plan_validation`); :meth:`run` does it.

    Attributes
    ----------
    result : DPResult
    system : the true system
    rollouts : int
    rollouts_automatic : bool
    exact : str
        The exact ground truth in words (or why there is none).
    cells : int or None
    policy_block_rows : int
    solver : callable or None
        See :func:`exact_solver`.
    """

    result: Any
    system: Any
    rollouts: int
    rollouts_automatic: bool
    exact: str
    cells: int | None
    policy_block_rows: int
    solver: ExactSolver | None

    @property
    def steps(self) -> int:
        """Progress steps of :meth:`run`: per radius the rollouts (and the exact value of
        its policy), and the optimum."""
        n = len(self.result.radii)
        return n * 2 + 1 if self.solver is not None else n

    def run(self, seed: int = 0, progress: Callable[[int, int], None] | None = None) -> Validation:
        """Roll out every radius's policy and compute the exact values.

        Parameters
        ----------
        seed : int
            Seed of the rollouts (the same for every radius).
        progress : callable, optional
            ``progress(done, total)`` after each of :attr:`steps` steps.

        Returns
        -------
        Validation
        """
        result, sys_, prob = self.result, self.system, self.result.problem
        P, R = result.points, len(result.radii)
        table = _PolicyTable(result, self.policy_block_rows)
        done = 0

        def advance() -> None:
            nonlocal done
            done += 1
            if progress is not None:
                progress(done, self.steps)

        mc, evals = [], []
        mc_s = exact_s = 0.0
        for i in range(R):
            t = time.perf_counter()
            pol = _blocked_policy(result, i, self.policy_block_rows)
            mc.append(monte_carlo(sys_, prob, pol, P, rollouts=self.rollouts, seed=seed))
            mc_s += time.perf_counter() - t
            advance()
            if self.solver is not None:
                t = time.perf_counter()
                evals.append(self.solver(table.policy(i)).value(P, 0))
                exact_s += time.perf_counter() - t
                advance()
        opt_grid = curve = None
        if self.solver is not None:
            t = time.perf_counter()
            opt = self.solver()
            opt_grid = opt.value(P, 0)
            if P.shape[1] == 1:
                dense = np.linspace(P[:, 0].min(), P[:, 0].max(), 501)[:, None]
                curve = (dense[:, 0], opt.value(dense, 0))
            exact_s += time.perf_counter() - t
            advance()
        return Validation(
            problem=prob,
            state_names=tuple(result.transitions.state_names),
            radii=tuple(result.radii),
            points=P,
            computed=result.values[:, 0],
            monte_carlo=tuple(mc),
            policy_values=np.asarray(evals) if evals else None,
            optimal_values=opt_grid,
            optimum_curve=curve,
            rollouts=self.rollouts,
            rollouts_automatic=self.rollouts_automatic,
            seed=seed,
            exact=self.exact,
            cells=self.cells,
            policy_block_rows=self.policy_block_rows,
            monte_carlo_seconds=mc_s,
            exact_seconds=exact_s,
        )


def plan_validation(
    result,
    system,
    *,
    rollouts: int | None = None,
    cells: int | None = None,
    source: str = "the result",
    system_name: str = "the system",
) -> ValidationPlan:
    """Check that a result can be validated on a system and choose how.

    Parameters
    ----------
    result : DPResult or AdditiveResult
        A solved result with output points (an additive result's policy is its grid's).
    system : a system of :mod:`kdrc.reference.systems`
        The true system, with the result's state and action dimensions.
    rollouts : int, optional
        Rollouts per point; default :func:`auto_rollouts`.
    cells : int, optional
        Cells per dimension of the exact grid DP (default :data:`DEFAULT_CELLS`).
    source, system_name : str
        How error messages name the result (e.g. its folder) and the system.

    Returns
    -------
    ValidationPlan

    Raises
    ------
    InputError
        Dimensions that do not match, no output points, a problem without a box safe set.
    """
    tr = result.transitions
    if tr.state_dim != system.state_dim or tr.action_dim != system.action_dim:
        raise InputError(
            f"{source}: the result has {tr.state_dim}-D states and {tr.action_dim}-D "
            f"actions; {system_name} has {system.state_dim} and {system.action_dim}"
        )
    P = result.points
    if P.size == 0:
        raise InputError(f"{source}: the result has no output points to validate")
    auto = rollouts is None
    if auto:
        width = 1 if _additive(result) else result.cme.query_bytes(1) // 8
        n_roll = auto_rollouts(P.shape[0], result.horizon, width, len(result.radii))
    else:
        n_roll = int(rollouts)
    solver, desc, n_cells = exact_solver(system, result.problem, P, tr.states, cells)
    return ValidationPlan(
        result=result,
        system=system,
        rollouts=n_roll,
        rollouts_automatic=auto,
        exact=desc,
        cells=n_cells,
        policy_block_rows=_block_rows(result),
        solver=solver,
    )


def validate_result(
    result,
    system,
    *,
    rollouts: int | None = None,
    seed: int = 0,
    cells: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Validation:
    """:func:`plan_validation` and :meth:`ValidationPlan.run` in one call."""
    return plan_validation(result, system, rollouts=rollouts, cells=cells).run(
        seed=seed, progress=progress
    )
