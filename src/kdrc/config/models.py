"""The declared problem-file schema: one frozen pydantic dataclass per TOML table.

Each class is both the shape of its table in the file (keys, types, defaults:
the JSON Schema of :func:`kdrc.config.json_schema` is generated from them) and
the checked value the rest of kdrc reads (``config.problem.horizon``).  Checks
that need two tables (dimensions against ``data.state``, a random-Fourier
approximation against the state kernel) are in :meth:`Config._cross_check`.
The ``build*`` methods make the library's objects (problems, kernels, the
embedding, the ambiguity set).  See :mod:`kdrc.config` for the file format.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BeforeValidator,
    Field,
    PlainSerializer,
    Strict,
    ValidationInfo,
    WithJsonSchema,
    model_serializer,
    model_validator,
)

from kdrc.ambiguity import AMBIGUITY_SETS
from kdrc.config.specs import (
    Bool,
    Float,
    NonNegative,
    Positive,
    Section,
    SpecTable,
    fail,
    got,
    list_of,
    section,
    spec_model,
    unknown_key,
)
from kdrc.core.errors import ConfigError, InputError, KdrcError
from kdrc.core.problems import (
    Box,
    CostProblem,
    QuadraticCost,
    ReachAvoidProblem,
    SafetyProblem,
    action_grid,
)
from kdrc.core.transitions import Transitions
from kdrc.core.validation import MAX_MAGNITUDE
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.embedding.rkhs import RKHSNorm
from kdrc.embedding.selection import default_state_kernel
from kdrc.kernels.base import KERNELS, AutoAction, StateActionKernel, kernel_from_dict
from kdrc.kernels.features import Nystrom, RandomFourier

__all__ = [
    "AmbiguityConfig",
    "ApproximationConfig",
    "BoxConfig",
    "DataConfig",
    "EmbeddingConfig",
    "GridConfig",
    "KernelConfig",
    "KernelTable",
    "NormConfig",
    "OutputConfig",
    "ProblemConfig",
    "default_grid",
    "default_grid_points",
]

#: Approximations of ``[embedding] approximation = { type = ... }``.
APPROXIMATIONS: dict[str, type] = {"nystrom": Nystrom, "random-fourier": RandomFourier}
#: State kernels random Fourier features can approximate (shift-invariant ones).
SHIFT_INVARIANT = ("gaussian", "laplacian", "matern32", "matern52")


def _lib_default(name: str) -> Any:
    return ConditionalMeanEmbedding.__dataclass_fields__[name].default


def _ctx(info: ValidationInfo) -> Mapping:
    return info.context or {}


# ----------------------------------------------------------------- value types

# counts and sizes go to numpy: an integer past int64 (TOML allows any) would raise a
# TypeError or OverflowError there, so it is refused here
_INT64_MAX = 2**63 - 1
PositiveInt = Annotated[int, Strict(), Field(ge=1, le=_INT64_MAX)]
NonNegativeInt = Annotated[int, Strict(), Field(ge=0, le=_INT64_MAX)]
Vector = Annotated[tuple[Float, ...], Field(min_length=1), list_of("numbers")]


def _column(v: Any) -> Any:
    if not isinstance(v, str) or not v:
        raise fail(f"expected a column name (string), {got(v)}")
    return v


def _distinct(v: tuple, what: str) -> tuple:
    if len(set(v)) != len(v):
        raise fail(f"{what} repeat: {[list(x) if isinstance(x, tuple) else x for x in v]}")
    return v


#: Column names: a list of strings (one string: a list of one), none repeated.
Names = Annotated[
    tuple[Annotated[str, BeforeValidator(_column)], ...],
    list_of("column names"),  # (before validators run last-declared first)
    BeforeValidator(lambda v: [v] if isinstance(v, str) else v),
    AfterValidator(lambda v: _distinct(v, "column names")),
    WithJsonSchema({"anyOf": [{"type": "string"}, {"type": "array", "items": {"type": "string"}}]}),
]


def _file(v: Any, info: ValidationInfo) -> Path:
    if isinstance(v, Path):
        return v
    if not isinstance(v, str) or not v:
        raise fail(f"expected a file name (string), {got(v)}")
    p = Path(os.path.expanduser(v))
    base = Path(_ctx(info).get("base_dir") or Path.cwd())
    return Path(os.path.abspath(p if p.is_absolute() else base / p))


def _relative(p: Path, info) -> str:
    path, rel = str(p), (info.context or {}).get("relative_to")
    if rel is not None:
        try:
            path = os.path.relpath(p, os.path.abspath(rel))
        except ValueError:  # another drive on Windows
            path = str(p)
    return Path(path).as_posix()


#: A file named in the problem file: relative to the file's folder; written relative to
#: the folder the written file will live in (serialisation context ``relative_to``).
FileName = Annotated[
    Path,
    BeforeValidator(_file),
    PlainSerializer(_relative),
    WithJsonSchema({"type": "string", "minLength": 1}),
]


_ACTION_GRID_KEYS = ("lower", "upper", "points")


def _action_grid(v: dict) -> list:
    """The actions of ``actions = { lower = [...], upper = [...], points = [...] }``."""
    for k in v:
        if k not in _ACTION_GRID_KEYS:
            raise unknown_key(k, _ACTION_GRID_KEYS, " (an action grid has lower, upper, points)")
    for k in _ACTION_GRID_KEYS:
        if k not in v:
            raise fail("missing (an action grid needs lower, upper and points)", key=k)
    try:
        grid = action_grid(v["lower"], v["upper"], v["points"])
    except InputError as exc:
        raise fail(str(exc).removeprefix("action grid: ")) from None
    return [list(a) for a in grid]


def _actions(v: Any) -> Any:
    if isinstance(v, dict):
        return _action_grid(v)
    if not isinstance(v, list | tuple) or not v:
        raise fail(
            "expected a non-empty list of actions like [[0.0], [1.0]] or a grid "
            f"{{ lower = [...], upper = [...], points = [...] }}, {got(v)}"
        )
    return [[a] if isinstance(a, int | float) and not isinstance(a, bool) else a for a in v]


#: Actions: a list of actions, each a list of numbers (a number: a 1-D action), or a
#: table ``{ lower, upper, points }`` that discretises a box (:func:`action_grid`; the
#: written form is the list it makes).
Actions = Annotated[
    tuple[tuple[Float, ...], ...],
    BeforeValidator(_actions),
    AfterValidator(lambda v: _distinct(v, "actions")),
    WithJsonSchema(
        {
            "anyOf": [
                {
                    "type": "array",
                    "minItems": 1,
                    "items": {
                        "anyOf": [
                            {"type": "number"},
                            {"type": "array", "items": {"type": "number"}},
                        ]
                    },
                },
                {
                    "type": "object",
                    "description": "a box of actions discretised as a tensor grid",
                    "properties": {
                        "lower": {"type": "array", "items": {"type": "number"}, "minItems": 1},
                        "upper": {"type": "array", "items": {"type": "number"}, "minItems": 1},
                        "points": {
                            "anyOf": [
                                {"type": "integer", "minimum": 1},
                                {
                                    "type": "array",
                                    "items": {"type": "integer", "minimum": 1},
                                    "minItems": 1,
                                },
                            ]
                        },
                    },
                    "required": ["lower", "upper", "points"],
                    "additionalProperties": False,
                },
            ]
        }
    ),
]
#: A square matrix as given: a list of rows, a list (its diagonal) or a number (× I);
#: made n×n by :meth:`Config._cross_check`.
Matrix = Float | tuple[tuple[Float, ...], ...] | tuple[Float, ...]
#: Grid points per dimension: a list of counts, or one count for every dimension.
Counts = PositiveInt | Annotated[tuple[PositiveInt, ...], Field(min_length=1), list_of("integers")]
#: Ambiguity radii: a list of ε >= 0, or "auto" (bootstrap calibration).
Radii = (
    Annotated[tuple[NonNegative, ...], Field(min_length=1), list_of("numbers >= 0")]
    | Literal["auto"]
)
#: Support points of mmd-support: a list of points (a number: a 1-D point).
Support = Annotated[
    tuple[tuple[Float, ...], ...],
    Field(min_length=1),
    BeforeValidator(
        lambda v: [x if isinstance(x, list) else [x] for x in v] if isinstance(v, list) else v
    ),
]


# --------------------------------------------------------------------- tables


@section
class DataConfig(Section):
    """``[data]``: where the transitions are and which columns hold what.

    ``path`` is absolute (resolved against the problem file's folder), or None
    for a result made through the Python API.  ``next_state`` defaults to each
    state name + ``"_next"``.
    """

    path: FileName | None = None
    state: Names
    action: Names
    next_state: Names = Field(default=(), json_schema_extra=lambda s: s.pop("default", None))

    @model_validator(mode="after")
    def _next_state(self) -> DataConfig:
        if not self.next_state:
            object.__setattr__(self, "next_state", tuple(f"{s}_next" for s in self.state))
        if len(self.next_state) != len(self.state):
            raise fail(
                f"names {len(self.next_state)} column(s), data.state names {len(self.state)}",
                key="next_state",
            )
        return self

    def load(self) -> Transitions:
        """Read the transitions (see :func:`kdrc.io.tables.read_transitions`)."""
        from kdrc.io.tables import read_transitions

        if self.path is None:
            raise ConfigError("the data section names no file (data.path)")
        return read_transitions(self.path, self.state, self.action, self.next_state)


@section
class KernelTable(SpecTable):
    """A kernel ``{ type = "gaussian", gamma = 100.0 }`` of :data:`kdrc.kernels.base.KERNELS`."""

    what: ClassVar[str] = "kernel"
    extra_keys: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "gaussian": {"length_scale": Float | Vector}
    }

    registry: ClassVar[Mapping[str, type]] = KERNELS

    @classmethod
    def check(cls, name: str, params: tuple[tuple[str, Any], ...]) -> None:
        if {"gamma", "length_scale"} <= {k for k, _ in params}:
            raise fail("give gamma or length_scale, not both")
        super().check(name, params)

    def build(self) -> Any:
        return kernel_from_dict(dict(self), "kernel")


@section
class KernelConfig(Section):
    """``[kernel]``: state and action kernels (None: the library's default; for the
    action the automatic kernel, ``{ type = "auto" }``), how they combine, and the output
    kernel on next states (None: the state kernel as given)."""

    state: KernelTable | None = None
    action: KernelTable | None = None
    combine: Literal["product", "sum"] = "product"
    output: KernelTable | None = None

    def build(self, transitions: Transitions | None = None) -> StateActionKernel:
        """The state-action kernel; a missing state kernel needs the transitions."""
        if self.state is not None:
            ks = self.state.build()
        elif transitions is not None:
            ks = default_state_kernel(transitions.next_states)
        else:
            raise ConfigError("the default state kernel depends on the data: give transitions")
        ka = self.action.build() if self.action is not None else AutoAction()
        if isinstance(ks, AutoAction):
            raise ConfigError(
                "kernel.state: 'auto' is an action kernel; give a state kernel (e.g. "
                '{ type = "gaussian" }) or leave kernel.state out for the default'
            )
        return StateActionKernel(ks, ka, self.combine)


@section
class ApproximationConfig(SpecTable):
    """``embedding.approximation``: a :mod:`kdrc.kernels.features` spec, every parameter
    explicit."""

    what: ClassVar[str] = "approximation"
    explicit: ClassVar[bool] = True
    overrides: ClassVar[Mapping[Any, Any]] = {
        "rank": PositiveInt,
        "subsample": PositiveInt,
        "features": PositiveInt,
        "seed": NonNegativeInt,
        "tol": Positive,
    }

    registry: ClassVar[Mapping[str, type]] = APPROXIMATIONS


#: ``[embedding] noise``: the transition model (the conditional mean embedding, or the
#: additive-noise model :class:`~kdrc.embedding.additive.AdditiveNoiseModel`).
NOISE_MODELS = ("kernel", "additive")
#: Keys of ``[embedding]`` that only the conditional mean embedding reads.
KERNEL_ONLY_KEYS = (
    "regularization",
    "convention",
    "bandwidth",
    "normalize",
    "selection_subsample",
    "approximation",
    "factorization",
)
#: Keys of ``[embedding]`` that only the additive-noise model reads.
ADDITIVE_ONLY_KEYS = ("cells", "max_spread_ratio")
#: Ambiguity sets the additive-noise model's grid DP takes.
ADDITIVE_AMBIGUITY = ("nominal", "calibrated")


@section
class EmbeddingConfig(Section):
    """``[embedding]``: the transition model and its parameters.

    ``noise = "kernel"`` (the default): the conditional mean embedding (defaults: the
    library's; ``bandwidth``: ``"fixed"`` when ``[kernel]`` gives a state kernel).
    ``noise = "additive"``: the additive-noise model ``x⁺ = f(x, a) + w``
    (``kdrc.AdditiveNoiseModel``, solved on a grid over the safe box by
    ``kdrc.solve_additive``; a cost problem's grid is the box of the data's states).
    It reads ``seed`` (its Nyström subsample), ``cells`` (grid cells per axis, one
    count or one per axis; default 3000 in 1-D, 150 in 2-D, 40 in 3-D, required for
    d >= 4) and ``max_spread_ratio`` (> 1, its residual check; default 2.0), and
    refuses the embedding's own keys (``regularization``, ``convention``,
    ``bandwidth``, ``normalize``, ``selection_subsample``, ``approximation``,
    ``factorization``), a ``[kernel]`` table, and ambiguity types other than
    ``nominal`` and ``calibrated``; ``cells`` and ``max_spread_ratio`` need it.
    """

    noise: Literal["kernel", "additive"] = "kernel"
    regularization: Literal["auto"] | Positive = "auto"
    convention: Literal["unscaled", "paper"] = _lib_default("convention")
    bandwidth: Literal["auto", "fixed"] = "auto" if _lib_default("bandwidth") == "auto" else "fixed"
    normalize: Bool = _lib_default("normalize")
    seed: NonNegativeInt = _lib_default("seed")
    selection_subsample: Annotated[int, Strict(), Field(ge=2)] = _lib_default("selection_subsample")
    approximation: ApproximationConfig | None = None
    factorization: Literal["auto", "dense"] = _lib_default("factorization")
    cells: Counts | None = None
    max_spread_ratio: Annotated[float, Strict(), Field(gt=1.0, allow_inf_nan=False)] | None = None

    @classmethod
    def prepare(cls, data: dict, context: Mapping) -> dict:
        noise = data.get("noise", "kernel")
        if noise == "additive":
            for k in KERNEL_ONLY_KEYS:
                if k in data:
                    raise fail(
                        "is a setting of the conditional mean embedding; noise = 'additive' "
                        "(embedding.noise) fits its own kernel-ridge mean and reads only seed, "
                        "cells and max_spread_ratio: drop this key or the noise key",
                        key=k,
                    )
        elif noise == "kernel":
            for k in ADDITIVE_ONLY_KEYS:
                if k in data:
                    raise fail(
                        "is a setting of the additive-noise model: it needs noise = 'additive' "
                        "(embedding.noise; default 'kernel', the conditional mean embedding)",
                        key=k,
                    )
        return data

    @model_serializer(mode="wrap")
    def _written(self, handler) -> dict:
        """The table as written: only the keys the chosen model reads."""
        out = handler(self)
        drop = KERNEL_ONLY_KEYS if self.noise == "additive" else ADDITIVE_ONLY_KEYS
        return {k: v for k, v in out.items() if k not in drop}

    @property
    def additive(self) -> bool:
        """Whether the transition model is the additive-noise model."""
        return self.noise == "additive"

    def build_additive(self):
        """An unfitted :class:`~kdrc.embedding.additive.AdditiveNoiseModel` (``seed`` and,
        if given, ``max_spread_ratio``; its other parameters the model's defaults)."""
        from kdrc.embedding.additive import AdditiveNoiseModel

        extra = {} if self.max_spread_ratio is None else {"max_spread_ratio": self.max_spread_ratio}
        return AdditiveNoiseModel(seed=self.seed, **extra)

    @model_validator(mode="after")
    def _exact_only(self) -> EmbeddingConfig:
        if self.approximation is not None and self.factorization == "dense":
            raise fail(
                "'dense' is the exact path's factorisation; it cannot be combined with "
                "embedding.approximation (drop one of them)",
                key="factorization",
            )
        return self

    def build_approximation(self) -> Nystrom | RandomFourier | None:
        """The :mod:`kdrc.kernels.features` spec of ``approximation`` (None: the exact path)."""
        return None if self.approximation is None else self.approximation.build()


@section
class BoxConfig(Section):
    """A box ``{ lower = [...], upper = [...] }``."""

    lower: Vector
    upper: Vector

    @model_validator(mode="after")
    def _nonempty(self) -> BoxConfig:
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=False)):
            if lo > hi:
                raise fail(f"empty set: lower[{i}] = {lo} > upper[{i}] = {hi}")
        return self

    def build(self) -> Box:
        return Box(self.lower, self.upper)


