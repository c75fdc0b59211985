"""The ambiguity-set protocol: a specification, the set bound to an embedding, its worst case.

An ambiguity set is a frozen specification (:class:`AmbiguitySet`) with one
job: ``bind(cme, actions)`` prepares what it needs from a fitted embedding once
(factorisations, Gram matrices) and returns a bound set (:class:`BoundAmbiguity`)
whose ``worst_case`` maps the next-stage values at the data's next states to the
worst-case expectations at a batch of queries, for every action and radius, as a
:class:`WorstCase` record.  The dynamic programme calls only what the protocol
declares; a new set plugs in by subclassing :class:`Bound` (which supplies the
optional capabilities' defaults) and registering its specification in
:data:`AMBIGUITY_SETS`, with no edit to the DP, the problem file or the CLI.

Shapes: ``values`` (m, R), one column per radius (each radius has its own value
function); ``gram`` (n, m) from ``cme.query_gram``; ``actions`` (M, p); the
worst case (n, M, R).  ``sense`` is ``"inf"`` (safety: the adversary lowers the
probability) or ``"sup"`` (cost: the adversary raises the cost).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import numpy as np

from kdrc.ambiguity.calibration import RadiusCalibration, bootstrap_radius, check_confidence
from kdrc.core.errors import InputError, ShapeError
from kdrc.core.validation import nonnegative
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.embedding.gram import QueryGram

__all__ = [
    "AMBIGUITY_SETS",
    "AmbiguitySet",
    "Bound",
    "BoundAmbiguity",
    "Sense",
    "WorstCase",
    "register",
    "resolve_radii",
]

Sense = Literal["inf", "sup"]


@dataclass(frozen=True, eq=False)
class WorstCase:
    """What :meth:`BoundAmbiguity.worst_case` returns.

    Attributes
    ----------
    values : (n, M, R) array
        The conservative side: the worst-case expectation (exact), or a certified
        bound on it on the adversary's side (below it for ``"inf"``, above for
        ``"sup"``).
    other : (n, M, R) array or None
        For sets that keep both sides (``Bound.keeps_other_side``): a certified
        bound on the other side, so the exact worst case lies between ``values``
        and ``other``.
    nominal : (n, M) array or None
        For sets that give it (``Bound.gives_nominal``) and were passed
        ``nominal_values``: the nominal expectations of those values, from the set's
        own weights (the DP's tie-break; rows outside ``needed`` may be 0).  None: the
        DP computes them by a nominal backup.
    """

    values: np.ndarray
    other: np.ndarray | None = None
    nominal: np.ndarray | None = None


@runtime_checkable
class BoundAmbiguity(Protocol):
    """An ambiguity set prepared for one fitted embedding (see :class:`Bound` for defaults).

    Attributes
    ----------
    radii : tuple of float
        The radii solved, one column of values each.
    support_points : (k, d) array or None
        Points besides the data's next states where the set places mass (e.g. an
        mmd-support grid): the DP then also computes values there and passes them
        as ``support_values``.
    skips_rows : bool
        ``worst_case`` accepts ``needed`` (the rows whose values the DP keeps) and
        may answer the other rows only roughly (they must still rank the actions).
    gap_tol : float
        Certified gap of each worst case relative to the range of the values
        (0: exact); the DP treats actions closer than that as tied.
    keeps_other_side : bool
        ``worst_case`` also returns ``WorstCase.other``; the DP then brackets its
        value (:class:`~kdrc.control.result.ValueBounds`).
    calibration : RadiusCalibration or None
        How a calibrated radius was chosen (``radii = "auto"``).
    """

    radii: tuple[float, ...]
    support_points: np.ndarray | None
    skips_rows: bool
    gap_tol: float
    keeps_other_side: bool
    calibration: RadiusCalibration | None

    def worst_case(
        self,
        values: np.ndarray,
        gram: QueryGram | np.ndarray,
        actions: np.ndarray,
        sense: Sense,
        *,
        support_values: np.ndarray | None = None,
        needed: np.ndarray | None = None,
    ) -> WorstCase:
        """Worst-case expectations at the queries of ``gram``, every action and radius."""
        ...

    def diagnostics(self) -> dict[str, Any] | None:
        """What the solver reports about its work so far (None: nothing)."""
        ...

    def release(self) -> None:
        """Stop what the set started for one solve (e.g. worker processes)."""
        ...


class Bound:
    """Defaults of a bound set's optional capabilities; subclass it and write ``worst_case``.

    A subclass sets ``radii`` (and ``calibration`` when it calibrates them) and
    overrides what it supports.
    """

    support_points: np.ndarray | None = None
    skips_rows: ClassVar[bool] = False
    #: ``worst_case`` takes ``nominal_values`` (m,) and may return their nominal
    #: expectations in ``WorstCase.nominal`` (computed with its own weights, in the same
    #: pass), sparing the DP the separate nominal backup of its tie-break.
    gives_nominal: ClassVar[bool] = False
    gap_tol: float = 0.0
    keeps_other_side: bool = False
    calibration: RadiusCalibration | None = None

    def diagnostics(self) -> dict[str, Any] | None:
        return None

    def release(self) -> None:
        return None


class AmbiguitySet(Protocol):
    """Specification of an ambiguity set: a frozen dataclass with a ``name`` and ``bind``."""

    name: str

    @property
    def radii(self) -> tuple[float, ...] | str: ...

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> BoundAmbiguity: ...


def stage_flops(spec, *, m: int, queries: int, actions: int, radii: int) -> float:
    """Order-of-magnitude flops of one stage's worst cases beyond the expectations.

    An optional capability of an :class:`AmbiguitySet`: a specification may define
    ``stage_flops(m=, queries=, actions=, radii=)`` (``queries`` value rows per action:
    the data's next states, the output points and the set's own support points) for
    the resource estimate of :func:`kdrc.core.resources.dp_need`; a set that does not
    costs nothing beyond the expectations (the closed-form sets).
    """
    own = getattr(type(spec), "stage_flops", None)
    if own is None:
        return 0.0
    return float(own(spec, m=int(m), queries=int(queries), actions=int(actions), radii=int(radii)))


def stage_bytes(spec, *, m: int, queries: int, actions: int, blocked: bool) -> int:
    """Bytes a bound set holds across the stages beyond the DP's own arrays.

    An optional capability of an :class:`AmbiguitySet`, like :func:`stage_flops`: a
    specification may define ``stage_bytes(m=, queries=, actions=, blocked=)``
    (``blocked``: a product kernel with a delta action kernel on the exact path) for
    the memory estimate of :func:`kdrc.core.resources.dp_need`; 0 for a set that does
    not (e.g. ``calibrated`` keeps its explicit weights, the query Gram's size).
    """
    own = getattr(type(spec), "stage_bytes", None)
    if own is None:
        return 0
    return int(own(spec, m=int(m), queries=int(queries), actions=int(actions), blocked=blocked))


#: The ambiguity sets by the name a problem file gives (``[ambiguity] type = ...``).
AMBIGUITY_SETS: dict[str, type] = {}


def register(cls: type) -> type:
    """Register an ambiguity-set specification under its ``name`` (usable as a decorator).

    The class must be a dataclass whose ``name`` field has a default; the problem
    file's ``[ambiguity]`` table then takes ``type = name`` and the class's fields.
    """
    fields = getattr(cls, "__dataclass_fields__", None)
    if fields is None or "name" not in fields:
        raise InputError(f"{cls.__name__}: an ambiguity set is a dataclass with a 'name' field")
    name = fields["name"].default
    if not isinstance(name, str) or not name:
        raise InputError(f"{cls.__name__}: its 'name' field needs a default (the set's name)")
    AMBIGUITY_SETS[name] = cls
    return cls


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

    Returns the radii and the :class:`~kdrc.ambiguity.calibration.RadiusCalibration` (or None).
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


def check_values(values: np.ndarray, gram: np.ndarray, R: int) -> np.ndarray:
    V = np.asarray(values, dtype=float)
    if V.ndim != 2 or V.shape[1] != R:
        raise ShapeError(f"values must have shape (m, {R}), got {V.shape}")
    if gram.shape[1] != V.shape[0]:  # gram: array or QueryGram
        raise ShapeError(f"gram has {gram.shape[1]} columns, values {V.shape[0]} rows")
    return V


def per_gram(owner, gram) -> dict:
    """Where a bound keeps what it derives from one query Gram from stage to stage.

    The gram's own cache when it has one (a :class:`QueryGram`), so it is freed with
    the gram, rather than growing with every new set of queries (e.g. one per call of
    ``DPResult.evaluate``); otherwise the bound's dict, keyed by the gram's id.
    """
    cache = getattr(gram, "cache", None)
    if isinstance(cache, dict):
        return cache.setdefault(("ambiguity", id(owner)), {})
    return owner._warm.setdefault(id(gram), {})


def row_block(gram, sl: slice):
    if isinstance(gram, QueryGram):
        states = None if gram.states is None else gram.states[sl]
        if gram.matrix is not None:
            return QueryGram(gram.matrix[sl], states=states)
        return QueryGram(None, gram.features[sl], gram.m, states=states)
    return QueryGram(np.asarray(gram)[sl])
