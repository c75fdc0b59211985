"""An additive-noise transition model learned from data: ``x⁺ = f(x, a) + w``.

The conditional mean embedding estimates the whole law of ``x⁺`` at each query from
the transitions near it (a few hundred effective samples, fewer at the edges of the
data).  When the user can declare that the noise is *additive* — its law does not
depend on the state or the action, as in a thermostat, a double integrator pushed by
random forces, or any ``x⁺ = f(x, a) + w`` model — every transition informs the noise
law at every state, and only the mean ``f`` has to be learned locally.  That is what
:class:`AdditiveNoiseModel` does:

* **The mean.**  Per action ``a`` of a finite set and per coordinate of the increment
  ``x⁺ − x``: kernel ridge regression on the standardised states with an unpenalised
  affine part and a Gaussian-kernel part (Nyström features, pivoted-Cholesky landmarks,
  :func:`kdrc.kernels.features.fit_feature_map`).  The affine part makes a linear
  system exact and keeps the fit from shrinking a slope towards zero; the kernel part
  takes what is not linear.  Its length scale (a factor times the states' std) and λ
  are chosen per action and coordinate by the closed-form leave-one-out error of the
  mean, ``e_i / (1 − h_ii)`` with ``h`` the diagonal of the hat matrix: the smoothest
  candidate (fewest effective degrees of freedom ``Σ h_ii``) within one paired standard
  error of the best (the one-standard-error rule).
* **The noise.**  The residuals pooled over all transitions, in the *modified* form
  ``e_i / sqrt(1 − h_ii)`` centred per coordinate (Davison & Hinkley 1997, §6.2.3: the
  raw residuals of a smoother are shrunk by ``1 − h_ii``).  The noise law is their
  empirical law (:class:`ResidualNoise`), with no smoothing: the pooled empirical law
  is the nonparametric maximum-likelihood estimate and needs no bandwidth, and it keeps
  heavy tails as they are.
* **The check that the declaration holds.**  With ``check_residuals=True`` (the
  default) ``fit`` refuses, with a :class:`ResidualCheckError` naming the check, data
  whose residuals' spread changes by more than ``max_spread_ratio`` between the
  quartile bins of any state coordinate, or between actions (check ``"spread"``): such
  noise depends on the state and the pooled law would misstate it everywhere.

The fitted model has ``state_dim``, ``mean_next(states, actions)`` and ``noise``: it is
an additive-noise *system* as :mod:`kdrc.reference` understands one, so the exact grid
dynamic programme of :func:`kdrc.grid_dp` / :func:`kdrc.grid_dp_nd` solves it
(:func:`kdrc.control.solve_additive` does that and checks what the grid needs).  The
error left is that of ``f̂`` (O(σ / sqrt(m_a)) for a smooth ``f``) and of the empirical
noise law (O(1 / sqrt(m))), not of a local law at every query: on the benchmarks of
``docs/accuracy.md`` the stage-0 error is about half the embedding's in 1-D and a
twentieth on the double integrator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from kdrc.core.errors import InputError, NumericalError
from kdrc.core.transitions import Transitions
from kdrc.core.validation import as_matrix, check_is_fitted, positive
from kdrc.embedding.base import BaseEstimator
from kdrc.kernels.base import Gaussian
from kdrc.kernels.features import FeatureMap, Nystrom, fit_feature_map

__all__ = [
    "DEFAULT_GRID_CELLS",
    "MIN_TRANSITIONS_PER_ACTION",
    "AdditiveNoiseModel",
    "EmpiricalLaw",
    "ResidualCheckError",
    "ResidualNoise",
    "loo_ridge",
]

#: Fewest transitions per action the mean regression accepts.
MIN_TRANSITIONS_PER_ACTION = 30

#: A residual coordinate whose spread is below this fraction of the next states' scale
#: is treated as deterministic (e.g. a position updated exactly from a velocity).
DETERMINISTIC_TOL = 1e-9

#: Quantile bins per state coordinate of the spread check.
SPREAD_BINS = 4

#: Default cells per axis of the grid that solves a fitted model
#: (:func:`kdrc.control.solve_additive`), by state dimension (d >= 4: give them).
DEFAULT_GRID_CELLS = {1: 3000, 2: 150, 3: 40}


class ResidualCheckError(InputError):
    """The data contradict ``noise = "additive"``: the named check failed.

    Attributes
    ----------
    check : str
        ``"spread"`` (the residuals' spread depends on the state or the action) or
        ``"independence"`` (residual coordinates are correlated where a solver needs
        independent ones).
    """

    def __init__(self, check: str, message: str) -> None:
        self.check = check
        super().__init__(message)


@dataclass(frozen=True, eq=False)
class EmpiricalLaw:
    """The empirical law of univariate samples: a step CDF with a jump of 1/n at each.

    ``cdf`` and ``support`` are what the grid dynamic programmes of
    :mod:`kdrc.reference` integrate over their cells (exact cell masses).
    """

    samples: np.ndarray

    def __post_init__(self) -> None:
        s = np.sort(np.asarray(self.samples, dtype=float).ravel())
        if s.size == 0 or not np.all(np.isfinite(s)):
            raise InputError("an empirical law needs at least one finite sample")
        s.setflags(write=False)
        object.__setattr__(self, "samples", s)

    def cdf(self, x) -> np.ndarray:
        """``#{samples <= x} / n``, elementwise."""
        x = np.asarray(x, dtype=float)
        return np.searchsorted(self.samples, x, side="right") / self.samples.size

    def support(self) -> tuple[float, float]:
        """An interval that holds every sample (ends widened by a rounding margin)."""
        lo, hi = float(self.samples[0]), float(self.samples[-1])
        pad = 1e-12 * max(1.0, abs(lo), abs(hi))
        return lo - pad, hi + pad

    def mean(self) -> float:
        return float(self.samples.mean())

    def std(self) -> float:
        return float(self.samples.std())


@dataclass(frozen=True, eq=False)
class ResidualNoise:
    """The pooled residuals as a noise law: their joint empirical law, (m, d) samples.

    ``marginals`` gives the coordinates' empirical laws (what
    :func:`kdrc.grid_dp_nd` integrates; it assumes independent coordinates, which
    :func:`kdrc.control.solve_additive` checks); in 1-D ``cdf`` and ``support`` are the
    one coordinate's.  ``rvs`` resamples whole rows, so a Monte Carlo rollout of the
    model keeps any dependence between the coordinates.
    """

    samples: np.ndarray

    def __post_init__(self) -> None:
        s = np.array(as_matrix(self.samples, "residuals"), dtype=float)
        s.setflags(write=False)
        object.__setattr__(self, "samples", s)
        object.__setattr__(
            self, "_marginals", tuple(EmpiricalLaw(s[:, j]) for j in range(s.shape[1]))
        )

    @property
    def dim(self) -> int:
        return int(self.samples.shape[1])

    @property
    def marginals(self) -> tuple[EmpiricalLaw, ...]:
        return self._marginals  # type: ignore[attr-defined]

    def _univariate(self) -> EmpiricalLaw:
        if self.dim != 1:
            raise InputError(
                f"the residual law is {self.dim}-dimensional; use its marginals or rvs"
            )
        return self.marginals[0]

    def cdf(self, x) -> np.ndarray:
        """The CDF of a 1-D residual law."""
        return self._univariate().cdf(x)

    def support(self) -> tuple[float, float]:
        """The support of a 1-D residual law."""
        return self._univariate().support()

    def rvs(self, size, random_state=None) -> np.ndarray:
        """``size[0]`` rows drawn with replacement: (n, d)."""
        n = int(size[0] if isinstance(size, tuple | list) else size)
        rng = np.random.default_rng(random_state)
        return self.samples[rng.integers(0, self.samples.shape[0], size=n)]


@dataclass(frozen=True, eq=False)
class _CoordinateFit:
    """One action's ridge fit of one increment coordinate."""

    factor: float
    regularization: float
    loo_mse: float
    features: FeatureMap
    coef: np.ndarray  # (1 + d + r,): intercept, slopes, kernel part
    chol: np.ndarray  # lower Cholesky factor of ΦᵀΦ + diag(penalty)
    dof: float  # effective degrees of freedom Σ h_ii
    sigma: float  # residual scale: the RMS of the modified residuals

    def predict(self, Z: np.ndarray) -> np.ndarray:
        return _design(Z, self.features) @ self.coef

    def leverage(self, Z: np.ndarray) -> np.ndarray:
        """``φ(z)ᵀ (ΦᵀΦ + diag(penalty))⁻¹ φ(z)`` at new points (no inverse formed)."""
        return _leverage(self.chol, _design(Z, self.features))


def _design(Z: np.ndarray, features: FeatureMap) -> np.ndarray:
    return np.hstack([np.ones((Z.shape[0], 1)), Z, features.transform(Z)])


def _leverage(chol: np.ndarray, Phi: np.ndarray) -> np.ndarray:
    """``φ_iᵀ A⁻¹ φ_i`` for the rows of ``Phi``, with ``chol`` A's lower Cholesky factor."""
    half = linalg.solve_triangular(chol, Phi.T, lower=True, check_finite=False)
    return np.einsum("ij,ij->j", half, half)


def loo_ridge(Phi: np.ndarray, Y: np.ndarray, penalty: np.ndarray, *, return_factor=False):
    """Ridge regression of ``Y`` on the design ``Phi`` with its leave-one-out residuals.

    Minimises ``‖Y − Φ c‖² + Σ_j penalty_j c_j²`` (one Cholesky factorisation of
    ``ΦᵀΦ + diag(penalty)``, no inverse formed).

    Parameters
    ----------
    Phi : (n, q) array
    Y : (n, t) array
    penalty : (q,) array of positive floats

    Returns
    -------
    coef : (q, t) array
    residuals : (n, t) array
        In-sample residuals ``e = Y − Φ c``.
    leverage : (n,) array
        The hat matrix's diagonal ``h_ii``; the leave-one-out residuals are
        ``e_i / (1 − h_ii)`` exactly.
    factor : (q, q) array
        With ``return_factor``: the lower Cholesky factor of ``ΦᵀΦ + diag(penalty)``.
    """
    A = Phi.T @ Phi
    A[np.diag_indices_from(A)] += penalty
    try:
        c, low = linalg.cho_factor(A, lower=True, check_finite=False)
    except linalg.LinAlgError as exc:
        raise NumericalError(f"the ridge system is not positive definite: {exc}") from None
    coef = linalg.cho_solve((c, low), Phi.T @ Y, check_finite=False)
    leverage = _leverage(c, Phi)
    if return_factor:
        return coef, Y - Phi @ coef, leverage, np.tril(c)
    return coef, Y - Phi @ coef, leverage


def _one_se_choice(candidates: list[tuple[np.ndarray, np.ndarray]]) -> int:
    """The smoothest candidate whose leave-one-out error is within one standard error of
    the best's: ``candidates`` are (in-sample residuals e, leverages h) per candidate.

    The squared leave-one-out residuals ``(e_i / (1 − h_ii))²`` are compared *paired*
    with the best candidate's (the standard error of the mean difference, over the same
    transitions), and smoothness is the effective degrees of freedom ``Σ h_ii``.  Taking
    the plain minimum instead picks, among candidates whose errors differ by less than
    their noise, a wiggly one about as often as a smooth one (a kernel part of ±0.02
    ripples on a linear mean was seen at n = 1000).
    """
    sq = [(e / np.clip(1.0 - h, 1e-12, None)) ** 2 for e, h in candidates]
    mse = np.array([s.mean() for s in sq])
    best = int(np.argmin(mse))
    df = np.array([h.sum() for _, h in candidates])
    ok = []
    for k, s in enumerate(sq):
        diff = s - sq[best]
        se = diff.std() / np.sqrt(diff.size)
        if mse[k] - mse[best] <= se:
            ok.append(k)
    return min(ok, key=lambda k: (df[k], k))


def _spread(r: np.ndarray) -> float:
    """A robust spread: 1.4826 × the median absolute deviation (the sd for a normal)."""
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


class AdditiveNoiseModel(BaseEstimator):
    """Learn ``x⁺ = f(x, a) + w`` from transitions: ``f`` by kernel ridge, ``w`` pooled.

    See the module docstring for the method.  Declare it only for noise that does not
    depend on the state or the action; ``fit`` checks that (``check_residuals``).

    Parameters
    ----------
    length_scale_factors : sequence of float
        Candidate Gaussian length scales of the mean's kernel part, as factors of the
        standardised states (1.0 = one std); chosen per action and coordinate by
        leave-one-out (one-standard-error rule).
    regularizations : sequence of float
        Candidate λ of the kernel part (the penalty is ``n_a λ``, scale-free); chosen
        jointly with the length scale.
    rank : int
        Nyström features of the kernel part (at most; pivoted Cholesky stops earlier
        when a wide kernel needs fewer).
    seed : int
        Seed of the Nyström subsample.
    check_residuals : bool
        Refuse data whose residuals' spread depends on the state or the action.
    max_spread_ratio : float
        The largest ratio of residual spreads (robust: 1.4826 × MAD) between the
        quartile bins of a state coordinate, or between actions, that the check
        accepts.

    Attributes
    ----------
    actions_ : (M, p) array
        The finite action set (the ``actions`` given to ``fit``, else the data's
        distinct actions).
    counts_ : (M,) int array
        Transitions per action.
    residuals_ : (m, d) array
        The modified, centred residuals, in the data's order.
    noise_ : ResidualNoise
        Their empirical law.
    selection_ : list of dict
        Per action and coordinate: the length-scale factor, λ and leave-one-out MSE
        chosen.
    residual_checks_ : dict
        The spread ratios found (per state coordinate and between actions), the
        residual coordinates treated as deterministic, and the residuals' rank
        correlations.
    transitions_ : Transitions
    """

    def __init__(
        self,
        length_scale_factors=(0.1, 0.2, 0.4, 0.8, 1.6),
        regularizations=(1e-6, 1e-4, 1e-2, 1.0, 100.0),
        rank: int = 200,
        seed: int = 0,
        check_residuals: bool = True,
        max_spread_ratio: float = 2.0,
    ) -> None:
        self.length_scale_factors = length_scale_factors
        self.regularizations = regularizations
        self.rank = rank
        self.seed = seed
        self.check_residuals = check_residuals
        self.max_spread_ratio = max_spread_ratio

    # -- the system protocol of kdrc.reference ------------------------------------------

    @property
    def state_dim(self) -> int:
        check_is_fitted(self, "transitions_")
        return self.transitions_.state_dim

    @property
    def action_dim(self) -> int:
        check_is_fitted(self, "transitions_")
        return self.transitions_.action_dim

    @property
    def noise(self) -> ResidualNoise:
        check_is_fitted(self, "noise_")
        return self.noise_

    def mean_next(self, states, actions) -> np.ndarray:
        """``f̂(x, a)``: (n, d); ``actions`` is (n, p) or one (1, p) row for all states.

        Raises
        ------
        InputError
            An action that is not one of ``actions_``.
        """
        check_is_fitted(self, "fits_")
        X = as_matrix(states, "states", self.state_dim)
        A = as_matrix(actions, "actions", self.action_dim)
        if A.shape[0] == 1 and X.shape[0] != 1:
            A = np.broadcast_to(A, (X.shape[0], A.shape[1]))
        elif A.shape[0] != X.shape[0]:
            raise InputError(f"{A.shape[0]} actions for {X.shape[0]} states")
        index = self.action_index(A)
        Z = self._standardised(X)
        out = X.copy()
        for j in np.unique(index):
            rows = index == j
            for c, fit in enumerate(self.fits_[j]):
                out[rows, c] += fit.predict(Z[rows])
        return out

    def mean_halfwidth(self, states, action, confidence: float) -> np.ndarray:
        """Half-width of a simultaneous confidence band for ``f(·, action)``: (n, d).

        Per coordinate, Scheffé's band of the linear smoother:
        ``sqrt(χ²_{dof}(confidence)) · σ̂ · sqrt(φ(x)ᵀ (ΦᵀΦ + Λ)⁻¹ φ(x))`` with ``dof`` its
        effective degrees of freedom ``Σ h_ii`` and ``σ̂`` the residuals' RMS (variance
        only: the smoothing bias is not included, which the affine part keeps small).
        """
        from scipy import stats

        check_is_fitted(self, "fits_")
        X = as_matrix(states, "states", self.state_dim)
        j = int(self.action_index(as_matrix(action, "action", self.action_dim))[0])
        Z = self._standardised(X)
        out = np.empty_like(X)
        for c, fit in enumerate(self.fits_[j]):
            z = np.sqrt(stats.chi2.ppf(confidence, max(fit.dof, 1.0)))
            out[:, c] = z * fit.sigma * np.sqrt(np.maximum(fit.leverage(Z), 0.0))
        return out

    def _standardised(self, X: np.ndarray) -> np.ndarray:
        """States on the scale the mean was fitted on (the data's mean and std)."""
        return (X - self.state_mean_) / self.state_scale_

    def sample_next(self, states, actions, rng: np.random.Generator) -> np.ndarray:
        """One draw of ``x⁺`` per state from the fitted model (for Monte Carlo)."""
        mean = self.mean_next(states, actions)
        return mean + self.noise.rvs((mean.shape[0],), random_state=rng)

    def action_index(self, actions) -> np.ndarray:
        """Index into ``actions_`` of each row of ``actions``: (n,) int.

        Raises
        ------
        InputError
            A row that is not one of ``actions_``.
        """
        check_is_fitted(self, "actions_")
        A = as_matrix(actions, "actions", self.action_dim)
        match = np.all(A[:, None, :] == self.actions_[None, :, :], axis=2)
        found = match.any(axis=1)
        if not found.all():
            bad = A[int(np.argmin(found))]
            raise InputError(
                f"action {bad.tolist()} is not one of the fitted actions {self.actions_.tolist()}"
            )
        return np.argmax(match, axis=1)

    # -- fitting ------------------------------------------------------------------------

    def _check_params(self) -> tuple[np.ndarray, np.ndarray]:
        factors = np.asarray(self.length_scale_factors, dtype=float).ravel()
        lams = np.asarray(self.regularizations, dtype=float).ravel()
        for name, arr in (("length_scale_factors", factors), ("regularizations", lams)):
            if arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise InputError(f"{name} must be a non-empty sequence of positive floats")
        if isinstance(self.rank, bool) or int(self.rank) != self.rank or self.rank < 1:
            raise InputError(f"rank must be an integer >= 1, got {self.rank!r}")
        if positive(self.max_spread_ratio, "max_spread_ratio") <= 1.0:
            raise InputError(f"max_spread_ratio must be > 1, got {self.max_spread_ratio}")
        return factors, lams

    def fit(self, transitions: Transitions, *, actions=None) -> AdditiveNoiseModel:
        """Fit the mean per action and pool the residuals.

        Parameters
        ----------
        transitions : Transitions
        actions : (M, p) array, optional
            The finite action set (a problem's ``action_array``); every action needs at
            least :data:`MIN_TRANSITIONS_PER_ACTION` transitions taken with exactly that
            action.  Default: the data's distinct actions (at most 64 of them).

        Returns
        -------
        self

        Raises
        ------
        InputError
            Bad parameters; an action with too few transitions; continuous actions
            without an action set.
        ResidualCheckError
            The residuals contradict additive noise (``check_residuals``).
        """
        self._reset_fitted()
        try:
            self._fit(transitions, actions)
        except BaseException:
            self._reset_fitted()
            raise
        return self

    def _fit(self, tr: Transitions, actions) -> None:
        if not isinstance(tr, Transitions):
            raise InputError(f"fit needs Transitions, got {type(tr).__name__}")
        factors, lams = self._check_params()
        if actions is None:
            actions = np.unique(tr.actions, axis=0)
            if actions.shape[0] > 64:
                raise InputError(
                    f"the data hold {actions.shape[0]} distinct actions; the additive model "
                    "fits one mean per action of a finite set: pass actions= (the problem's)"
                )
        actions = as_matrix(actions, "actions", tr.action_dim)
        match = np.all(tr.actions[:, None, :] == actions[None, :, :], axis=2)
        counts = match.sum(axis=0)
        for j, n in enumerate(counts):
            if n < MIN_TRANSITIONS_PER_ACTION:
                raise InputError(
                    f"action {actions[j].tolist()} was taken in {int(n)} transitions; the "
                    f"additive model needs at least {MIN_TRANSITIONS_PER_ACTION} per action"
                )
        mean = tr.states.mean(axis=0)
        scale = tr.states.std(axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        Z = (tr.states - mean) / scale
        d = tr.state_dim
        residuals = np.full((tr.m, d), np.nan)
        fits, selection = [], []
        for j in range(actions.shape[0]):
            rows = np.flatnonzero(match[:, j])
            target = tr.next_states[rows] - tr.states[rows]
            per_coord, resid = self._fit_action(Z[rows], target, factors, lams)
            fits.append(per_coord)
            residuals[rows] = resid
            selection.extend(
                {
                    "action": actions[j].tolist(),
                    "coordinate": c,
                    "length_scale_factor": f.factor,
                    "length_scale": (f.factor * scale).tolist(),
                    "regularization": f.regularization,
                    "loo_mse": f.loo_mse,
                }
                for c, f in enumerate(per_coord)
            )
        used = match.any(axis=1)
        if not used.all():
            # transitions with actions outside the set inform no mean; leave them out
            residuals = residuals[used]
        residuals -= residuals.mean(axis=0)
        checks = _residual_checks(
            tr.states[used], match[used], residuals, tr.next_states, self.max_spread_ratio
        )
        if self.check_residuals and checks["failed"] is not None:
            raise ResidualCheckError("spread", checks["failed"])
        self.actions_ = actions
        self.counts_ = counts.astype(np.int64)
        self.state_mean_ = mean
        self.state_scale_ = scale
        self.fits_ = tuple(fits)
        self.selection_ = selection
        self.residuals_ = residuals
        self.noise_ = ResidualNoise(residuals)
        self.residual_checks_ = checks
        self.transitions_ = tr

    def _fit_action(self, Z, target, factors, lams):
        n, d = Z.shape
        t = target.shape[1]
        cands = []  # (factor, lam, fmap, coef (q, t), e (n, t), h (n,))
        for f in factors:
            kernel = Gaussian.from_length_scale(float(f))
            fmap = fit_feature_map(
                Nystrom(rank=int(min(self.rank, n)), seed=int(self.seed)), kernel, Z
            )
            Phi = _design(Z, fmap)
            q0 = 1 + d
            for lam in lams:
                penalty = np.full(Phi.shape[1], n * lam)
                penalty[:q0] = n * 1e-12  # the affine part: unpenalised but for stability
                coef, e, h, chol = loo_ridge(Phi, target, penalty, return_factor=True)
                cands.append((float(f), float(lam), fmap, coef, e, h, chol))
        fits, resid = [], []
        for c in range(t):
            k = _one_se_choice([(e[:, c], h) for *_, e, h, _ in cands])
            f, lam, fmap, coef, e, h, chol = cands[k]
            keep = np.clip(1.0 - h, 1e-12, None)
            mse = float(np.mean((e[:, c] / keep) ** 2))
            modified = e[:, c] / np.sqrt(keep)
            fits.append(
                _CoordinateFit(
                    f,
                    lam,
                    mse,
                    fmap,
                    np.ascontiguousarray(coef[:, c]),
                    chol,
                    float(h.sum()),
                    float(np.sqrt(np.mean(modified**2))),
                )
            )
            resid.append(modified)
        return tuple(fits), np.stack(resid, axis=1)

    def summary(self) -> dict:
        """What the fit chose and found, in a JSON form (recorded in results' metadata)."""
        check_is_fitted(self, "fits_")
        chk = self.residual_checks_
        return {
            "model": "additive noise: kernel ridge mean per action (affine + Gaussian), "
            "pooled modified residuals",
            "actions": self.actions_.tolist(),
            "transitions_per_action": self.counts_.tolist(),
            "selection": self.selection_,
            "residual_sd": self.residuals_.std(axis=0).tolist(),
            "residual_checks": {k: v for k, v in chk.items() if k != "failed"},
            "params": {k: _jsonable(v) for k, v in self.get_params().items()},
        }


def _jsonable(v):
    if isinstance(v, tuple | list | np.ndarray):
        return [float(x) for x in np.asarray(v, dtype=float).ravel()]
    return v


def _residual_checks(X, match, R, next_states, max_ratio: float) -> dict:
    """The spread of the residuals across state bins and actions; their correlations."""
    d = R.shape[1]
    scale_next = np.maximum(np.abs(next_states).max(axis=0), next_states.std(axis=0))
    spreads = np.array([_spread(R[:, c]) for c in range(d)])
    sds = R.std(axis=0)
    deterministic = [
        c for c in range(d) if sds[c] <= DETERMINISTIC_TOL * max(1.0, float(scale_next[c]))
    ]
    active = [c for c in range(d) if c not in deterministic]
    ratios: dict = {}
    failed = None
    worst = 0.0
    for c in active:
        for i in range(X.shape[1]):
            edges = np.quantile(X[:, i], np.linspace(0, 1, SPREAD_BINS + 1))
            bins = np.clip(np.searchsorted(edges, X[:, i], side="right") - 1, 0, SPREAD_BINS - 1)
            s = np.array([_spread(R[bins == b, c]) for b in range(SPREAD_BINS)])
            ratio = float(s.max() / max(s.min(), 1e-300))
            ratios[f"residual {c} over state {i}"] = ratio
            if ratio > max_ratio and ratio > worst:
                lo_b, hi_b = int(np.argmin(s)), int(np.argmax(s))
                worst = ratio
                failed = (
                    f"the residual check 'spread' failed: residual coordinate {c} has spread "
                    f"{s[lo_b]:.3g} for state {i} in [{edges[lo_b]:.4g}, {edges[lo_b + 1]:.4g}]"
                    f" and {s[hi_b]:.3g} in [{edges[hi_b]:.4g}, {edges[hi_b + 1]:.4g}] (ratio "
                    f"{ratio:.2f} > max_spread_ratio {max_ratio:g}): the noise depends on the "
                    "state, so noise = 'additive' does not hold; use the conditional mean "
                    "embedding"
                )
        per_action = np.array(
            [_spread(R[match[:, j], c]) for j in range(match.shape[1]) if match[:, j].any()]
        )
        if per_action.size > 1:
            ratio = float(per_action.max() / max(per_action.min(), 1e-300))
            ratios[f"residual {c} over actions"] = ratio
            if ratio > max_ratio and ratio > worst:
                worst = ratio
                failed = (
                    f"the residual check 'spread' failed: residual coordinate {c} has spread "
                    f"{per_action.min():.3g} under one action and {per_action.max():.3g} "
                    f"under another (ratio {ratio:.2f} > max_spread_ratio {max_ratio:g}): the "
                    "noise depends on the action, so noise = 'additive' does not hold"
                )
    corr = np.eye(d)
    if len(active) > 1:
        ranks = np.argsort(np.argsort(R[:, active], axis=0), axis=0).astype(float)
        corr_a = np.corrcoef(ranks, rowvar=False)
        corr[np.ix_(active, active)] = corr_a
    return {
        "spread": spreads.tolist(),
        "spread_ratios": ratios,
        "max_spread_ratio": max_ratio,
        "deterministic_coordinates": deterministic,
        "rank_correlation": corr.tolist(),
        "failed": failed,
    }
