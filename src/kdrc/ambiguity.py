"""Ambiguity sets: the worst-case expectation of a value function around the CME.

An ambiguity set is a frozen specification with one job.  ``bind(cme)``
prepares what it needs from a fitted embedding once (factorisations, Gram
matrices) and returns an object whose ``worst_case`` maps the next-stage
values at the data's next states to the worst-case expectation at a batch of
queries, for every action and radius.  The dynamic programme only calls
``worst_case``; new ambiguity sets plug in without touching it.

Shapes: ``values`` (m, R) — one column per radius (each radius has its own
value function); ``gram`` (n, m) from ``cme.query_gram``; ``actions`` (M, p);
result (n, M, R).  ``sense`` is ``"inf"`` (safety: the adversary lowers the
probability) or ``"sup"`` (cost: the adversary raises the cost).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from ._validation import nonnegative
from .calibration import bootstrap_radius, check_confidence
from .embedding import ConditionalMeanEmbedding
from .errors import InputError, ShapeError
from .rkhs import RKHSNorm

Sense = Literal["inf", "sup"]


class BoundAmbiguity(Protocol):
    """An ambiguity set prepared for one fitted embedding."""

    radii: tuple[float, ...]

    def worst_case(
        self, values: np.ndarray, gram: np.ndarray, actions: np.ndarray, sense: Sense
    ) -> np.ndarray:
        """Worst-case expectations (n, M, R)."""
        ...


class AmbiguitySet(Protocol):
    """Specification of an ambiguity set."""

    name: str

    @property
    def radii(self) -> tuple[float, ...]: ...

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> BoundAmbiguity: ...


def _radii(radii) -> tuple[float, ...] | str:
    if isinstance(radii, str):
        if radii != "auto":
            raise InputError(f"radii must be a list of numbers >= 0 or 'auto', got {radii!r}")
        return radii
    r = tuple(nonnegative(x, "radius ε") for x in np.atleast_1d(np.asarray(radii, dtype=float)))
    if not r:
        raise InputError("give at least one radius")
    return r


def resolve_radii(spec, cme: ConditionalMeanEmbedding, actions) -> tuple[tuple[float, ...], object]:
    """The radii of ``spec``; ``"auto"`` is calibrated by the bootstrap of the CME error.

    Returns the radii and the :class:`~kdrc.calibration.RadiusCalibration` (or None).
    """
    if spec.radii != "auto":
        return tuple(spec.radii), None
    if actions is None:
        raise InputError("radii = 'auto' needs the problem's actions")
    cal = bootstrap_radius(
        cme, actions, confidence=spec.confidence, replicates=spec.replicates, seed=spec.seed
    )
    return (cal.radius,), cal


def _check_calibration(spec) -> None:
    check_confidence(spec.confidence)
    if int(spec.replicates) != spec.replicates or spec.replicates < 2:
        raise InputError(f"replicates must be an integer >= 2, got {spec.replicates!r}")


def _check(values: np.ndarray, gram: np.ndarray, R: int) -> np.ndarray:
    V = np.asarray(values, dtype=float)
    if V.ndim != 2 or V.shape[1] != R:
        raise ShapeError(f"values must have shape (m, {R}), got {V.shape}")
    if gram.shape[1] != V.shape[0]:  # gram: array or QueryGram
        raise ShapeError(f"gram has {gram.shape[1]} columns, values {V.shape[0]} rows")
    return V


@dataclass(frozen=True)
class Nominal:
    """No ambiguity (ε = 0): the CME's estimate of the expectation."""

    name: str = field(default="nominal", init=False)

    @property
    def radii(self) -> tuple[float, ...]:
        return (0.0,)

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundNominal:
        return _BoundNominal(cme)


@dataclass(frozen=True, eq=False)
class _BoundNominal:
    cme: ConditionalMeanEmbedding
    radii: tuple[float, ...] = (0.0,)

    def worst_case(self, values, gram, actions, sense: Sense) -> np.ndarray:
        V = _check(values, gram, 1)
        return self.cme.expect(V, gram=gram, actions=actions)


@dataclass(frozen=True)
class MMDBall:
    """The paper's MMD ball, relaxed to an RKHS ball (its support function).

    ``inf/sup_P E_P[f] ≈ ⟨f, ψ̂(x, a)⟩ ∓ ε ‖f‖_H``.  The RKHS ball contains
    elements that embed no probability distribution, so for safety this is a
    conservative (lower) bound on the exact MMD-ball value.  ``ε‖f‖`` does not
    depend on (x, a): at a stage the robust term shifts every action equally.

    Parameters
    ----------
    radii : sequence of float, or "auto"
        ε ≥ 0 values, all solved in one pass; ``"auto"``: one radius, the
        bootstrap (1 − δ) quantile of the CME's error (:mod:`kdrc.calibration`).
    confidence, replicates, seed
        1 − δ, bootstrap resamples and seed of the ``"auto"`` radius.
    norm : RKHSNorm, optional
        How ‖f‖_H is estimated (kernel, points, λ'); defaults to the
        embedding's output kernel at the data's next states with λ' = λ_eff.
    """

    radii: tuple[float, ...] | str = (0.0, 0.01, 0.05)
    norm: RKHSNorm | None = None
    confidence: float = 0.95
    replicates: int = 100
    seed: int = 0
    name: str = field(default="mmd-ball", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "radii", _radii(self.radii))
        _check_calibration(self)

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundMMDBall:
        spec = self.norm or RKHSNorm()
        if spec.points is not None:
            raise InputError(
                "mmd-ball: custom RKHS-norm points are not supported inside the DP "
                "(values are known at the data's next states)"
            )
        norm = RKHSNorm(spec.kernel, None, spec.regularization).fit(
            cme.transitions_.next_states,
            cme.output_kernel_,
            cme.lambda_eff_,
            approximation=cme.approximation,
            dense=cme.factorization == "dense",
        )
        radii, cal = resolve_radii(self, cme, actions)
        return _BoundMMDBall(cme, radii, norm, cal)


@dataclass(frozen=True, eq=False)
class _BoundMMDBall:
    cme: ConditionalMeanEmbedding
    radii: tuple[float, ...]
    norm: RKHSNorm
    calibration: object = None

    def worst_case(self, values, gram, actions, sense: Sense) -> np.ndarray:
        V = _check(values, gram, len(self.radii))
        nominal = self.cme.expect(V, gram=gram, actions=actions)
        shift = np.asarray(self.radii) * self.norm.norm(V)
        return nominal - shift if sense == "inf" else nominal + shift


AMBIGUITY_SETS: dict[str, type] = {"nominal": Nominal, "mmd-ball": MMDBall}
