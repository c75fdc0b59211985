"""Stochastic systems with known dynamics: for simulation and ground truth.

A system here is additive-noise, ``x+ = f(x, a) + w``, with ``w`` drawn from a
scipy distribution independently of ``(x, a)``.  The thermostatically
controlled load (TCL) of the paper is built in.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from ._validation import as_matrix
from .data import Transitions
from .errors import InputError, ShapeError


def authors_tcl_noise() -> Any:
    """The TCL noise of the authors' experiment.

    Normal with standard deviation 6.25 truncated to ``±0.5 sqrt(6.25 / 12) ≈ ±0.3608``,
    which is almost uniform on that interval.
    """
    sd = 6.25
    bound = 0.5 * np.sqrt(6.25 / 12.0)
    return stats.truncnorm(-bound / sd, bound / sd, loc=0.0, scale=sd)


class _AdditiveNoise:
    """Shared behaviour of additive-noise systems (``drift`` and ``noise`` given)."""

    state_dim: int
    action_dim: int
    noise: Any

    def drift(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def _check(self, states, actions) -> tuple[np.ndarray, np.ndarray]:
        X = as_matrix(states, "states", self.state_dim)
        A = as_matrix(actions, "actions", self.action_dim)
        if A.shape[0] == 1 and X.shape[0] > 1:
            A = np.repeat(A, X.shape[0], axis=0)
        if A.shape[0] != X.shape[0]:
            raise ShapeError(f"{X.shape[0]} states but {A.shape[0]} actions")
        return X, A

    def mean_next(self, states, actions) -> np.ndarray:
        """``f(x, a)``, the noise-free next state, shape (n, state_dim)."""
        X, A = self._check(states, actions)
        out = np.asarray(self.drift(X, A), dtype=float).reshape(X.shape[0], self.state_dim)
        return out

    def sample_noise(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` draws of the noise, shape (n, state_dim)."""
        w = np.asarray(self.noise.rvs(size=(n, self.state_dim), random_state=rng), dtype=float)
        return w.reshape(n, self.state_dim)

    def step(self, states, actions, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """One random transition from each row of ``states`` under ``actions``."""
        rng = np.random.default_rng(rng)
        mean = self.mean_next(states, actions)
        return mean + self.sample_noise(mean.shape[0], rng)


@dataclass(frozen=True, eq=False)
class AdditiveNoiseSystem(_AdditiveNoise):
    """A user-defined system ``x+ = drift(x, a) + w``.

    Parameters
    ----------
    drift : callable
        ``drift(states (n, state_dim), actions (n, action_dim)) -> (n, state_dim)``.
    noise : scipy distribution
        A frozen univariate distribution (applied to each coordinate
        independently) with ``rvs`` and ``cdf``; or any object whose
        ``rvs(size=(n, d), random_state=rng)`` returns (n, d) draws.
    state_dim, action_dim : int
    actions : sequence of actions, optional
        The finite action set, default for sampling.
    name : str
    """

    drift: Callable[[np.ndarray, np.ndarray], np.ndarray] = field()  # type: ignore[assignment]
    noise: Any
    state_dim: int = 1
    action_dim: int = 1
    actions: tuple[tuple[float, ...], ...] = ()
    name: str = "system"

    def __post_init__(self) -> None:
        if self.state_dim < 1 or self.action_dim < 1:
            raise InputError("state_dim and action_dim must be >= 1")
        object.__setattr__(self, "actions", tuple(tuple(map(float, a)) for a in self.actions))


@dataclass(frozen=True, eq=False)
class TCL(_AdditiveNoise):
    """Thermostatically controlled load of the paper.

    ``x+ = alpha x + (1 - alpha)(theta - eta R P a) + w``, ``alpha = exp(-h / (C R))``,
    temperature in °C, ``a`` in {0, 1} (load off / on).

    Parameters are the paper's: R = 2 °C/kW, C = 2 kWh/°C, theta = 32 °C,
    h = 5/60 h, P = 14 kW, eta = 0.7.  ``noise`` defaults to
    :func:`authors_tcl_noise`.
    """

    R: float = 2.0
    C: float = 2.0
    theta: float = 32.0
    h: float = 5.0 / 60.0
    P: float = 14.0
    eta: float = 0.7
    noise: Any = field(default_factory=authors_tcl_noise)
    state_dim: int = 1
    action_dim: int = 1
    actions: tuple[tuple[float, ...], ...] = ((0.0,), (1.0,))
    name: str = "tcl"

    @property
    def alpha(self) -> float:
        """``exp(-h / (C R))`` ≈ 0.97938."""
        return float(np.exp(-self.h / (self.C * self.R)))

    def drift(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        a = self.alpha
        return a * states + (1.0 - a) * (self.theta - self.eta * self.R * self.P * actions)


def sample_transitions(
    system: _AdditiveNoise,
    n: int,
    *,
    lower: Sequence[float] | None = None,
    upper: Sequence[float] | None = None,
    states: np.ndarray | None = None,
    actions: Sequence[Sequence[float]] | None = None,
    seed: int | np.random.Generator | None = 0,
    state_names: Sequence[str] = (),
    action_names: Sequence[str] = (),
) -> Transitions:
    """Draw ``n`` transitions of ``system``.

    States are uniform in the box ``[lower, upper]`` (or the rows of
    ``states``, cycled/used as given), actions uniform over the finite set
    ``actions`` (default: the system's), next states from the true dynamics.

    Parameters
    ----------
    seed : int or Generator
        Every draw is seeded; the same seed gives the same transitions.
    """
    rng = np.random.default_rng(seed)
    if n < 1:
        raise InputError(f"number of samples must be >= 1, got {n}")
    acts = np.asarray(actions if actions is not None else system.actions, dtype=float)
    if acts.size == 0:
        raise InputError("empty action set")
    acts = acts.reshape(len(acts), -1)
    if acts.shape[1] != system.action_dim:
        raise ShapeError(
            f"actions have dimension {acts.shape[1]}, system expects {system.action_dim}"
        )
    if states is not None:
        X = as_matrix(states, "states", system.state_dim)
        if X.shape[0] != n:
            raise ShapeError(f"{X.shape[0]} states given for {n} samples")
    else:
        if lower is None or upper is None:
            raise InputError("give the state box (lower, upper) or the states")
        lo = np.asarray(lower, dtype=float).reshape(-1)
        hi = np.asarray(upper, dtype=float).reshape(-1)
        if lo.shape != (system.state_dim,) or hi.shape != (system.state_dim,):
            raise ShapeError(f"state box must have dimension {system.state_dim}")
        if np.any(lo > hi):
            raise InputError(f"state box has lower > upper: {lo.tolist()} > {hi.tolist()}")
        X = lo + (hi - lo) * rng.random((n, system.state_dim))
    A = acts[rng.integers(0, len(acts), size=n)]
    Xn = system.step(X, A, rng)
    return Transitions(X, A, Xn, tuple(state_names), tuple(action_names))
