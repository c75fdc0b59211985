"""Problem files: a TOML description of a control problem, read into a frozen config.

A problem file names the data, the kernel, the embedding, the problem, the
ambiguity set and the output grid.  Its schema is declared once, as frozen
pydantic dataclasses (:mod:`kdrc.config.models`, :mod:`kdrc.config.problem_file`):
they give the validation, the defaults, the JSON Schema (:func:`json_schema`,
``docs/problem.schema.json``) and the written form.  :func:`load_config` reads
and checks a file into a :class:`Config`; the config
builds the core objects (:meth:`Config.build_problem`,
:meth:`Config.build_embedding`, ...), and :func:`solve_config` runs the whole
pipeline.  :func:`resolve_config` gives the config of a solved result with
every default filled in (e.g. the λ that ``"auto"`` chose), which
:func:`config_to_toml` writes back with ``tomli_w``.

Every error is a :class:`~kdrc.core.errors.ConfigError` whose message names the
file and the key, and says what is allowed.

This package's namespace holds the public names; the code is in
:mod:`~kdrc.config.specs` (value types, registry tables, error messages),
:mod:`~kdrc.config.models` (the tables), :mod:`~kdrc.config.problem_file`
(:class:`Config`), :mod:`~kdrc.config.toml` (reading, writing, the JSON
Schema), :mod:`~kdrc.config.resolve` (results back to files) and
:mod:`~kdrc.config.points` (points files).

Sections and keys (paths are relative to the TOML file)::

    [data]                             # required
    path = "tcl.csv"                   # CSV with a header row, or .npz (arrays by name)
    state = ["temp"]                   # column names of the state (n of them)
    action = ["on"]                    # column names of the action (p of them)
    next_state = ["temp_next"]         # default: each state name + "_next"

    [kernel]                           # optional; default: the library's kernel
    state = { type = "gaussian", gamma = 100.0 }   # also length_scale = ...
    action = { type = "auto" }         # auto (the default), gaussian, laplacian, matern32,
                                       # matern52, cubic-spline, delta; auto: delta for a
                                       # few repeated action values holding the problem's
                                       # actions, else a Gaussian with its length scale
                                       # chosen by leave-one-out (also smooth = "matern52"
                                       # ..., max_levels = 20)
    combine = "product"                # product | sum

    [embedding]
    noise = "kernel"                   # the transition model: "kernel" (the conditional
                                       # mean embedding, the keys below) or "additive"
                                       # (kdrc.AdditiveNoiseModel solved on a grid by
                                       # kdrc.solve_additive; it reads only seed, cells
                                       # = 3000 (grid cells per axis; default 3000 / 150
                                       # / 40 by dimension, required for d >= 4) and
                                       # max_spread_ratio = 2.0 (its residual check),
                                       # refuses the other keys here and [kernel], and
                                       # takes ambiguity.type "nominal" or "calibrated")
    regularization = "auto"            # or a number λ > 0
    convention = "unscaled"            # (K + λI); "paper" is (K + mλI)
    bandwidth = "auto"                 # the words of ConditionalMeanEmbedding(bandwidth=...)
                                       # "auto": choose the state kernel's bandwidth inside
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
    actions = [[0.0], [1.0]]           # the finite action set (each of length p), or a
                                       # box discretised as a grid: { lower = [0.0],
                                       # upper = [1.0], points = [5] } (lower < upper,
                                       # points >= 1 per dimension; kdrc.action_grid).
                                       # Each must lie in the data's support (the solve
                                       # refuses one the data say nothing about)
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
    type = "mmd-ball"                  # one of kdrc.ambiguity.AMBIGUITY_SETS; its keys are
                                       # the fields of the registered class
    radii = [0.0, 0.01, 0.05]          # ε >= 0, or "auto" (mmd-ball, mmd-support); a
                                       # set with fixed radii (nominal: [0.0]) accepts them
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

from kdrc.config.models import (
    AmbiguityConfig,
    ApproximationConfig,
    BoxConfig,
    DataConfig,
    EmbeddingConfig,
    GridConfig,
    KernelConfig,
    KernelTable,
    NormConfig,
    OutputConfig,
    ProblemConfig,
    default_grid,
    default_grid_points,
)
from kdrc.config.points import read_points
from kdrc.config.problem_file import Config
from kdrc.config.resolve import config_from_result, resolve_config, resolved_ambiguity
from kdrc.config.toml import config_to_dict, config_to_toml, json_schema, load_config, parse_config

__all__ = [
    "AmbiguityConfig",
    "ApproximationConfig",
    "BoxConfig",
    "Config",
    "DataConfig",
    "EmbeddingConfig",
    "GridConfig",
    "KernelConfig",
    "KernelTable",
    "NormConfig",
    "OutputConfig",
    "ProblemConfig",
    "config_from_result",
    "config_to_dict",
    "config_to_toml",
    "default_grid",
    "default_grid_points",
    "json_schema",
    "load_config",
    "parse_config",
    "read_points",
    "resolve_config",
    "resolved_ambiguity",
]
