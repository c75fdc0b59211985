"""gymnasium environments as a data source and as a place to validate a policy.

Needs the optional extra ``kdrc[gym]`` (gymnasium); :func:`collect` and :func:`rollout`
accept an environment object or the id of a registered one::

    import kdrc
    from kdrc.gym import collect, rollout

    data = collect("Pendulum-v1", 5000, seed=0)               # random actions
    ...                                                       # solve on data
    report = rollout("Pendulum-v1", result, episodes=100, seed=1)
    report.summary()

Observations must lie in a ``Box`` (flattened to one state vector) and actions in a
``Box`` (flattened) or a ``Discrete`` space (one action column holding ``start..start+n-1``);
any other space is refused with an :class:`~kdrc.core.errors.InputError` that names it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kdrc.core.errors import InputError
from kdrc.core.problems import CostProblem
from kdrc.core.sources import require, space_kind
from kdrc.core.transitions import Transitions
from kdrc.reference._common import _check_problem_dims, _kind
from kdrc.reference.montecarlo import _interval, _z

__all__ = ["Rollouts", "collect", "make_env", "rollout"]


def make_env(env, **kwargs) -> Any:
    """``env`` itself, or ``gymnasium.make(env, **kwargs)`` for an environment id.

    Raises
    ------
    InputError
        gymnasium is not installed (install ``kdrc[gym]``), or no environment of that id
        is registered.
    """
    if not isinstance(env, str):
        if not (hasattr(env, "reset") and hasattr(env, "step")):
            raise InputError(
                f"expected a gymnasium environment (with reset and step) or an environment "
                f"id, got {type(env).__name__}"
            )
        return env
    gym = require("gymnasium", "gym", "a gymnasium environment")
    try:
        return gym.make(env, **kwargs)
    except gym.error.Error as exc:
        raise InputError(f"environment {env!r}: {' '.join(str(exc).split())}") from None


def _spaces(env) -> tuple[str, Any, Any]:
    obs_space, act_space = env.observation_space, env.action_space
    space_kind(obs_space, "observation")
    kind = space_kind(act_space, "action")
    return kind, obs_space, act_space


def _to_row(action, kind: str, act_space) -> np.ndarray:
    """An env action as kdrc's action row."""
    if kind == "discrete":
        return np.array([float(action)])
    return np.asarray(action, dtype=np.float64).reshape(-1)


def _to_env(row: np.ndarray, kind: str, act_space, stage: int):
    """kdrc's action row as an env action, refused when it is not in the space."""
    if kind == "discrete":
        v = float(row[0])
        start = int(getattr(act_space, "start", 0))
        if row.size != 1 or v != round(v) or not start <= v < start + int(act_space.n):
            raise InputError(
                f"stage {stage}: the policy's action {row.tolist()} is not in the env's "
                f"action space {act_space!r} (an integer {start}..{start + act_space.n - 1})"
            )
        return int(v)
    a = np.asarray(row, dtype=act_space.dtype).reshape(act_space.shape)
    if not act_space.contains(a):
        raise InputError(
            f"stage {stage}: the policy's action {row.tolist()} lies outside the env's "
            f"action space {act_space!r}"
        )
    return a


def _obs_row(obs) -> np.ndarray:
    return np.asarray(obs, dtype=np.float64).reshape(-1)


def collect(
    env,
    n: int,
    policy: Callable[[np.ndarray], Any] | None = None,
    seed: int = 0,
    *,
    state_names: Sequence[str] = (),
    action_names: Sequence[str] = (),
) -> Transitions:
    """``n`` transitions from an environment, episode after episode.

    Parameters
    ----------
    env : gymnasium.Env or str
        An environment, or the id of a registered one (``gymnasium.make``).
    n : int
        Transitions to record.
    policy : callable, optional
        ``policy(observation) -> action`` in the env's own formats (e.g. an int for a
        Discrete space).  Default: uniform random actions, ``env.action_space.sample()``.
    seed : int
        Seeds the first ``env.reset`` and the action space's sampler; the later resets
        continue the environment's generator, so the same seed gives the same data.
    state_names, action_names : sequence of str, optional
        Default ``x0, x1, ...`` and ``a0, ...``.

    Returns
    -------
    Transitions
        ``(o_t, a_t, o_{t+1})``; when an episode ends (terminated or truncated) its last
        transition is kept and the env is reset, so no transition crosses an episode
        boundary.

    Raises
    ------
    InputError
        An unsupported observation or action space (named), ``n`` < 1.
    """
    if isinstance(n, bool) or int(n) != n or int(n) < 1:
        raise InputError(f"n must be an integer >= 1, got {n!r}")
    env = make_env(env)
    kind, _, act_space = _spaces(env)
    act_space.seed(int(seed))
    obs, _ = env.reset(seed=int(seed))
    X, A, Xn = [], [], []
    while len(X) < int(n):
        a = act_space.sample() if policy is None else policy(obs)
        nxt, _, terminated, truncated, _ = env.step(a)
        X.append(_obs_row(obs))
        A.append(_to_row(a, kind, act_space))
        Xn.append(_obs_row(nxt))
        obs = env.reset()[0] if (terminated or truncated) else nxt
    return Transitions(
        np.array(X), np.array(A), np.array(Xn), tuple(state_names), tuple(action_names)
    )


