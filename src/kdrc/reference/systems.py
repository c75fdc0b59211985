"""Stochastic systems with known dynamics: for simulation and ground truth.

A system here is additive-noise, ``x+ = f(x, a) + w``, with ``w`` drawn from a
scipy distribution independently of ``(x, a)``.  Built in: the thermostatically
controlled load (TCL) of the paper (1-D), a sampled double integrator (2-D)
and the planar Clohessy–Wiltshire–Hill relative dynamics (4-D), each with a
finite action set; :data:`SYSTEMS` maps their names to factories and defaults.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.problems import Box
from kdrc.core.transitions import Transitions
from kdrc.core.validation import as_matrix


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


@dataclass(frozen=True, eq=False)
class PowerTCL(TCL):
    """The TCL with a continuous cooling power: ``a = u`` in [0, 1] (the fraction of P).

    The dynamics are the paper's TCL (:class:`TCL`; its drift is linear in the action),
    but the action is a continuous power level: every action is checked to lie in
    ``action_box`` = [0, 1] (an :class:`~kdrc.core.errors.InputError` names the first
    that does not), and :func:`sample_transitions` draws actions uniform on that box by
    default.  ``actions`` (default the five levels 0, 0.25, ..., 1) is the finite set a
    problem discretises it into.
    """

    actions: tuple[tuple[float, ...], ...] = ((0.0,), (0.25,), (0.5,), (0.75,), (1.0,))
    action_box: tuple[tuple[float, ...], tuple[float, ...]] = ((0.0,), (1.0,))
    name: str = "tcl-power"

    def __post_init__(self) -> None:
        object.__setattr__(self, "actions", _action_tuple(self.actions, 1))
        bad = [a for a in self.actions if not 0.0 <= a[0] <= 1.0]
        if bad:
            raise InputError(f"tcl-power: actions must lie in [0, 1] (a power fraction), got {bad}")

    def _check(self, states, actions) -> tuple[np.ndarray, np.ndarray]:
        X, A = super()._check(states, actions)
        out = ~((A >= 0.0) & (A <= 1.0))
        if np.any(out):
            i = int(np.flatnonzero(out.any(axis=1))[0])
            raise InputError(
                f"tcl-power: action row {i} is {A[i].tolist()}; the power fraction must lie in "
                "[0, 1]"
            )
        return X, A


def sample_transitions(
    system: _AdditiveNoise,
    n: int,
    *,
    lower: Sequence[float] | None = None,
    upper: Sequence[float] | None = None,
    states: np.ndarray | None = None,
    actions: Sequence[Sequence[float]] | None = None,
    action_box: tuple[Sequence[float], Sequence[float]] | None = None,
    seed: int | np.random.Generator | None = 0,
    state_names: Sequence[str] = (),
    action_names: Sequence[str] = (),
) -> Transitions:
    """Draw ``n`` transitions of ``system``.

    States are uniform in the box ``[lower, upper]`` (or the rows of
    ``states``, cycled/used as given), actions uniform over the finite set
    ``actions`` (default: the system's) or, with ``action_box``, uniform in that
    box (continuous actions; default for a system with an ``action_box`` such as
    :class:`PowerTCL` when ``actions`` is not given), next states from the true
    dynamics.

    Parameters
    ----------
    action_box : (lower, upper), optional
        Draw each action uniform in the box ``[lower, upper]`` (one bound per action
        dimension) instead of from a finite set.
    seed : int or Generator
        Every draw is seeded; the same seed gives the same transitions.
    """
    rng = np.random.default_rng(seed)
    if n < 1:
        raise InputError(f"number of samples must be >= 1, got {n}")
    if actions is not None and action_box is not None:
        raise InputError("give actions (a finite set) or action_box (a box), not both")
    if action_box is None and actions is None:
        action_box = getattr(system, "action_box", None)
    box = None
    if action_box is not None:
        try:
            alo, ahi = (np.asarray(b, dtype=float).reshape(-1) for b in action_box)
        except (TypeError, ValueError):
            raise InputError(f"action_box must be (lower, upper), got {action_box!r}") from None
        if alo.shape != (system.action_dim,) or ahi.shape != (system.action_dim,):
            raise ShapeError(f"action_box must have dimension {system.action_dim}")
        if not (np.all(np.isfinite(alo)) and np.all(np.isfinite(ahi)) and np.all(alo < ahi)):
            raise InputError(
                f"action_box needs finite lower < upper, got {alo.tolist()}, {ahi.tolist()}"
            )
        box = (alo, ahi)
    acts = np.asarray(
        actions if actions is not None else (system.actions if box is None else [box[0]]),
        dtype=float,
    )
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
    if box is None:
        A = acts[rng.integers(0, len(acts), size=n)]
    else:
        A = box[0] + (box[1] - box[0]) * rng.random((n, system.action_dim))
    Xn = system.step(X, A, rng)
    return Transitions(X, A, Xn, tuple(state_names), tuple(action_names))


# --------------------------------------------------------------------------- N-D systems


def _sd_tuple(sd, dim: int, name: str = "noise_sd") -> tuple[float, ...]:
    arr = np.asarray(sd, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, dim)
    if arr.shape != (dim,):
        raise ShapeError(f"{name} must be one value or {dim} values, got {arr.size}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise InputError(f"{name} must be finite and > 0, got {arr.tolist()}")
    return tuple(arr.tolist())


@dataclass(frozen=True)
class DiagonalGaussian:
    """Zero-mean Gaussian noise with a diagonal covariance ``diag(sd²)``.

    The coordinates are independent, so the probability of a box is a product
    of 1-D normal CDF differences (what the N-D grid ground truth uses).

    Parameters
    ----------
    sd : sequence of float
        Standard deviation of each coordinate (> 0).
    """

    sd: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "sd", _sd_tuple(self.sd, len(np.atleast_1d(self.sd)), "sd"))

    @property
    def dim(self) -> int:
        """Number of coordinates."""
        return len(self.sd)

    @property
    def marginals(self) -> tuple[Any, ...]:
        """The 1-D laws of the coordinates (frozen ``scipy.stats.norm``)."""
        return tuple(stats.norm(0.0, s) for s in self.sd)

    @property
    def covariance(self) -> np.ndarray:
        """``diag(sd²)``, shape (dim, dim)."""
        return np.diag(np.square(self.sd))

    def rvs(self, size: tuple[int, int], random_state=None) -> np.ndarray:
        """``size[0]`` draws, shape ``size`` = (n, dim); seeded by ``random_state``."""
        n, d = size
        if d != self.dim:
            raise ShapeError(f"noise has dimension {self.dim}, {d} requested")
        rng = np.random.default_rng(random_state)
        return rng.standard_normal((n, d)) * np.asarray(self.sd)


class _Linear(_AdditiveNoise):
    """``x+ = A x + B a + w`` (``A``, ``B`` given by the subclass)."""

    @property
    def A(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    @property
    def B(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def drift(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return states @ self.A.T + actions @ self.B.T


@dataclass(frozen=True, eq=False)
class DoubleIntegrator(_Linear):
    """Sampled double integrator: position p, velocity v, acceleration a.

    ``x = (p, v)``, ``x+ = A x + B a + w`` with the exact zero-order-hold
    discretisation ``A = [[1, dt], [0, 1]]``, ``B = [dt²/2, dt]ᵀ`` and
    ``w ~ N(0, diag(noise_sd²))`` (independent per coordinate, one draw per
    step).

    Parameters
    ----------
    dt : float
        Sampling period (> 0), default 0.25.
    noise_sd : float or (float, float)
        Standard deviation of the position and velocity noise, default
        (0.02, 0.1); one value is used for both.
    actions : sequence of (float,)
        Finite set of accelerations, default {-1, 0, 1}.
    """

    dt: float = 0.25
    noise_sd: float | tuple[float, float] = (0.02, 0.1)
    actions: tuple[tuple[float, ...], ...] = ((-1.0,), (0.0,), (1.0,))
    name: str = "double-integrator"
    state_dim: int = field(default=2, init=False)
    action_dim: int = field(default=1, init=False)
    noise: DiagonalGaussian = field(init=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise InputError(f"dt must be finite and > 0, got {self.dt!r}")
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "noise_sd", _sd_tuple(self.noise_sd, 2))
        object.__setattr__(self, "noise", DiagonalGaussian(self.noise_sd))
        object.__setattr__(self, "actions", _action_tuple(self.actions, 1))

    @property
    def A(self) -> np.ndarray:
        """State matrix (2, 2)."""
        return np.array([[1.0, self.dt], [0.0, 1.0]])

    @property
    def B(self) -> np.ndarray:
        """Input matrix (2, 1)."""
        return np.array([[0.5 * self.dt**2], [self.dt]])


def _action_tuple(actions, dim: int) -> tuple[tuple[float, ...], ...]:
    arr = np.asarray(actions, dtype=float)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] != dim:
        raise ShapeError(f"actions must be a non-empty list of {dim}-vectors, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError("actions contain a non-finite value")
    return tuple(tuple(r) for r in arr.tolist())


def zoh_discretize(Ac, Bc, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``ẋ = Ac x + Bc u``.

    ``expm([[Ac, Bc], [0, 0]] dt) = [[Ad, Bd], [0, I]]``, i.e.
    ``Ad = e^{Ac dt}`` and ``Bd = ∫_0^dt e^{Ac s} ds Bc``.

    Returns
    -------
    Ad : (n, n) array
    Bd : (n, p) array
    """
    from scipy.linalg import expm

    Ac = np.atleast_2d(np.asarray(Ac, dtype=float))
    Bc = np.asarray(Bc, dtype=float).reshape(Ac.shape[0], -1)
    n, p = Bc.shape
    M = np.zeros((n + p, n + p))
    M[:n, :n], M[:n, n:] = Ac, Bc
    E = expm(M * float(dt))
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True, eq=False)
class CWH(_Linear):
    """Planar Clohessy–Wiltshire–Hill relative dynamics (a chaser near a target).

    State ``x = (x, y, vx, vy)``: radial and along-track position (m) and
    velocity (m/s) in the target's rotating frame; action ``(ux, uy)``
    (thrust acceleration, m/s², held over a step)::

        ẍ = 3 n² x + 2 n ẏ + ux,    ÿ = −2 n ẋ + uy.

    Discretised exactly with the matrix exponential (:func:`zoh_discretize`),
    plus ``w ~ N(0, diag(noise_sd²))`` per step.

    Parameters
    ----------
    mean_motion : float
        ``n`` (rad/s) of the target's circular orbit; default 0.001027
        (about 850 km altitude, as in the spacecraft-rendezvous benchmark
        of Lesser et al. 2013).
    dt : float
        Sampling period (s), default 30.
    noise_sd : float or 4 floats
        Default (0.5, 0.5, 0.01, 0.01) (m, m, m/s, m/s).
    thrust : float
        Magnitude of the default actions (m/s²), default 0.005 (a velocity
        change of 0.15 m/s per step).
    actions : sequence of (ux, uy)
        Default: no thrust and ±``thrust`` along each axis (5 actions).
    """

    mean_motion: float = 0.001027
    dt: float = 30.0
    noise_sd: float | tuple[float, ...] = (0.5, 0.5, 0.01, 0.01)
    thrust: float = 0.005
    actions: tuple[tuple[float, ...], ...] = ()
    name: str = "cwh"
    state_dim: int = field(default=4, init=False)
    action_dim: int = field(default=2, init=False)
    noise: DiagonalGaussian = field(init=False)

    def __post_init__(self) -> None:
        for k in ("mean_motion", "dt", "thrust"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{k} must be finite and > 0, got {v!r}")
            object.__setattr__(self, k, float(v))
        object.__setattr__(self, "noise_sd", _sd_tuple(self.noise_sd, 4))
        object.__setattr__(self, "noise", DiagonalGaussian(self.noise_sd))
        u = self.thrust
        acts = self.actions or ((0.0, 0.0), (u, 0.0), (-u, 0.0), (0.0, u), (0.0, -u))
        object.__setattr__(self, "actions", _action_tuple(acts, 2))
        Ad, Bd = zoh_discretize(self.continuous_A, self.continuous_B, self.dt)
        Ad.setflags(write=False)
        Bd.setflags(write=False)
        object.__setattr__(self, "_AB", (Ad, Bd))

    @property
    def continuous_A(self) -> np.ndarray:
        """Continuous-time state matrix (4, 4)."""
        n = self.mean_motion
        return np.array(
            [
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [3.0 * n * n, 0.0, 0.0, 2.0 * n],
                [0.0, 0.0, -2.0 * n, 0.0],
            ]
        )

    @property
    def continuous_B(self) -> np.ndarray:
        """Continuous-time input matrix (4, 2)."""
        return np.vstack([np.zeros((2, 2)), np.eye(2)])

    @property
    def A(self) -> np.ndarray:
        """Discrete state matrix ``e^{Ac dt}`` (4, 4)."""
        return self._AB[0]

    @property
    def B(self) -> np.ndarray:
        """Discrete input matrix ``∫_0^dt e^{Ac s} ds Bc`` (4, 2)."""
        return self._AB[1]


@dataclass(frozen=True, eq=False)
class TransitionSampler:
    """A picklable data factory: ``sampler(seed)`` draws ``n`` transitions of ``system``.

    For sweeps over data seeds (:func:`kdrc.distributed.sweep`): the data are
    drawn inside each task, on the worker, from the seed alone.

    Parameters
    ----------
    system
        Any system accepted by :func:`sample_transitions`.
    n : int
    lower, upper : sequence of float
        The box the states are drawn from.
    actions : sequence of actions, optional
        Default: the system's.
    state_names, action_names : sequence of str, optional
    """

    system: Any
    n: int
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    actions: tuple[tuple[float, ...], ...] | None = None
    state_names: tuple[str, ...] = ()
    action_names: tuple[str, ...] = ()

    def __call__(self, seed: int) -> Transitions:
        return sample_transitions(
            self.system,
            self.n,
            lower=self.lower,
            upper=self.upper,
            actions=self.actions,
            seed=seed,
            state_names=self.state_names,
            action_names=self.action_names,
        )


# --------------------------------------------------------------------------- registry


def _make_tcl(
    noise_sd: float | None = None,
    noise_uniform: float | None = None,
    cls: type = TCL,
    **params: Any,
) -> TCL:
    """TCL with the authors' noise, or normal(0, noise_sd), or uniform(-W, W)."""
    if noise_sd is not None and noise_uniform is not None:
        raise InputError("give noise_sd or noise_uniform, not both")
    if noise_sd is not None:
        if not noise_sd > 0:
            raise InputError(f"noise_sd must be > 0, got {noise_sd}")
        params["noise"] = stats.norm(0.0, float(noise_sd))
    elif noise_uniform is not None:
        if not noise_uniform > 0:
            raise InputError(f"noise_uniform must be > 0, got {noise_uniform}")
        w = float(noise_uniform)
        params["noise"] = stats.uniform(-w, 2 * w)
    return cls(**params)


@dataclass(frozen=True, eq=False)
class SystemSpec:
    """A built-in system: a factory and the defaults a front end needs.

    Calling the spec, ``spec(**params)``, builds the system.

    Attributes
    ----------
    name : str
    factory : callable
        ``factory(**params) -> system``.
    description : str
    parameters : dict
        Parameter name -> one-line description (with the default).
    state_names, action_names : tuple of str
        Column names for data files.
    lower, upper : tuple of float
        Default box the states of simulated transitions are drawn from.
    safe_set : Box
        Default safe set (safety and reach-avoid problems).
    target : Box or None
        Default target (reach-avoid), inside ``safe_set``.
    """

    name: str
    factory: Callable[..., Any]
    description: str
    parameters: dict[str, str]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    safe_set: Box
    target: Box | None = None

    def __call__(self, **params: Any) -> Any:
        try:
            return self.factory(**params)
        except TypeError as exc:
            raise InputError(
                f"system {self.name!r}: {exc}; parameters: {sorted(self.parameters)}"
            ) from exc


#: The parameters of the TCL's factory (``_make_tcl``), shared by ``tcl`` and ``tcl-power``.
_TCL_PARAMETERS = {
    "noise_sd": "normal(0, sd) noise instead of the authors' truncated normal",
    "noise_uniform": "uniform(-W, W) noise instead of the authors'",
    "R": "thermal resistance, °C/kW (2)",
    "C": "thermal capacitance, kWh/°C (2)",
    "theta": "ambient temperature, °C (32)",
    "h": "sampling period, hours (5/60)",
    "P": "power, kW (14)",
    "eta": "efficiency (0.7)",
}

#: Built-in systems by name: ``SYSTEMS[name](**params)`` builds one.
SYSTEMS: dict[str, SystemSpec] = {
    "tcl": SystemSpec(
        name="tcl",
        factory=_make_tcl,
        description="thermostatically controlled load of the paper (1-D, a in {0, 1})",
        parameters=_TCL_PARAMETERS,
        state_names=("temp",),
        action_names=("on",),
        lower=(19.0,),
        upper=(22.0,),
        safe_set=Box((19.0,), (22.0,)),
    ),
    "tcl-power": SystemSpec(
        name="tcl-power",
        factory=functools.partial(_make_tcl, cls=PowerTCL),
        description="the TCL with a continuous cooling power (1-D, a in [0, 1])",
        parameters={
            **_TCL_PARAMETERS,
            "P": "power at a = 1, kW (14)",
            "actions": "the power levels a problem uses ((0, 0.25, 0.5, 0.75, 1))",
        },
        state_names=("temp",),
        action_names=("power",),
        lower=(19.0,),
        upper=(22.0,),
        safe_set=Box((19.0,), (22.0,)),
    ),
    "double-integrator": SystemSpec(
        name="double-integrator",
        factory=DoubleIntegrator,
        description="sampled double integrator (position, velocity), a in {-1, 0, 1}",
        parameters={
            "dt": "sampling period (0.25)",
            "noise_sd": "noise sd of position and velocity ((0.02, 0.1)); one value for both",
            "actions": "finite set of accelerations (((-1,), (0,), (1,)))",
        },
        state_names=("pos", "vel"),
        action_names=("acc",),
        lower=(-1.0, -1.0),
        upper=(1.0, 1.0),
        safe_set=Box((-1.0, -1.0), (1.0, 1.0)),
        target=Box((-0.25, -0.25), (0.25, 0.25)),
    ),
    "cwh": SystemSpec(
        name="cwh",
        factory=CWH,
        description="planar Clohessy-Wiltshire-Hill relative dynamics (x, y, vx, vy), 5 thrusts",
        parameters={
            "mean_motion": "orbit mean motion n, rad/s (0.001027)",
            "dt": "sampling period, s (30)",
            "noise_sd": "noise sd of x, y, vx, vy ((0.5, 0.5, 0.01, 0.01)); one value for all",
            "thrust": "magnitude of the default thrust actions, m/s² (0.005)",
            "actions": "finite set of (ux, uy) (none and ±thrust per axis)",
        },
        state_names=("x", "y", "vx", "vy"),
        action_names=("ux", "uy"),
        lower=(-50.0, -50.0, -0.5, -0.5),
        upper=(50.0, 50.0, 0.5, 0.5),
        safe_set=Box((-50.0, -50.0, -0.5, -0.5), (50.0, 50.0, 0.5, 0.5)),
        target=Box((-10.0, -10.0, -0.1, -0.1), (10.0, 10.0, 0.1, 0.1)),
    ),
}
