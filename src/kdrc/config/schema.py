"""Problem files: a TOML description of a control problem, read into a frozen config.

A problem file names the data, the kernel, the embedding, the problem, the
ambiguity set and the output grid.  :func:`load_config` reads and checks it
into a :class:`Config` (frozen dataclasses holding plain values); the config
builds the core objects (:meth:`Config.build_problem`,
:meth:`Config.build_embedding`, ...), and :func:`solve_config` runs the whole
pipeline.  :func:`resolve_config` gives the config of a solved result with
every default filled in (e.g. the λ that ``"auto"`` chose), which
:func:`config_to_toml` writes back with ``tomli_w``.

Every error is a :class:`~kdrc.core.errors.ConfigError` whose message names the
file and the key, and says what is allowed.

Sections and keys (paths are relative to the TOML file)::

    [data]                             # required
    path = "tcl.csv"                   # CSV with a header row, or .npz (arrays by name)
    state = ["temp"]                   # column names of the state (n of them)
    action = ["on"]                    # column names of the action (p of them)
    next_state = ["temp_next"]         # default: each state name + "_next"

    [kernel]                           # optional; default: the library's kernel
    state = { type = "gaussian", gamma = 100.0 }   # also length_scale = ...
    action = { type = "delta" }        # gaussian, laplacian, matern32, matern52,
    combine = "product"                # cubic-spline, delta; combine: product | sum

    [embedding]
    regularization = "auto"            # or a number λ > 0
    convention = "unscaled"            # (K + λI); "paper" is (K + mλI)
    bandwidth = "auto"                 # "auto": choose the state kernel's bandwidth inside
                                       # k_Y by leave-one-out; "fixed": keep it.  Default:
                                       # "fixed" when [kernel] gives a state kernel,
                                       # else the library's default.
    normalize = true                   # weights sum to one (default: the library's)
    seed = 0                           # seed of the selection subsample
    selection_subsample = 1000
    approximation = { type = "nystrom", rank = 500 }
                                       # low-rank path (kdrc.kernels.features): O(m r) memory, no
                                       # m × m array; also landmarks = "pivoted-cholesky" |
                                       # "kmeans" | "uniform", subsample, tol, seed; or
                                       # { type = "random-fourier", features = 500, seed = 0 }
                                       # (shift-invariant state kernels).  Default: exact.
    factorization = "auto"             # exact path: "auto" (rank-revealing pivoted Cholesky,
                                       # dense when the rank is large) or "dense" (O(m³))

    [problem]                          # required
    type = "safety"                    # "safety", "reach-avoid" or "cost"
    horizon = 18                       # transitions: x_0..x_18
    actions = [[0.0], [1.0]]           # the finite action set (each of length p)
    safe_set = { lower = [19.0], upper = [22.0] }   # safety and reach-avoid
    target = { lower = [20.0], upper = [21.0] }     # reach-avoid only
    # cost only: stage cost (x - x_ref)ᵀ Q (x - x_ref) + aᵀ R a and terminal cost
    # (x - terminal_x_ref)ᵀ terminal_Q (x - terminal_x_ref):
    x_ref = [20.5]                     # required for cost
    Q = [[1.0]]                        # n×n matrix, a list (diagonal) or a number (× I)
    R = [[0.0]]                        # p×p; optional (no action cost)
    terminal_Q = [[1.0]]               # optional (no terminal cost)
    terminal_x_ref = [20.5]            # optional, default x_ref

    [ambiguity]                        # optional; default type = "nominal"
    type = "mmd-ball"                  # one of kdrc.ambiguity.sets.AMBIGUITY_SETS
    radii = [0.0, 0.01, 0.05]          # ε >= 0 (mmd-ball)
    norm = { kernel = { type = "gaussian", gamma = 50.0 }, regularization = 1.0 }
                                       # mmd-ball, optional: how ‖v‖_H is estimated

    [output]                           # optional; grid or points, not both
    grid = { lower = [18.0], upper = [23.0], points = [35] }
                                       # a tensor grid in any dimension (points: one count
                                       # per dimension, or one for all; the last dimension
                                       # varies fastest).  Default: the safe set widened by
                                       # a third of its width on each side (the data's
                                       # range for cost), 35 points in 1-D, ⌊1000^(1/n)⌋
                                       # per dimension in n-D
    points = "points.csv"              # scattered output points: a CSV with a header row
                                       # holding the data.state column names (other
                                       # columns are ignored), or .npz with arrays of
                                       # those names
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from kdrc.ambiguity.sets import AMBIGUITY_SETS
from kdrc.core.errors import ConfigError, DataError, KdrcError, ResultError
from kdrc.core.problems import Box, CostProblem, QuadraticCost, ReachAvoidProblem, SafetyProblem
from kdrc.core.transitions import Transitions
from kdrc.embedding.cme import ConditionalMeanEmbedding, default_state_kernel
from kdrc.embedding.rkhs import RKHSNorm
from kdrc.kernels.base import KERNELS, StateActionKernel, kernel_from_dict, kernel_to_dict
from kdrc.kernels.features import Nystrom, RandomFourier

__all__ = [
    "AmbiguityConfig",
    "Config",
    "DataConfig",
    "EmbeddingConfig",
    "KernelConfig",
    "OutputConfig",
    "ProblemConfig",
    "config_from_result",
    "config_to_dict",
    "config_to_toml",
    "load_config",
    "parse_config",
    "resolve_config",
]

PROBLEM_TYPES = ("safety", "reach-avoid", "cost")
CONVENTIONS = ("unscaled", "paper")
BANDWIDTHS = ("auto", "fixed")
COMBINES = ("product", "sum")
SECTIONS = ("data", "kernel", "embedding", "problem", "ambiguity", "output")
FACTORIZATIONS = ("auto", "dense")
#: Approximations of ``[embedding] approximation = { type = ... }``.
APPROXIMATIONS: dict[str, type] = {"nystrom": Nystrom, "random-fourier": RandomFourier}
#: State kernels random Fourier features can approximate (shift-invariant ones).
SHIFT_INVARIANT = ("gaussian", "laplacian", "matern32", "matern52")

Items = tuple[tuple[str, Any], ...]


def _lib_default(name: str) -> Any:
    return ConditionalMeanEmbedding.__dataclass_fields__[name].default


# --------------------------------------------------------------------- checking


@dataclass(frozen=True)
class _Ctx:
    """Where a value comes from, for error messages."""

    source: str

    def error(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.source}: {key}: {msg}")


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int):
        return "an integer"
    if isinstance(v, float):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def _got(v: Any) -> str:
    return f"got {_kind(v)} ({v!r})" if not isinstance(v, dict | list) else f"got {_kind(v)}"


def _keys(ctx: _Ctx, d: Mapping, allowed, where: str) -> None:
    for k in d:
        if k not in allowed:
            raise ConfigError(
                f"{ctx.source}: unknown key {(where + '.' if where else '') + str(k)!r}; "
                f"allowed{' in [' + where + ']' if where else ''}: {', '.join(sorted(allowed))}"
            )


def _table(ctx: _Ctx, v: Any, key: str) -> dict:
    if not isinstance(v, dict):
        raise ctx.error(key, f"expected a table, {_got(v)}")
    return v


def _number(ctx: _Ctx, v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ctx.error(key, f"expected a number, {_got(v)}")
    f = float(v)
    if not math.isfinite(f):
        raise ctx.error(key, f"expected a finite number, got {v!r}")
    return f


def _integer(ctx: _Ctx, v: Any, key: str, minimum: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ctx.error(key, f"expected an integer, {_got(v)}")
    if minimum is not None and v < minimum:
        raise ctx.error(key, f"expected an integer >= {minimum}, got {v}")
    return int(v)


def _boolean(ctx: _Ctx, v: Any, key: str) -> bool:
    if not isinstance(v, bool):
        raise ctx.error(key, f"expected true or false, {_got(v)}")
    return v


def _choice(ctx: _Ctx, v: Any, key: str, choices) -> str:
    if not isinstance(v, str) or v not in choices:
        raise ctx.error(key, f"expected one of {', '.join(map(repr, choices))}, {_got(v)}")
    return v


def _numbers(ctx: _Ctx, v: Any, key: str, length: int | None = None) -> tuple[float, ...]:
    if not isinstance(v, list):
        raise ctx.error(key, f"expected a list of numbers, {_got(v)}")
    out = tuple(_number(ctx, x, f"{key}[{i}]") for i, x in enumerate(v))
    if not out:
        raise ctx.error(key, "expected a non-empty list of numbers, got []")
    if length is not None and len(out) != length:
        raise ctx.error(key, f"expected {length} number(s), got {len(out)}")
    return out


def _names(ctx: _Ctx, v: Any, key: str) -> tuple[str, ...]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not v:
        raise ctx.error(key, f"expected a list of column names, {_got(v)}")
    for i, x in enumerate(v):
        if not isinstance(x, str) or not x:
            raise ctx.error(f"{key}[{i}]", f"expected a column name (string), {_got(x)}")
    if len(set(v)) != len(v):
        raise ctx.error(key, f"column names repeat: {v}")
    return tuple(v)


def _matrix(ctx: _Ctx, v: Any, key: str, n: int) -> tuple[tuple[float, ...], ...]:
    """An n×n matrix: a list of n lists, a list of n numbers (diagonal) or a number (× I)."""
    if isinstance(v, int | float) and not isinstance(v, bool):
        M = _number(ctx, v, key) * np.eye(n)
    elif isinstance(v, list) and v and all(not isinstance(x, list) for x in v):
        M = np.diag(_numbers(ctx, v, key, n))
    elif isinstance(v, list) and v:
        if len(v) != n:
            raise ctx.error(key, f"expected an {n}×{n} matrix, got {len(v)} row(s)")
        M = np.array([_numbers(ctx, r, f"{key}[{i}]", n) for i, r in enumerate(v)])
    else:
        raise ctx.error(key, f"expected an {n}×{n} matrix, a list or a number, {_got(v)}")
    return tuple(map(tuple, M.tolist()))


def _toml_value(ctx: _Ctx, v: Any, key: str) -> Any:
    """A TOML value as plain Python with lists turned into tuples."""
    if isinstance(v, list):
        return tuple(_toml_value(ctx, x, f"{key}[{i}]") for i, x in enumerate(v))
    if isinstance(v, dict):
        raise ctx.error(key, "expected a number, a string or a list, got a table")
    return v


def _kernel_items(ctx: _Ctx, v: Any, key: str, dim: int | None = None) -> Items:
    d = _table(ctx, v, key)
    if "type" not in d:
        raise ctx.error(key, f"missing 'type'; allowed types: {', '.join(sorted(KERNELS))}")
    _choice(ctx, d["type"], f"{key}.type", tuple(sorted(KERNELS)))
    cls = KERNELS[d["type"]]
    allowed = {"type", *(f.name for f in dataclasses.fields(cls) if f.init)}
    if d["type"] == "gaussian":
        allowed.add("length_scale")
    _keys(ctx, d, allowed, key)
    items = []
    for k, x in d.items():
        if k == "type":
            continue
        if isinstance(x, list):
            vals = _numbers(ctx, x, f"{key}.{k}")
            if dim is not None and len(vals) != dim:
                raise ctx.error(
                    f"{key}.{k}",
                    f"has {len(vals)} entries; give one number or {dim} (one per dimension)",
                )
            items.append((k, vals))
        else:
            items.append((k, _number(ctx, x, f"{key}.{k}")))
    out: Items = (("type", d["type"]), *items)
    try:
        kernel_from_dict(dict(out), where=key)
    except KdrcError as exc:
        raise ConfigError(f"{ctx.source}: {exc}") from None
    return out


def _items_to_dict(items: Items) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in items}


# ----------------------------------------------------------------- points files


def read_points(
    path: str | os.PathLike, names: tuple[str, ...] | list[str], where: str = "output.points"
) -> np.ndarray:
    """Read scattered states from a CSV file (header row) or an ``.npz`` file.

    Parameters
    ----------
    path : path-like
        ``*.npz``: one 1-D array (or (G, 1) array) per name; anything else: a
        CSV with a header row holding ``names`` (other columns are ignored).
    names : sequence of str
        The state column names, in order.
    where : str
        Appended to error messages (the key that named the file).

    Returns
    -------
    (G, n) array

    Raises
    ------
    DataError
        The file does not exist, lacks a named column, has a ragged row or a
        cell that is not a finite number; the message names the file, the line
        and the column, as the data reader's do.
    """
    from kdrc.io.tables import _read_csv, _read_npz

    path = Path(path)
    names = tuple(names)
    if not path.exists():
        raise DataError(f"{path}: points file does not exist ({where})")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a points file ({where})")
    try:
        cols = _read_npz(path, names) if path.suffix.lower() == ".npz" else _read_csv(path, names)
    except DataError as exc:
        raise DataError(f"{exc} ({where})") from None
    for n in names:
        if cols[n].shape[1] != 1:
            raise DataError(
                f"{path}: array {n!r} has {cols[n].shape[1]} columns, expected one ({where})"
            )
    return np.column_stack([cols[n] for n in names])


# ---------------------------------------------------------------------- configs


@dataclass(frozen=True)
class DataConfig:
    """Where the transitions are and which columns hold what.

    ``path`` is absolute (resolved against the problem file's folder), or
    None for a result made through the Python API.
    """

    path: Path | None
    state: tuple[str, ...]
    action: tuple[str, ...]
    next_state: tuple[str, ...]

    def load(self) -> Transitions:
        """Read the transitions (see :func:`kdrc.io.tables.read_transitions`)."""
        from kdrc.io.tables import read_transitions

        if self.path is None:
            raise ConfigError("the data section names no file (data.path)")
        return read_transitions(self.path, self.state, self.action, self.next_state)


@dataclass(frozen=True)
class KernelConfig:
    """State and action kernels (``(("type", name), (param, value), ...)``; None: default)."""

    state: Items | None
    action: Items | None
    combine: str

    def build(self, transitions: Transitions | None = None) -> StateActionKernel:
        """The state-action kernel; a missing state kernel needs the transitions."""
        defaults = StateActionKernel.__dataclass_fields__
        if self.state is not None:
            ks = kernel_from_dict(dict(self.state), "kernel.state")
        elif transitions is not None:
            ks = default_state_kernel(transitions.next_states)
        else:
            raise ConfigError("the default state kernel depends on the data: give transitions")
        ka = (
            kernel_from_dict(dict(self.action), "kernel.action")
            if self.action is not None
            else defaults["action"].default
        )
        return StateActionKernel(ks, ka, self.combine)


@dataclass(frozen=True)
class EmbeddingConfig:
    """Parameters of the conditional mean embedding (defaults: the library's)."""

    regularization: float | str = "auto"
    convention: str = _lib_default("convention")
    bandwidth: str = "auto" if _lib_default("bandwidth") == "auto" else "fixed"
    normalize: bool = _lib_default("normalize")
    seed: int = _lib_default("seed")
    selection_subsample: int = _lib_default("selection_subsample")
    approximation: Items | None = None
    factorization: str = _lib_default("factorization")

    def build_approximation(self) -> Nystrom | RandomFourier | None:
        """The :mod:`kdrc.kernels.features` spec of ``approximation`` (None: the exact path)."""
        if self.approximation is None:
            return None
        d = dict(self.approximation)
        cls = APPROXIMATIONS[d.pop("type")]
        return cls(**d)

    def to_dict(self) -> dict:
        """The ``[embedding]`` table (every key explicit; no approximation: the exact path)."""
        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "approximation"
        }
        if self.approximation is not None:
            out["approximation"] = dict(self.approximation)
        return out


@dataclass(frozen=True)
class ProblemConfig:
    """A safety, reach-avoid or quadratic-cost problem (see the module docstring)."""

    type: str
    horizon: int
    actions: tuple[tuple[float, ...], ...]
    safe_set: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    target: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    x_ref: tuple[float, ...] | None = None
    Q: tuple[tuple[float, ...], ...] | None = None
    R: tuple[tuple[float, ...], ...] | None = None
    terminal_Q: tuple[tuple[float, ...], ...] | None = None
    terminal_x_ref: tuple[float, ...] | None = None

    def build(self):
        """The :mod:`kdrc.core.problems` object."""
        acts = [list(a) for a in self.actions]
        if self.type == "safety":
            return SafetyProblem(self.horizon, acts, safe_set=Box(*self.safe_set))
        if self.type == "reach-avoid":
            return ReachAvoidProblem(
                self.horizon, acts, safe_set=Box(*self.safe_set), target=Box(*self.target)
            )
        stage = QuadraticCost(self.x_ref, self.Q, self.R)
        term = None
        if self.terminal_Q is not None:
            term = QuadraticCost(self.terminal_x_ref or self.x_ref, self.terminal_Q)
        return CostProblem(self.horizon, acts, stage_cost=stage, terminal_cost=term)


@dataclass(frozen=True)
class AmbiguityConfig:
    """An ambiguity set: a type of :data:`kdrc.ambiguity.sets.AMBIGUITY_SETS` and its parameters."""

    type: str = "nominal"
    params: Items = ()

    def build(self):
        """The ambiguity-set object."""
        cls = AMBIGUITY_SETS[self.type]
        kwargs = {}
        for k, v in self.params:
            conv = _AMBIGUITY_FROM_TOML.get((self.type, k))
            kwargs[k] = conv(v) if conv is not None else v
        return cls(**kwargs)


@dataclass(frozen=True)
class OutputConfig:
    """The output points: a tensor grid (``points[d]`` values evenly spaced on
    ``[lower[d], upper[d]]``) or scattered points read from ``file``.

    ``file`` is absolute (resolved against the problem file's folder); its
    columns are the state column names (``data.state``).
    """

    lower: tuple[float, ...] | None = None
    upper: tuple[float, ...] | None = None
    points: tuple[int, ...] | None = None
    file: Path | None = None

    def grid(self, names: tuple[str, ...] | None = None, source: str = "config") -> np.ndarray:
        """The output points (G, n): the grid (the last dimension varies fastest), or the
        rows of ``file`` (columns ``names``); (0, 0) when neither is set.

        Raises
        ------
        DataError
            The points file is missing, lacks a named column, or holds a bad cell
            (the message names the file, line and column).
        """
        if self.file is not None:
            if names is None:
                raise ConfigError(f"{source}: output.points: the state column names are needed")
            return read_points(self.file, names, where=f"output.points in {source}")
        if self.lower is None:
            return np.empty((0, 0))
        axes = [
            np.linspace(lo, hi, k)
            for lo, hi, k in zip(self.lower, self.upper, self.points, strict=True)
        ]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.column_stack([m.ravel() for m in mesh])


@dataclass(frozen=True)
class Config:
    """A whole problem file, checked.  Build the core objects with the methods."""

    data: DataConfig
    kernel: KernelConfig | None
    embedding: EmbeddingConfig
    problem: ProblemConfig
    ambiguity: AmbiguityConfig = field(default_factory=AmbiguityConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    source: Path | None = None

    @property
    def state_dim(self) -> int:
        return len(self.data.state)

    @property
    def action_dim(self) -> int:
        return len(self.data.action)

    def _wrap(self, fn: Callable[[], Any], key: str) -> Any:
        try:
            return fn()
        except ConfigError:
            raise
        except KdrcError as exc:
            raise ConfigError(f"{self.source or 'config'}: {key}: {exc}") from None

    def load_data(self) -> Transitions:
        """Read the transitions and check them against the problem's dimensions."""
        tr = self.data.load()
        self.check_data(tr)
        return tr

    def check_data(self, tr: Transitions) -> None:
        """Raise :class:`ConfigError` if the data's dimensions differ from the problem's."""
        where = self.data.path or "data"
        n, p = self.state_dim, self.action_dim
        if tr.state_dim != n:
            raise ConfigError(
                f"{where}: the data's states have dimension {tr.state_dim}, the problem file "
                f"({self.source or 'config'}) has dimension {n} (safe set, grid, data.state)"
            )
        if tr.action_dim != p:
            raise ConfigError(
                f"{where}: the data's actions have dimension {tr.action_dim}, the problem file "
                f"({self.source or 'config'}) has actions of length {p}"
            )

    def build_kernel(self, transitions: Transitions | None = None) -> StateActionKernel | None:
        """The state-action kernel, or None for the embedding's default."""
        if self.kernel is None:
            return None
        return self._wrap(lambda: self.kernel.build(transitions), "kernel")

    def build_embedding(self, transitions: Transitions | None = None) -> ConditionalMeanEmbedding:
        """An unfitted :class:`~kdrc.embedding.cme.ConditionalMeanEmbedding`."""
        e = self.embedding
        return ConditionalMeanEmbedding(
            kernel=self.build_kernel(transitions),
            regularization=e.regularization,
            convention=e.convention,
            bandwidth="auto" if e.bandwidth == "auto" else None,
            normalize=e.normalize,
            selection_subsample=e.selection_subsample,
            seed=e.seed,
            approximation=self._wrap(e.build_approximation, "embedding.approximation"),
            factorization=e.factorization,
        )

    def build_problem(self):
        """The problem object."""
        return self._wrap(self.problem.build, "problem")

    def build_ambiguity(self):
        """The ambiguity-set object."""
        return self._wrap(self.ambiguity.build, "ambiguity")

    def grid(self) -> np.ndarray:
        """The output points (G, n): the grid, or the rows of the points file."""
        return self.output.grid(self.data.state, str(self.source or "config"))


# -------------------------------------------------------------------- ambiguity


def _norm_from_toml(v: Mapping) -> RKHSNorm:
    kernel = kernel_from_dict(dict(v["kernel"]), "ambiguity.norm.kernel") if "kernel" in v else None
    return RKHSNorm(kernel=kernel, regularization=v.get("regularization"))


def _norm_to_toml(norm: RKHSNorm | None) -> dict | None:
    if norm is None:
        return None
    if norm.points is not None:
        raise ResultError("an RKHS norm with custom points cannot be written to a problem file")
    out: dict = {}
    if norm.kernel is not None:
        out["kernel"] = kernel_to_dict(norm.kernel)
    if norm.regularization is not None:
        out["regularization"] = float(norm.regularization)
    return out or None


def _norm_items(ctx: _Ctx, v: Any, key: str) -> Items:
    d = _table(ctx, v, key)
    _keys(ctx, d, ("kernel", "regularization"), key)
    items: list = []
    if "kernel" in d:
        items.append(("kernel", _kernel_items(ctx, d["kernel"], f"{key}.kernel")))
    if "regularization" in d:
        lam = _number(ctx, d["regularization"], f"{key}.regularization")
        if lam <= 0:
            raise ctx.error(f"{key}.regularization", f"expected a number > 0, got {lam}")
        items.append(("regularization", lam))
    return tuple(items)


#: Converters of ambiguity parameters that are tables in TOML: (type, key) -> from TOML value.
_AMBIGUITY_FROM_TOML: dict[tuple[str, str], Callable[[Any], Any]] = {
    ("mmd-ball", "norm"): lambda items: _norm_from_toml(
        {k: (dict(v) if k == "kernel" else v) for k, v in items}
    ),
}
#: Readers of ambiguity parameters that are tables: (type, key) -> TOML table to items.
_AMBIGUITY_TABLES: dict[tuple[str, str], Callable[[_Ctx, Any, str], Any]] = {
    ("mmd-ball", "norm"): _norm_items,
}


def _ambiguity_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.init)


def _parse_ambiguity(ctx: _Ctx, d: Mapping) -> AmbiguityConfig:
    t = d.get("type", "nominal")
    _choice(ctx, t, "ambiguity.type", tuple(AMBIGUITY_SETS))
    cls = AMBIGUITY_SETS[t]
    allowed = _ambiguity_fields(cls)
    _keys(ctx, d, ("type", *allowed), "ambiguity")
    params = []
    for k in allowed:
        if k not in d:
            continue
        reader = _AMBIGUITY_TABLES.get((t, k))
        if reader is not None:
            params.append((k, reader(ctx, d[k], f"ambiguity.{k}")))
        elif k == "radii" and d[k] == "auto":
            params.append((k, "auto"))
        elif k == "radii":
            radii = _numbers(ctx, d[k], "ambiguity.radii")
            for i, r in enumerate(radii):
                if r < 0:
                    raise ctx.error(f"ambiguity.radii[{i}]", f"a radius must be >= 0, got {r}")
            params.append((k, radii))
        else:
            params.append((k, _toml_value(ctx, d[k], f"ambiguity.{k}")))
    cfg = AmbiguityConfig(t, tuple(params))
    try:
        cfg.build()
    except (KdrcError, TypeError, ValueError) as exc:
        raise ConfigError(f"{ctx.source}: ambiguity: {exc}") from None
    return cfg


def _ambiguity_to_items(amb) -> AmbiguityConfig:
    name = getattr(amb, "name", None)
    if name not in AMBIGUITY_SETS or not isinstance(amb, AMBIGUITY_SETS[name]):
        raise ResultError(
            f"ambiguity set {type(amb).__name__} is not one of {list(AMBIGUITY_SETS)}"
        )
    params = []
    for k in _ambiguity_fields(type(amb)):
        v = getattr(amb, k)
        if isinstance(v, RKHSNorm):
            d = _norm_to_toml(v)
            if d is None:
                continue
            items = []
            if "kernel" in d:
                items.append(("kernel", _items_tuple(d["kernel"])))
            if "regularization" in d:
                items.append(("regularization", d["regularization"]))
            params.append((k, tuple(items)))
        elif v is None:
            continue
        elif isinstance(v, tuple | list):
            params.append((k, tuple(float(x) if isinstance(x, float | int) else x for x in v)))
        elif isinstance(v, bool | int | float | str):
            params.append((k, v))
        else:
            raise ResultError(f"ambiguity parameter {k!r} ({type(v).__name__}) cannot be written")
    return AmbiguityConfig(name, tuple(params))


# ---------------------------------------------------------------- approximation

#: Checks of the approximation parameters: (type, key) -> (kind, minimum or choices).
_APPROX_CHECKS: dict[tuple[str, str], tuple[str, Any]] = {
    ("nystrom", "rank"): ("integer", 1),
    ("nystrom", "landmarks"): ("choice", ("pivoted-cholesky", "kmeans", "uniform")),
    ("nystrom", "subsample"): ("integer", 1),
    ("nystrom", "tol"): ("positive", None),
    ("nystrom", "seed"): ("integer", 0),
    ("random-fourier", "features"): ("integer", 1),
    ("random-fourier", "seed"): ("integer", 0),
}


def _approximation_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.init and f.name != "type")


