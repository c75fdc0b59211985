"""Seeded Monte Carlo rollouts of a policy, with confidence intervals (:func:`monte_carlo`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.problems import CostProblem, ReachAvoidProblem, SafetyProblem
from kdrc.core.validation import as_matrix, check_finite
from kdrc.reference._common import Policy, _check_problem_dims, _frozen, _kind


@dataclass(frozen=True, eq=False)
class MonteCarloResult:
    """Monte Carlo estimates with confidence intervals, one per initial state.

    Attributes
    ----------
    kind : {"safety", "reach-avoid", "cost"}
    horizon : int
    initial_states : (n0, d) array
    estimate : (n0,) array
        Fraction of successful rollouts (safety / reach-avoid) or the mean
        total cost.
    lower, upper : (n0,) arrays
        Confidence interval: Wilson score interval for probabilities, normal
        interval ``mean ± z s / sqrt(n)`` (sample standard deviation ``s``)
        for costs.
    std_error : (n0,) array
        ``sqrt(p (1 - p) / n)`` for probabilities, ``s / sqrt(n)`` for costs.
    rollouts : int
        Rollouts per initial state.
    seed : int or None
    confidence : float
    """

    kind: str
    horizon: int
    initial_states: np.ndarray
    estimate: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    std_error: np.ndarray
    rollouts: int
    seed: int | None
    confidence: float

    def covers(self, values, slack: float = 0.0) -> np.ndarray:
        """Which ``values`` lie in ``[lower - slack, upper + slack]`` (boolean (n0,))."""
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.shape != self.estimate.shape:
            raise ShapeError(f"{v.shape[0]} values for {self.estimate.shape[0]} initial states")
        return (v >= self.lower - slack) & (v <= self.upper + slack)


def _z(confidence: float) -> float:
    c = float(confidence)
    if not 0.0 < c < 1.0:
        raise InputError(f"confidence must lie strictly between 0 and 1, got {confidence!r}")
    return float(stats.norm.ppf(0.5 + 0.5 * c))


def _wilson(successes: np.ndarray, n: int, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval for ``successes`` out of ``n`` trials."""
    p = np.asarray(successes, dtype=float) / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half = z / denom * np.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    lo = np.where(p <= 0.0, 0.0, np.clip(centre - half, 0.0, 1.0))  # exact ends (no rounding)
    hi = np.where(p >= 1.0, 1.0, np.clip(centre + half, 0.0, 1.0))
    return lo, hi


def _interval(outcomes: np.ndarray, kind: str, z: float):
    """Estimate, interval and standard error of each row's mean outcome.

    ``outcomes`` (k, n): n outcomes per row.  Cost: the mean ± z standard errors
    (infinite with a single outcome); safety and reach-avoid: the Wilson interval of
    the share of successes.  Returns ``(estimate, lower, upper, std_error)``, (k,) each.
    """
    n = outcomes.shape[1]
    est = outcomes.mean(axis=1)
    if kind == "cost":
        sd = outcomes.std(axis=1, ddof=1) if n > 1 else np.full(est.shape, np.inf)
        se = sd / np.sqrt(n)
        return est, est - z * se, est + z * se, se
    lo, hi = _wilson(outcomes.sum(axis=1), n, z)
    return est, lo, hi, np.sqrt(est * (1.0 - est) / n)