@dataclass(frozen=True, eq=False)
class Rollouts:
    """Episodes of a policy in an environment (from :func:`rollout`).

    Attributes
    ----------
    returns : (E,) array
        The sum of the env's rewards over each episode's steps.
    lengths : (E,) int array
        Steps taken (at most ``horizon``).
    terminated, truncated : (E,) bool arrays
        Whether the env ended the episode before the horizon (by a terminal state, or
        by its own time limit).
    initial_states : (E, d) array
        The observation after each ``reset``.
    kind : {"safety", "reach-avoid", "cost"} or None
        The kdrc problem the outcomes are measured by (None without one).
    outcomes : (E,) array or None
        Per episode, the problem's outcome along the observed states, as in
        :func:`kdrc.reference.montecarlo.monte_carlo`: 1 or 0 (stayed in the safe set
        through stage N; reached the target while safe) or the total cost.  NaN for an
        episode the env ended before its outcome was decided.
    estimate, lower, upper : float or None
        Mean outcome over the decided episodes and its confidence interval (Wilson for
        probabilities, normal for costs).
    decided : int
        Episodes with an outcome.
    horizon : int
    seed : int
    confidence : float
    """

    returns: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    initial_states: np.ndarray
    kind: str | None
    outcomes: np.ndarray | None
    estimate: float | None
    lower: float | None
    upper: float | None
    decided: int
    horizon: int
    seed: int
    confidence: float

    @property
    def episodes(self) -> int:
        return int(self.returns.shape[0])

    def summary(self) -> dict[str, Any]:
        """Episodes, mean and standard deviation of the returns, early ends, and the
        outcome estimate with its interval (None without a problem)."""
        r = self.returns
        return {
            "episodes": self.episodes,
            "horizon": self.horizon,
            "mean_return": float(r.mean()),
            "std_return": float(r.std(ddof=1)) if r.size > 1 else 0.0,
            "terminated": int(self.terminated.sum()),
            "truncated": int(self.truncated.sum()),
            "kind": self.kind,
            "decided": self.decided,
            "estimate": self.estimate,
            "lower": self.lower,
            "upper": self.upper,
            "seed": self.seed,
        }

    def table(self) -> tuple[list[str], list[list]]:
        """Header and rows, one per episode."""
        header = ["episode", "return", "length", "terminated", "truncated", "outcome"]
        rows = [
            [
                e,
                float(self.returns[e]),
                int(self.lengths[e]),
                bool(self.terminated[e]),
                bool(self.truncated[e]),
                None if self.outcomes is None else float(self.outcomes[e]),
            ]
            for e in range(self.episodes)
        ]
        return header, rows


def _outcome(problem, states: list[np.ndarray], actions: list[np.ndarray], N: int) -> float:
    """The problem's outcome along one observed path ``x_0..x_L`` (NaN if undecided)."""
    X = np.array(states)
    L = X.shape[0] - 1
    if isinstance(problem, CostProblem):
        if L < N:
            return np.nan
        A = np.array(actions)
        c = np.asarray(problem.stage_cost(X[:N], A[:N]), dtype=float).reshape(-1).sum()
        return float(c + problem.terminal(X[N : N + 1])[0])
    terms = problem.terms(X)
    res = 0.0
    for k in range(min(L, N) + 1):
        t = terms.rows(slice(k, k + 1))
        now = t.terminal if k == N else problem.stage_values(np.zeros(1), t)
        res = max(res, float(np.asarray(now).reshape(-1)[0]))
        if not bool(np.asarray(problem.continues(t)).reshape(-1)[0]) or k == N:
            return res
    return np.nan  # the env ended the path before stage N, undecided