def _approx_value(ctx: _Ctx, t: str, k: str, v: Any, key: str, default: Any) -> Any:
    kind, arg = _APPROX_CHECKS.get((t, k), (None, None))
    if kind is None:  # a parameter added to kdrc.kernels.features later: checked by its default
        kind = {bool: "boolean", int: "integer", float: "number", str: "string"}.get(
            type(default), "number"
        )
    if kind == "integer":
        return _integer(ctx, v, key, arg)
    if kind == "choice":
        return _choice(ctx, v, key, arg)
    if kind == "boolean":
        return _boolean(ctx, v, key)
    if kind == "string":
        if not isinstance(v, str):
            raise ctx.error(key, f"expected a string, {_got(v)}")
        return v
    x = _number(ctx, v, key)
    if kind == "positive" and x <= 0:
        raise ctx.error(key, f"expected a number > 0, got {x}")
    return x


def _approximation_items(ctx: _Ctx, v: Any, kernel: KernelConfig | None) -> Items:
    """``{ type = "nystrom", rank = 500, ... }`` checked, with every parameter explicit."""
    key = "embedding.approximation"
    d = _table(ctx, v, key)
    types = tuple(APPROXIMATIONS)
    if "type" not in d:
        raise ctx.error(key, f"missing 'type'; allowed types: {', '.join(map(repr, types))}")
    t = d["type"]
    if not isinstance(t, str) or t not in APPROXIMATIONS:
        raise ctx.error(
            f"{key}.type",
            f"unknown approximation; expected one of {', '.join(map(repr, types))}, {_got(t)}",
        )
    cls = APPROXIMATIONS[t]
    fields = _approximation_fields(cls)
    _keys(ctx, d, ("type", *fields), key)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    items: list[tuple[str, Any]] = [("type", t)]
    for k in fields:
        x = d.get(k, defaults[k])
        items.append((k, _approx_value(ctx, t, k, x, f"{key}.{k}", defaults[k])))
    try:
        cls(**dict(items[1:]))
    except (KdrcError, TypeError, ValueError) as exc:
        raise ctx.error(key, str(exc)) from None
    if t == "random-fourier" and kernel is not None and kernel.state is not None:
        st = dict(kernel.state)["type"]
        if st not in SHIFT_INVARIANT:
            raise ctx.error(
                key,
                f"random-fourier features need a shift-invariant state kernel "
                f"({', '.join(SHIFT_INVARIANT)}); kernel.state.type is {st!r} "
                '(use type = "nystrom")',
            )
    return tuple(items)


