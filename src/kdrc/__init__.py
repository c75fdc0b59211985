"""kdrc — kernel distributionally robust control.

Learn a transition law from recorded transitions as a kernel conditional mean
embedding, surround it with an MMD ambiguity set and run distributionally
robust dynamic programming for safety, reach-avoid and cost problems.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .ambiguity import MMDBall, Nominal
from .config import Config, load_config, solve_config
from .data import Transitions
from .dp import DPResult, solve
from .embedding import ConditionalMeanEmbedding, mean_embedding, mmd
from .errors import (
    ConfigError,
    DataError,
    InputError,
    KdrcError,
    NotFittedError,
    NumericalError,
    ResultError,
    ShapeError,
)
from .features import Nystrom, RandomFourier
from .groundtruth import embedding_error, grid_dp, grid_dp_nd, monte_carlo, tensor_grid
from .io import read_transitions, write_transitions_csv
from .kernels import (
    CubicSpline,
    Delta,
    Gaussian,
    Laplacian,
    Matern32,
    Matern52,
    StateActionKernel,
)
from .problems import Box, CostProblem, Predicate, QuadraticCost, ReachAvoidProblem, SafetyProblem
from .results import load_result, results_equal, save_result
from .rkhs import RKHSNorm
from .systems import (
    CWH,
    SYSTEMS,
    TCL,
    AdditiveNoiseSystem,
    DiagonalGaussian,
    DoubleIntegrator,
    SystemSpec,
    TransitionSampler,
    authors_tcl_noise,
    sample_transitions,
)

__all__ = [
    "CWH",
    "SYSTEMS",
    "TCL",
    "AdditiveNoiseSystem",
    "Box",
    "ConditionalMeanEmbedding",
    "Config",
    "ConfigError",
    "CostProblem",
    "CubicSpline",
    "DPResult",
    "DataError",
    "Delta",
    "DiagonalGaussian",
    "DoubleIntegrator",
    "Gaussian",
    "InputError",
    "KdrcError",
    "Laplacian",
    "MMDBall",
    "Matern32",
    "Matern52",
    "Nominal",
    "NotFittedError",
    "NumericalError",
    "Nystrom",
    "Predicate",
    "QuadraticCost",
    "RKHSNorm",
    "RandomFourier",
    "ReachAvoidProblem",
    "ResultError",
    "SafetyProblem",
    "ShapeError",
    "StateActionKernel",
    "SystemSpec",
    "TransitionSampler",
    "Transitions",
    "__version__",
    "authors_tcl_noise",
    "embedding_error",
    "grid_dp",
    "grid_dp_nd",
    "load_config",
    "load_result",
    "mean_embedding",
    "mmd",
    "monte_carlo",
    "read_transitions",
    "results_equal",
    "sample_transitions",
    "save_result",
    "solve",
    "solve_config",
    "tensor_grid",
    "write_transitions_csv",
]