def rollout(
    env,
    policy,
    episodes: int,
    seed: int = 0,
    *,
    horizon: int | None = None,
    problem=None,
    confidence: float = 0.95,
) -> Rollouts:
    """Run a policy in an environment for ``episodes`` episodes of up to ``horizon`` steps.

    Parameters
    ----------
    env : gymnasium.Env or str
    policy : callable or DPResult
        ``policy(stage, states (1, d)) -> actions (1, p)``, kdrc's convention (e.g.
        :meth:`DPResult.policy_fn <kdrc.control.result.DPResult.policy_fn>` or a policy
        from :func:`kdrc.load_policy`); a result is used through its ``policy_fn()``
        (first radius) and gives the default ``horizon`` and ``problem``.
    episodes : int
    seed : int
        Episode ``e`` starts from ``env.reset(seed=s_e)`` with ``s_e`` drawn from
        ``numpy.random.default_rng(seed)``: the same seed gives the same episodes.
    horizon : int, optional
        Steps per episode (the policy's stages 0..N-1); default the problem's.  The env
        may end an episode earlier.
    problem : SafetyProblem, ReachAvoidProblem or CostProblem, optional
        Measure each episode's outcome by it (see :class:`Rollouts`).
    confidence : float

    Returns
    -------
    Rollouts

    Raises
    ------
    InputError
        An unsupported space (named), a policy action outside the env's action space, no
        horizon, ``episodes`` < 1, or a state dimension that differs from the problem's.
    """
    if isinstance(episodes, bool) or int(episodes) != episodes or int(episodes) < 1:
        raise InputError(f"episodes must be an integer >= 1, got {episodes!r}")
    if hasattr(policy, "policy_fn") and hasattr(policy, "problem"):
        problem = policy.problem if problem is None else problem
        policy = policy.policy_fn()
    if not callable(policy):
        raise InputError(f"policy must be callable as policy(stage, states), got {policy!r}")
    if horizon is None:
        if problem is None:
            raise InputError("rollout needs a horizon (or a problem, whose horizon it takes)")
        horizon = problem.horizon
    if isinstance(horizon, bool) or int(horizon) != horizon or int(horizon) < 1:
        raise InputError(f"horizon must be an integer >= 1, got {horizon!r}")
    N = int(horizon)
    env = make_env(env)
    kind_a, obs_space, act_space = _spaces(env)
    d = int(np.prod(obs_space.shape))
    kind = None
    if problem is not None:
        kind = _kind(problem)
        p = 1 if kind_a == "discrete" else int(np.prod(act_space.shape))
        try:
            _check_problem_dims(problem, d, p)
        except InputError as exc:
            raise InputError(
                f"the env's observations are {d}-D, its actions {p}-D: {exc}"
            ) from None
    E = int(episodes)
    seeds = np.random.default_rng(seed).integers(0, 2**31 - 1, size=E)
    returns, lengths = np.zeros(E), np.zeros(E, dtype=np.int64)
    term, trunc = np.zeros(E, dtype=bool), np.zeros(E, dtype=bool)
    X0 = np.empty((E, d))
    outcomes = np.full(E, np.nan) if problem is not None else None
    for e in range(E):
        obs, _ = env.reset(seed=int(seeds[e]))
        x = _obs_row(obs)
        X0[e] = x
        path, acts = [x], []
        for k in range(N):
            row = np.asarray(policy(k, x[None, :]), dtype=np.float64).reshape(-1)
            obs, r, terminated, truncated, _ = env.step(_to_env(row, kind_a, act_space, k))
            returns[e] += float(r)
            lengths[e] += 1
            x = _obs_row(obs)
            path.append(x)
            acts.append(row)
            if terminated or truncated:
                term[e], trunc[e] = bool(terminated), bool(truncated) and not terminated
                break
        if outcomes is not None:
            outcomes[e] = _outcome(problem, path, acts, N)
    est = lo = hi = None
    decided = 0
    if outcomes is not None:
        ok = outcomes[np.isfinite(outcomes)]
        decided = int(ok.size)
        if decided:
            est, lo, hi, _ = (float(v[0]) for v in _interval(ok[None, :], kind, _z(confidence)))
    return Rollouts(
        returns=returns,
        lengths=lengths,
        terminated=term,
        truncated=trunc,
        initial_states=X0,
        kind=kind,
        outcomes=outcomes,
        estimate=est,
        lower=lo,
        upper=hi,
        decided=decided,
        horizon=N,
        seed=int(seed),
        confidence=float(confidence),
    )