def _approximation_to_items(spec: Any) -> Items | None:
    if spec is None:
        return None
    t = getattr(spec, "type", None)
    if t not in APPROXIMATIONS or not isinstance(spec, APPROXIMATIONS[t]):
        raise ResultError(f"approximation {spec!r} cannot be written to a problem file")
    items: list[tuple[str, Any]] = [("type", t)]
    for k in _approximation_fields(type(spec)):
        x = getattr(spec, k)
        if isinstance(x, np.integer):
            x = int(x)
        elif isinstance(x, np.floating):
            x = float(x)
        items.append((k, x))
    return tuple(items)


# ------------------------------------------------------------------------ parse


def _box(ctx: _Ctx, v: Any, key: str, n: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    d = _table(ctx, v, key)
    _keys(ctx, d, ("lower", "upper"), key)
    for k in ("lower", "upper"):
        if k not in d:
            raise ctx.error(key, f"missing {k!r} (a box is {{ lower = [...], upper = [...] }})")
    lo = _numbers(ctx, d["lower"], f"{key}.lower")
    hi = _numbers(ctx, d["upper"], f"{key}.upper")
    for k, b in (("lower", lo), ("upper", hi)):
        if len(b) != n:
            raise ctx.error(
                f"{key}.{k}",
                f"has dimension {len(b)}, but data.state names {n} column(s) (state dimension)",
            )
    for i in range(n):
        if lo[i] > hi[i]:
            raise ctx.error(key, f"empty set: lower[{i}] = {lo[i]} > upper[{i}] = {hi[i]}")
    return lo, hi


def _actions(ctx: _Ctx, v: Any, p: int) -> tuple[tuple[float, ...], ...]:
    key = "problem.actions"
    if not isinstance(v, list) or not v:
        raise ctx.error(key, f"expected a non-empty list of actions like [[0.0], [1.0]], {_got(v)}")
    out = []
    for i, a in enumerate(v):
        if isinstance(a, int | float) and not isinstance(a, bool) and p == 1:
            a = [a]
        if not isinstance(a, list):
            raise ctx.error(f"{key}[{i}]", f"expected an action (a list of {p} numbers), {_got(a)}")
        if len(a) != p:
            raise ctx.error(
                f"{key}[{i}]",
                f"has length {len(a)}, but data.action names {p} column(s) (action dimension)",
            )
        out.append(_numbers(ctx, a, f"{key}[{i}]"))
    if len(set(out)) != len(out):
        raise ctx.error(key, "actions repeat")
    return tuple(out)


def _parse_problem(ctx: _Ctx, d: Mapping, n: int, p: int) -> ProblemConfig:
    t = d.get("type")
    if t is None:
        raise ctx.error("problem.type", f"missing; allowed: {', '.join(PROBLEM_TYPES)}")
    _choice(ctx, t, "problem.type", PROBLEM_TYPES)
    common = ("type", "horizon", "actions")
    allowed = {
        "safety": (*common, "safe_set"),
        "reach-avoid": (*common, "safe_set", "target"),
        "cost": (*common, "x_ref", "Q", "R", "terminal_Q", "terminal_x_ref"),
    }[t]
    _keys(ctx, d, allowed, "problem")
    required = [k for k in allowed if k not in ("R", "terminal_Q", "terminal_x_ref")]
    for k in required:
        if k not in d:
            raise ctx.error(f"problem.{k}", f"missing (required for type = {t!r})")
    horizon = _integer(ctx, d["horizon"], "problem.horizon", 1)
    actions = _actions(ctx, d["actions"], p)
    if t in ("safety", "reach-avoid"):
        safe = _box(ctx, d["safe_set"], "problem.safe_set", n)
        target = _box(ctx, d["target"], "problem.target", n) if t == "reach-avoid" else None
        if target is not None and not all(
            safe[0][i] <= target[0][i] and target[1][i] <= safe[1][i] for i in range(n)
        ):
            raise ctx.error(
                "problem.target", f"must lie inside problem.safe_set {safe}, got {target}"
            )
        return ProblemConfig(t, horizon, actions, safe_set=safe, target=target)
    x_ref = _numbers(ctx, d["x_ref"], "problem.x_ref")
    if len(x_ref) != n:
        raise ctx.error(
            "problem.x_ref", f"has dimension {len(x_ref)}, but data.state names {n} column(s)"
        )
    Q = _matrix(ctx, d["Q"], "problem.Q", n)
    R = _matrix(ctx, d["R"], "problem.R", p) if "R" in d else None
    TQ = _matrix(ctx, d["terminal_Q"], "problem.terminal_Q", n) if "terminal_Q" in d else None
    txr = None
    if "terminal_x_ref" in d:
        txr = _numbers(ctx, d["terminal_x_ref"], "problem.terminal_x_ref", n)
    return ProblemConfig(
        t, horizon, actions, x_ref=x_ref, Q=Q, R=R, terminal_Q=TQ, terminal_x_ref=txr
    )


def default_grid_points(n: int) -> int:
    """Points per dimension of the default output grid: 35 in 1-D, about 1000 in all."""
    return 35 if n == 1 else max(2, int(1000 ** (1.0 / n)))


def default_grid(lower, upper) -> OutputConfig:
    """The default output grid over the box ``[lower, upper]`` (see :func:`default_grid_points`)."""
    lo, hi = (tuple(float(x) for x in np.atleast_1d(b)) for b in (lower, upper))
    return OutputConfig(lo, hi, (default_grid_points(len(lo)),) * len(lo))


def _default_grid(problem: ProblemConfig, n: int) -> OutputConfig | None:
    if problem.safe_set is None:
        return None  # cost: from the data's range, once the data are read
    lo, hi = (np.asarray(b) for b in problem.safe_set)
    margin = (hi - lo) / 3.0
    return default_grid(lo - margin, hi + margin)


def _parse_output(ctx: _Ctx, d: Mapping, n: int, base: Path) -> OutputConfig | None:
    _keys(ctx, d, ("grid", "points"), "output")
    if "grid" in d and "points" in d:
        raise ctx.error(
            "output", "give grid (a tensor grid) or points (a file of states), not both"
        )
    if "points" in d:
        f = d["points"]
        if not isinstance(f, str) or not f:
            raise ctx.error(
                "output.points", f"expected the name of a CSV or .npz file of states, {_got(f)}"
            )
        p = Path(os.path.expanduser(f))
        return OutputConfig(file=Path(os.path.abspath(p if p.is_absolute() else base / p)))
    if "grid" not in d:
        return None
    g = _table(ctx, d["grid"], "output.grid")
    _keys(ctx, g, ("lower", "upper", "points"), "output.grid")
    for k in ("lower", "upper", "points"):
        if k not in g:
            raise ctx.error("output.grid", f"missing {k!r}")
    lo = _numbers(ctx, g["lower"], "output.grid.lower")
    hi = _numbers(ctx, g["upper"], "output.grid.upper")
    pts = g["points"]
    if isinstance(pts, int) and not isinstance(pts, bool):
        pts = [pts] * n
    if not isinstance(pts, list):
        raise ctx.error("output.grid.points", f"expected a list of integers, {_got(pts)}")
    pts_t = tuple(_integer(ctx, x, f"output.grid.points[{i}]", 1) for i, x in enumerate(pts))
    for k, b in (("lower", lo), ("upper", hi), ("points", pts_t)):
        if len(b) != n:
            raise ctx.error(
                f"output.grid.{k}",
                f"has dimension {len(b)}, but data.state names {n} column(s) (state dimension)",
            )
    for i in range(n):
        if lo[i] > hi[i]:
            raise ctx.error("output.grid", f"lower[{i}] = {lo[i]} > upper[{i}] = {hi[i]}")
    return OutputConfig(lo, hi, pts_t)


def parse_config(
    doc: Mapping, *, base_dir: str | os.PathLike | None = None, source: str | None = None
) -> Config:
    """Check a parsed problem file (a dict) and build its :class:`Config`.

    Parameters
    ----------
    doc : mapping
        The TOML document as a dict.
    base_dir : path-like, optional
        Folder that relative data paths are relative to (default: the
        current folder).
    source : str, optional
        Name of the file, for error messages.
    """
    ctx = _Ctx(source or "config")
    _table(ctx, doc, "document")
    _keys(ctx, doc, SECTIONS, "")
    for s in ("data", "problem"):
        if s not in doc:
            raise ctx.error(f"[{s}]", "missing section (required)")
    base = Path(base_dir) if base_dir is not None else Path.cwd()

    # [data]
    dd = _table(ctx, doc["data"], "data")
    _keys(ctx, dd, ("path", "state", "action", "next_state"), "data")
    for k in ("state", "action"):
        if k not in dd:
            raise ctx.error(f"data.{k}", "missing (the column names)")
    state = _names(ctx, dd["state"], "data.state")
    action = _names(ctx, dd["action"], "data.action")
    nxt = (
        _names(ctx, dd["next_state"], "data.next_state")
        if "next_state" in dd
        else tuple(f"{s}_next" for s in state)
    )
    if len(nxt) != len(state):
        raise ctx.error(
            "data.next_state", f"names {len(nxt)} column(s), data.state names {len(state)}"
        )
    path = None
    if "path" in dd:
        if not isinstance(dd["path"], str) or not dd["path"]:
            raise ctx.error("data.path", f"expected a file name (string), {_got(dd['path'])}")
        p = Path(os.path.expanduser(dd["path"]))
        path = p if p.is_absolute() else (base / p)
        path = Path(os.path.abspath(path))
    data = DataConfig(path, state, action, nxt)
    n, p = len(state), len(action)

    # [kernel]
    kernel = None
    if "kernel" in doc:
        kd = _table(ctx, doc["kernel"], "kernel")
        _keys(ctx, kd, ("state", "action", "combine"), "kernel")
        ks = _kernel_items(ctx, kd["state"], "kernel.state", n) if "state" in kd else None
        ka = _kernel_items(ctx, kd["action"], "kernel.action", p) if "action" in kd else None
        comb = _choice(ctx, kd.get("combine", "product"), "kernel.combine", COMBINES)
        if ks is not None:
            kdim = kernel_from_dict(dict(ks)).dim
            if kdim is not None and kdim != n:
                raise ctx.error(
                    "kernel.state", f"has dimension {kdim}, data.state names {n} column(s)"
                )
        kernel = KernelConfig(ks, ka, comb)

    # [embedding]
    ed = _table(ctx, doc.get("embedding", {}), "embedding")
    _keys(ctx, ed, [f.name for f in dataclasses.fields(EmbeddingConfig)], "embedding")
    reg = ed.get("regularization", "auto")
    if isinstance(reg, str):
        if reg != "auto":
            raise ctx.error(
                "embedding.regularization", f"expected 'auto' or a number > 0, got {reg!r}"
            )
    else:
        reg = _number(ctx, reg, "embedding.regularization")
        if reg <= 0:
            raise ctx.error(
                "embedding.regularization", f"expected 'auto' or a number > 0, got {reg}"
            )
    lib_bw = "auto" if _lib_default("bandwidth") == "auto" else "fixed"
    bw_default = "fixed" if (kernel is not None and kernel.state is not None) else lib_bw
    emb = EmbeddingConfig(
        regularization=reg,
        convention=_choice(
            ctx,
            ed.get("convention", _lib_default("convention")),
            "embedding.convention",
            CONVENTIONS,
        ),
        bandwidth=_choice(ctx, ed.get("bandwidth", bw_default), "embedding.bandwidth", BANDWIDTHS),
        normalize=_boolean(
            ctx, ed.get("normalize", _lib_default("normalize")), "embedding.normalize"
        ),
        seed=_integer(ctx, ed.get("seed", _lib_default("seed")), "embedding.seed", 0),
        selection_subsample=_integer(
            ctx,
            ed.get("selection_subsample", _lib_default("selection_subsample")),
            "embedding.selection_subsample",
            2,
        ),
        approximation=(
            _approximation_items(ctx, ed["approximation"], kernel)
            if "approximation" in ed
            else None
        ),
        factorization=_choice(
            ctx,
            ed.get("factorization", _lib_default("factorization")),
            "embedding.factorization",
            FACTORIZATIONS,
        ),
    )
    if emb.approximation is not None and emb.factorization == "dense":
        raise ctx.error(
            "embedding.factorization",
            "'dense' is the exact path's factorisation; it cannot be combined with "
            "embedding.approximation (drop one of them)",
        )
    # [problem], [ambiguity], [output]
    problem = _parse_problem(ctx, _table(ctx, doc["problem"], "problem"), n, p)
    ambiguity = _parse_ambiguity(ctx, _table(ctx, doc.get("ambiguity", {}), "ambiguity"))
    output = _parse_output(ctx, _table(ctx, doc.get("output", {}), "output"), n, base)
    if output is None:
        output = _default_grid(problem, n) or OutputConfig()
    cfg = Config(data, kernel, emb, problem, ambiguity, output, Path(source) if source else None)
    cfg.build_problem()  # any remaining check of the core objects, named by key
    return cfg


def load_config(path: str | os.PathLike) -> Config:
    """Read and check a TOML problem file.

    Raises
    ------
    ConfigError
        The file does not exist, is not valid TOML, has an unknown key, a
        value of the wrong type, or inconsistent dimensions.
    """
    path = Path(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: problem file does not exist") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return parse_config(doc, base_dir=path.resolve().parent, source=str(path))


# --------------------------------------------------------------------- writing


def _box_dict(b) -> dict:
    return {"lower": list(b[0]), "upper": list(b[1])}


def _matrix_list(M) -> list:
    return [list(r) for r in M]


def config_to_dict(config: Config, *, relative_to: str | os.PathLike | None = None) -> dict:
    """The config as a TOML-ready dict (every key explicit).

    Parameters
    ----------
    relative_to : path-like, optional
        Folder the data path is written relative to (the folder the TOML file
        will live in); absolute when None or when no relative path exists.
    """

    def rel(p: Path) -> str:
        path = str(p)
        if relative_to is not None:
            try:
                path = os.path.relpath(p, os.path.abspath(relative_to))
            except ValueError:  # another drive on Windows
                path = str(p)
        return Path(path).as_posix()

    d = config.data
    data: dict = {}
    if d.path is not None:
        data["path"] = rel(d.path)
    data.update(state=list(d.state), action=list(d.action), next_state=list(d.next_state))
    out: dict = {"data": data}
    if config.kernel is not None:
        k: dict = {}
        if config.kernel.state is not None:
            k["state"] = _items_to_dict(config.kernel.state)
        if config.kernel.action is not None:
            k["action"] = _items_to_dict(config.kernel.action)
        k["combine"] = config.kernel.combine
        out["kernel"] = k
    out["embedding"] = config.embedding.to_dict()
    pc = config.problem
    prob: dict = {"type": pc.type, "horizon": pc.horizon, "actions": [list(a) for a in pc.actions]}
    if pc.safe_set is not None:
        prob["safe_set"] = _box_dict(pc.safe_set)
    if pc.target is not None:
        prob["target"] = _box_dict(pc.target)
    if pc.x_ref is not None:
        prob["x_ref"] = list(pc.x_ref)
    for key in ("Q", "R", "terminal_Q"):
        v = getattr(pc, key)
        if v is not None:
            prob[key] = _matrix_list(v)
    if pc.terminal_x_ref is not None:
        prob["terminal_x_ref"] = list(pc.terminal_x_ref)
    out["problem"] = prob
    amb: dict = {"type": config.ambiguity.type}
    for k, v in config.ambiguity.params:
        if (config.ambiguity.type, k) in _AMBIGUITY_TABLES:
            amb[k] = {kk: (_items_to_dict(vv) if kk == "kernel" else vv) for kk, vv in v}
        else:
            amb[k] = list(v) if isinstance(v, tuple) else v
    out["ambiguity"] = amb
    o = config.output
    if o.file is not None:
        out["output"] = {"points": rel(o.file)}
    elif o.lower is not None:
        out["output"] = {
            "grid": {"lower": list(o.lower), "upper": list(o.upper), "points": list(o.points)}
        }
    return out


def config_to_toml(config: Config, *, relative_to: str | os.PathLike | None = None) -> str:
    """The config as TOML text (written with ``tomli_w``); :func:`parse_config` reads it back."""
    return tomli_w.dumps(config_to_dict(config, relative_to=relative_to))


# -------------------------------------------------------------------- resolving


def _items_tuple(d: Mapping) -> Items:
    return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in d.items())


def _kernel_config(kernel: StateActionKernel) -> KernelConfig:
    return KernelConfig(
        _items_tuple(kernel_to_dict(kernel.state)),
        _items_tuple(kernel_to_dict(kernel.action)),
        kernel.combine,
    )


def resolved_ambiguity(ambiguity, cme: ConditionalMeanEmbedding):
    """The ambiguity set with the embedding's output kernel made explicit where it
    differs from the state kernel inside ``k_Y`` (after a bandwidth selection)."""
    fields = {f.name for f in dataclasses.fields(ambiguity) if f.init}
    if "norm" not in fields:
        return ambiguity
    out_k = cme.output_kernel_
    if out_k == cme.kernel_.state:
        return ambiguity
    norm = ambiguity.norm or RKHSNorm()
    if norm.kernel is not None:
        return ambiguity
    return replace(ambiguity, norm=RKHSNorm(out_k, norm.points, norm.regularization))


def _problem_config(problem) -> ProblemConfig:
    acts = tuple(tuple(a) for a in problem.actions)

    def box(s, name: str):
        if not isinstance(s, Box):
            raise ResultError(f"the {name} is not a Box and cannot be written to a problem file")
        return (tuple(s.lower), tuple(s.upper))

    if isinstance(problem, ReachAvoidProblem):
        return ProblemConfig(
            "reach-avoid",
            problem.horizon,
            acts,
            safe_set=box(problem.safe_set, "safe set"),
            target=box(problem.target, "target"),
        )
    if isinstance(problem, SafetyProblem):
        return ProblemConfig(
            "safety", problem.horizon, acts, safe_set=box(problem.safe_set, "safe set")
        )
    if isinstance(problem, CostProblem):
        sc, tc = problem.stage_cost, problem.terminal_cost
        if not isinstance(sc, QuadraticCost) or not (tc is None or isinstance(tc, QuadraticCost)):
            raise ResultError(
                "a cost problem with custom Python costs cannot be written to a problem file "
                "(only QuadraticCost stage and terminal costs)"
            )
        return ProblemConfig(
            "cost",
            problem.horizon,
            acts,
            x_ref=tuple(sc.x_ref),
            Q=sc.Q,
            R=sc.R,
            terminal_Q=None if tc is None else tc.Q,
            terminal_x_ref=None if tc is None or tc.x_ref == sc.x_ref else tuple(tc.x_ref),
        )
    raise ResultError(f"unknown problem type {type(problem).__name__}")


def _grid_config(points: np.ndarray) -> OutputConfig:
    """The grid that generates ``points``, or an empty output config if there is none."""
    P = np.asarray(points, dtype=float)
    if P.size == 0:
        return OutputConfig()
    axes = [np.unique(P[:, d]) for d in range(P.shape[1])]
    cand = OutputConfig(
        tuple(float(a[0]) for a in axes),
        tuple(float(a[-1]) for a in axes),
        tuple(int(a.size) for a in axes),
    )
    g = cand.grid()
    if g.shape == P.shape and np.allclose(g, P, rtol=0, atol=1e-12 * (1 + np.abs(P).max())):
        return cand
    return OutputConfig()


def _embedding_config(cme: ConditionalMeanEmbedding) -> EmbeddingConfig:
    return EmbeddingConfig(
        regularization=float(cme.regularization_),
        convention=cme.convention,
        bandwidth="fixed",
        normalize=bool(cme.normalize),
        seed=int(cme.seed),
        selection_subsample=int(cme.selection_subsample),
        approximation=_approximation_to_items(cme.approximation),
        factorization=str(cme.factorization),
    )


def resolve_config(config: Config, result) -> Config:
    """The config of a solved result with every default filled in.

    The kernel becomes the one the embedding used (with the γ a bandwidth
    selection chose), the regularization the λ it used (in the same
    convention), the bandwidth ``"fixed"``; where the selection changed the
    state kernel, the output kernel that defines the RKHS norm is written
    into the ambiguity set (``norm.kernel``).  Solving the resolved config
    again gives the same result.
    """
    cme = result.cme
    amb = resolved_ambiguity(result.ambiguity, cme)
    return replace(
        config,
        kernel=_kernel_config(cme.kernel_),
        embedding=_embedding_config(cme),
        ambiguity=_ambiguity_to_items(amb),
        output=(
            _grid_config(result.points)
            if result.points.size and config.output.file is None
            else config.output
        ),
    )


def config_from_result(result, data: DataConfig | None = None) -> Config:
    """A resolved config describing a :class:`~kdrc.control.dp.DPResult` made through the API.

    Raises
    ------
    ResultError
        The problem or ambiguity set cannot be written as a problem file
        (custom costs or sets).
    """
    tr = result.cme.transitions_
    if data is None:
        data = DataConfig(
            None, tr.state_names, tr.action_names, tuple(f"{s}_next" for s in tr.state_names)
        )
    base = Config(
        data=data,
        kernel=None,
        embedding=EmbeddingConfig(),
        problem=_problem_config(result.problem),
        ambiguity=AmbiguityConfig(),
        output=OutputConfig(),
    )
    return resolve_config(base, result)