@section
class ProblemConfig(Section):
    """``[problem]``: a safety, reach-avoid or quadratic-cost problem.

    Cost: stage cost ``(x - x_ref)ᵀ Q (x - x_ref) + aᵀ R a`` and terminal cost
    ``(x - terminal_x_ref)ᵀ terminal_Q (x - terminal_x_ref)``.
    """

    type: Literal["safety", "reach-avoid", "cost"]
    horizon: PositiveInt
    actions: Actions
    safe_set: BoxConfig | None = None
    target: BoxConfig | None = None
    x_ref: Vector | None = None
    Q: Matrix | None = None
    R: Matrix | None = None
    terminal_Q: Matrix | None = None
    terminal_x_ref: Vector | None = None

    #: Keys of each type (the required ones, then the optional ones).
    KEYS: ClassVar[dict[str, tuple[tuple[str, ...], tuple[str, ...]]]] = {
        "safety": (("type", "horizon", "actions", "safe_set"), ()),
        "reach-avoid": (("type", "horizon", "actions", "safe_set", "target"), ()),
        "cost": (
            ("type", "horizon", "actions", "x_ref", "Q"),
            ("R", "terminal_Q", "terminal_x_ref"),
        ),
    }

    @classmethod
    def allowed_keys(cls, data: Mapping) -> tuple[str, ...]:
        t = data.get("type")
        keys = cls.KEYS.get(t) if isinstance(t, str) else None
        return (*keys[0], *keys[1]) if keys else super().allowed_keys(data)

    @classmethod
    def prepare(cls, data: dict, context: Mapping) -> dict:
        t = data.get("type")
        if t is None:
            raise fail(f"missing; allowed: {', '.join(cls.KEYS)}", key="type")
        required = cls.KEYS[t][0] if isinstance(t, str) and t in cls.KEYS else ()
        for k in required:  # (a wrong type is reported by the field)
            if k not in data:
                raise fail(f"missing (required for type = {t!r})", key=k)
        return data

    def build(self):
        """The :mod:`kdrc.core.problems` object."""
        acts = [list(a) for a in self.actions]
        if self.type == "safety":
            return SafetyProblem(self.horizon, acts, safe_set=self.safe_set.build())
        if self.type == "reach-avoid":
            return ReachAvoidProblem(
                self.horizon, acts, safe_set=self.safe_set.build(), target=self.target.build()
            )
        stage = QuadraticCost(self.x_ref, self.Q, self.R)
        term = None
        if self.terminal_Q is not None:
            term = QuadraticCost(self.terminal_x_ref or self.x_ref, self.terminal_Q)
        return CostProblem(self.horizon, acts, stage_cost=stage, terminal_cost=term)