def monte_carlo(
    system,
    problem: SafetyProblem | ReachAvoidProblem | CostProblem,
    policy: Policy,
    initial_states,
    rollouts: int = 1000,
    seed: int | None = 0,
    confidence: float = 0.95,
    batch: int = 200_000,
) -> MonteCarloResult:
    """Monte Carlo estimate of a policy's safety, reach-avoid probability or cost.

    ``rollouts`` trajectories of ``horizon`` transitions are simulated from
    each initial state with ``system.step(states, actions, rng)``, all
    (initial state, rollout) pairs at once, ``batch`` trajectories at a time.
    For safety a rollout succeeds when ``x_0, ..., x_N`` all lie in S; for
    reach-avoid when some ``x_k`` (k <= N) lies in T and ``x_0, ..., x_{k-1}``
    lie in S \\ T.  A trajectory whose outcome is decided (left S, or reached
    T) is not simulated further, so the policy is only called on live
    states.  For cost the total ``sum_{k<N} c(x_k, a_k) + g(x_N)`` is averaged.

    Parameters
    ----------
    system : object with ``step(states (n, d), actions (n, p), rng) -> (n, d)``
        and ``state_dim``.
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    policy : callable
        ``policy(stage, states (n, d)) -> actions (n, p)``.
    initial_states : (n0, d) array
    rollouts : int, default 1000
        Rollouts per initial state (at least 2 for a cost).
    seed : int or None, default 0
        Seed of the one generator used for all draws; the same seed, inputs
        and ``batch`` give the same result.
    confidence : float, default 0.95
        Level of the intervals: Wilson score interval for probabilities,
        normal interval with the sample standard deviation for costs.
    batch : int, default 200000
        Trajectories simulated together (bounds the memory).

    Returns
    -------
    MonteCarloResult
    """
    kind = _kind(problem)
    step = getattr(system, "step", None)
    if not callable(step):
        raise InputError("monte_carlo needs a system with step(states, actions, rng)")
    d = getattr(system, "state_dim", None)
    X0 = as_matrix(initial_states, "initial_states", d)
    d = X0.shape[1]
    acts = problem.action_array
    p = int(getattr(system, "action_dim", acts.shape[1]))
    _check_problem_dims(problem, d, p)
    if isinstance(rollouts, bool) or int(rollouts) != rollouts or int(rollouts) < 1:
        raise InputError(f"rollouts must be an integer >= 1, got {rollouts!r}")
    rollouts = int(rollouts)
    if kind == "cost" and rollouts < 2:
        raise InputError("a cost confidence interval needs rollouts >= 2")
    if isinstance(batch, bool) or int(batch) != batch or int(batch) < 1:
        raise InputError(f"batch must be an integer >= 1, got {batch!r}")
    batch = int(batch)
    z = _z(confidence)
    rng = np.random.default_rng(seed)
    N = problem.horizon
    n0 = X0.shape[0]
    total = n0 * rollouts
    outcome = np.empty(total)

    def act(k: int, X: np.ndarray) -> np.ndarray:
        A = as_matrix(policy(k, X), "policy actions", p)
        if A.shape[0] != X.shape[0]:
            raise ShapeError(f"policy returned {A.shape[0]} actions for {X.shape[0]} states")
        return A

    def advance(X: np.ndarray, A: np.ndarray) -> np.ndarray:
        Xn = np.asarray(step(X, A, rng), dtype=float).reshape(X.shape)
        check_finite(Xn, "system.step")
        return Xn

    for s in range(0, total, batch):
        owner = np.arange(s, min(total, s + batch)) // rollouts
        X = X0[owner]
        if kind == "cost":
            acc = np.zeros(X.shape[0])
            for k in range(N):
                A = act(k, X)
                acc += np.asarray(problem.stage_cost(X, A), dtype=float).reshape(-1)
                X = advance(X, A)
            acc += problem.terminal(X)
            check_finite(acc, "cost")
            outcome[s : s + X.shape[0]] = acc
            continue
        res = np.zeros(X.shape[0])
        live = np.arange(X.shape[0])
        for k in range(N + 1):
            # the problem's semantics on one path: what a state pays now (the terminal
            # value at N; before N, the stage value with nothing to come: 1 in a
            # reach-avoid target, else 0) and whether the path goes on
            terms = problem.terms(X)
            now = terms.terminal if k == N else problem.stage_values(np.zeros(X.shape[0]), terms)
            res[live] = np.maximum(res[live], now)
            keep = problem.continues(terms)
            live, X = live[keep], X[keep]
            if k == N or live.size == 0:
                break
            X = advance(X, act(k, X))
        outcome[s : s + res.shape[0]] = res

    est, lo, hi, se = _interval(outcome.reshape(n0, rollouts), kind, z)
    return MonteCarloResult(
        kind=kind,
        horizon=N,
        initial_states=_frozen(X0.copy()),
        estimate=_frozen(est),
        lower=_frozen(lo),
        upper=_frozen(hi),
        std_error=_frozen(se),
        rollouts=rollouts,
        seed=seed,
        confidence=float(confidence),
    )