@section
class NormConfig(Section):
    """``ambiguity.norm``: how the RKHS norm ‖f‖_H is estimated (an
    :class:`~kdrc.embedding.rkhs.RKHSNorm`)."""

    kernel: KernelTable | None = None
    regularization: Positive | None = None

    def build(self) -> RKHSNorm:
        kernel = None if self.kernel is None else self.kernel.build()
        return RKHSNorm(kernel=kernel, regularization=self.regularization)

    def to_dict(self) -> dict:
        out: dict = {}
        if self.kernel is not None:
            out["kernel"] = self.kernel.to_dict()
        if self.regularization is not None:
            out["regularization"] = self.regularization
        return out


@section
class AmbiguityConfig(SpecTable):
    """``[ambiguity]``: a set of :data:`kdrc.ambiguity.AMBIGUITY_SETS` (read at each
    validation, so a newly registered set is accepted) and its parameters."""

    type: str = "nominal"

    what: ClassVar[str] = "ambiguity set"
    default_type: ClassVar[str | None] = "nominal"
    overrides: ClassVar[Mapping[Any, Any]] = {
        "radii": Radii,
        "support": Support | None,
        RKHSNorm: NormConfig,
    }

    registry: ClassVar[Mapping[str, type]] = AMBIGUITY_SETS

    @classmethod
    def drop_keys(cls, name: str, data: dict) -> dict:
        """``radii`` of a set whose radii are fixed (nominal: [0.0]) is accepted when it
        equals them, so a file keeps its radii when its type is switched."""
        spec = cls.registry[name]
        if "radii" not in data or "radii" in {f.name for f in dataclasses.fields(spec)}:
            return data
        refused = getattr(spec, "radii_refused", None)
        if isinstance(refused, str):  # a set that chooses its own slack (calibrated)
            raise fail(refused, key="radii")
        try:
            fixed = [float(r) for r in spec().radii]
        except (TypeError, AttributeError, KdrcError):  # no default instance or no radii
            fixed = None
        if fixed is not None and data["radii"] == fixed:
            return {k: v for k, v in data.items() if k != "radii"}
        note = f" (type = {name!r} has the fixed radii {fixed}, got {data['radii']!r})"
        allowed = tuple(spec_model(cls, name).model_fields)
        raise unknown_key("radii", allowed, note if fixed is not None else "")

    @classmethod
    def allowed_keys(cls, data: Mapping) -> tuple[str, ...]:
        keys = super().allowed_keys(data)
        return keys if "radii" in keys or "type" not in keys else (*keys, "radii")


@section
class GridConfig(Section):
    """``output.grid``: a tensor grid, ``points[d]`` values evenly spaced on
    ``[lower[d], upper[d]]`` (the last dimension varies fastest)."""

    lower: Vector
    upper: Vector
    points: Counts

    @model_validator(mode="after")
    def _nonempty(self) -> GridConfig:
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=False)):
            if lo > hi:
                raise fail(f"lower[{i}] = {lo} > upper[{i}] = {hi}")
            for name, v in (("lower", lo), ("upper", hi)):
                if abs(v) > MAX_MAGNITUDE:  # as for the data: squared distances would overflow
                    raise fail(
                        f"{name}[{i}] = {v:.6g} is too large in magnitude: |value| <= "
                        f"{MAX_MAGNITUDE:.0e} is accepted; rescale the states"
                    )
        return self

    def array(self) -> np.ndarray:
        axes = [
            np.linspace(lo, hi, k)
            for lo, hi, k in zip(self.lower, self.upper, self.points, strict=True)
        ]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.column_stack([m.ravel() for m in mesh])


@section
class OutputConfig(Section):
    """``[output]``: a tensor grid, or scattered points read from a file (``points``, whose
    columns are the state column names); not both."""

    grid: GridConfig | None = None
    points: FileName | None = None

    @model_validator(mode="after")
    def _one(self) -> OutputConfig:
        if self.grid is not None and self.points is not None:
            raise fail("give grid (a tensor grid) or points (a file of states), not both")
        return self

    @property
    def file(self) -> Path | None:
        """The points file (absolute), or None."""
        return self.points

    def array(self, names: tuple[str, ...] | None = None, source: str = "config") -> np.ndarray:
        """The output points (G, n): the grid, or the rows of the points file (columns
        ``names``); (0, 0) when neither is set.

        Raises
        ------
        DataError
            The points file is missing, lacks a named column, or holds a bad cell
            (the message names the file, line and column).
        """
        if self.points is not None:
            from kdrc.config.points import read_points

            if names is None:
                raise ConfigError(f"{source}: output.points: the state column names are needed")
            return read_points(self.points, names, where=f"output.points in {source}")
        if self.grid is None:
            return np.empty((0, 0))
        return self.grid.array()


def default_grid_points(n: int) -> int:
    """Points per dimension of the default output grid: 35 in 1-D, about 1000 in all."""
    return 35 if n == 1 else max(2, int(1000 ** (1.0 / n)))


def default_grid(lower, upper) -> OutputConfig:
    """The default output grid over the box ``[lower, upper]`` (see :func:`default_grid_points`)."""
    lo, hi = (tuple(float(x) for x in np.atleast_1d(b)) for b in (lower, upper))
    return OutputConfig(
        grid=GridConfig(lower=lo, upper=hi, points=(default_grid_points(len(lo)),) * len(lo))
    )
