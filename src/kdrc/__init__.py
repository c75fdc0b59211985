"""kdrc — kernel distributionally robust control.

Learn a transition law from recorded transitions as a kernel conditional mean
embedding, surround it with an ambiguity set and run distributionally robust
dynamic programming for safety, reach-avoid and cost problems.

The package is layered; each subpackage imports only those below it:

``cli`` → ``experiments`` → ``validation`` / ``gym`` → ``pipeline`` / ``distributed`` →
``control`` → ``config`` → ``io`` → ``ambiguity`` → ``embedding`` →
``reference`` / ``solvers`` → ``kernels`` → ``core`` (the contract in
``pyproject.toml``, checked by import-linter in ``make test``).

``import kdrc`` imports none of them: the names below are loaded on first use,
so the command line and worker processes start quickly.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from kdrc._version import __version__

#: public name -> the module that defines it
_EXPORTS: dict[str, str] = {
    **dict.fromkeys(
        (
            "ConfigError",
            "DataError",
            "InputError",
            "KdrcError",
            "KdrcResourceWarning",
            "KdrcSupportWarning",
            "KdrcWarning",
            "NotFittedError",
            "NumericalError",
            "ResourceError",
            "ResultError",
            "ShapeError",
        ),
        "kdrc.core.errors",
    ),
    **dict.fromkeys(
        (
            "Box",
            "CostProblem",
            "Predicate",
            "QuadraticCost",
            "ReachAvoidProblem",
            "SafetyProblem",
            "action_grid",
        ),
        "kdrc.core.problems",
    ),
    "Transitions": "kdrc.core.transitions",
    **dict.fromkeys(
        (
            "AutoAction",
            "CubicSpline",
            "Delta",
            "Gaussian",
            "Laplacian",
            "Matern32",
            "Matern52",
            "StateActionKernel",
        ),
        "kdrc.kernels.base",
    ),
    **dict.fromkeys(("Nystrom", "RandomFourier"), "kdrc.kernels.features"),
    "ConditionalMeanEmbedding": "kdrc.embedding.cme",
    **dict.fromkeys(("AdditiveNoiseModel", "ResidualCheckError"), "kdrc.embedding.additive"),
    **dict.fromkeys(("mean_embedding", "mmd"), "kdrc.embedding.mmd"),
    "RKHSNorm": "kdrc.embedding.rkhs",
    "clone": "kdrc.embedding.base",
    "check_is_fitted": "kdrc.core.validation",
    "Calibrated": "kdrc.ambiguity.calibrated",
    "MMDBall": "kdrc.ambiguity.mmd_ball",
    "MMDSupport": "kdrc.ambiguity.mmd_support",
    "Moment": "kdrc.ambiguity.moment",
    "Nominal": "kdrc.ambiguity.nominal",
    **dict.fromkeys(("DPResult", "solve"), "kdrc.control.dp"),
    "load_result": "kdrc.control.result",
    **dict.fromkeys(("IMDPResult", "IntervalMDP", "solve_imdp"), "kdrc.control.imdp"),
    **dict.fromkeys(("AdditiveResult", "solve_additive"), "kdrc.control.additive"),
    "load_policy": "kdrc.io.policy",
    **dict.fromkeys(("results_equal", "save_result"), "kdrc.control.store"),
    **dict.fromkeys(("Config", "load_config"), "kdrc.config"),
    "solve_config": "kdrc.pipeline",
    "validate_result": "kdrc.validation",
    "json_schema": "kdrc.config.toml",
    **dict.fromkeys(("read_transitions", "write_transitions_csv"), "kdrc.io.tables"),
    **dict.fromkeys(
        ("embedding_error", "grid_dp", "grid_dp_nd", "monte_carlo", "tensor_grid"),
        "kdrc.reference.groundtruth",
    ),
    **dict.fromkeys(
        (
            "CWH",
            "SYSTEMS",
            "TCL",
            "AdditiveNoiseSystem",
            "DiagonalGaussian",
            "DoubleIntegrator",
            "PowerTCL",
            "SystemSpec",
            "TransitionSampler",
            "authors_tcl_noise",
            "sample_transitions",
        ),
        "kdrc.reference.systems",
    ),
}

__all__ = [
    "CWH",
    "SYSTEMS",
    "TCL",
    "AdditiveNoiseModel",
    "AdditiveNoiseSystem",
    "AdditiveResult",
    "AutoAction",
    "Box",
    "Calibrated",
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
    "IMDPResult",
    "InputError",
    "IntervalMDP",
    "KdrcError",
    "KdrcResourceWarning",
    "KdrcSupportWarning",
    "KdrcWarning",
    "Laplacian",
    "MMDBall",
    "MMDSupport",
    "Matern32",
    "Matern52",
    "Moment",
    "Nominal",
    "NotFittedError",
    "NumericalError",
    "Nystrom",
    "PowerTCL",
    "Predicate",
    "QuadraticCost",
    "RKHSNorm",
    "RandomFourier",
    "ReachAvoidProblem",
    "ResidualCheckError",
    "ResourceError",
    "ResultError",
    "SafetyProblem",
    "ShapeError",
    "StateActionKernel",
    "SystemSpec",
    "TransitionSampler",
    "Transitions",
    "__version__",
    "action_grid",
    "authors_tcl_noise",
    "check_is_fitted",
    "clone",
    "embedding_error",
    "grid_dp",
    "grid_dp_nd",
    "json_schema",
    "load_config",
    "load_policy",
    "load_result",
    "mean_embedding",
    "mmd",
    "monte_carlo",
    "read_transitions",
    "results_equal",
    "sample_transitions",
    "save_result",
    "solve",
    "solve_additive",
    "solve_config",
    "solve_imdp",
    "tensor_grid",
    "validate_result",
    "write_transitions_csv",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'kdrc' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


if TYPE_CHECKING:  # for type checkers and editors: the same names, imported eagerly
    from kdrc.ambiguity.calibrated import Calibrated
    from kdrc.ambiguity.mmd_ball import MMDBall
    from kdrc.ambiguity.mmd_support import MMDSupport
    from kdrc.ambiguity.moment import Moment
    from kdrc.ambiguity.nominal import Nominal
    from kdrc.config import Config, load_config
    from kdrc.config.toml import json_schema
    from kdrc.control.additive import AdditiveResult, solve_additive
    from kdrc.control.dp import DPResult, solve
    from kdrc.control.imdp import IMDPResult, IntervalMDP, solve_imdp
    from kdrc.control.result import load_result
    from kdrc.control.store import results_equal, save_result
    from kdrc.core.errors import (
        ConfigError,
        DataError,
        InputError,
        KdrcError,
        KdrcResourceWarning,
        KdrcSupportWarning,
        KdrcWarning,
        NotFittedError,
        NumericalError,
        ResourceError,
        ResultError,
        ShapeError,
    )
    from kdrc.core.problems import (
        Box,
        CostProblem,
        Predicate,
        QuadraticCost,
        ReachAvoidProblem,
        SafetyProblem,
        action_grid,
    )
    from kdrc.core.transitions import Transitions
    from kdrc.core.validation import check_is_fitted
    from kdrc.embedding.additive import AdditiveNoiseModel, ResidualCheckError
    from kdrc.embedding.base import clone
    from kdrc.embedding.cme import ConditionalMeanEmbedding
    from kdrc.embedding.mmd import mean_embedding, mmd
    from kdrc.embedding.rkhs import RKHSNorm
    from kdrc.io.policy import load_policy
    from kdrc.io.tables import read_transitions, write_transitions_csv
    from kdrc.kernels.base import (
        AutoAction,
        CubicSpline,
        Delta,
        Gaussian,
        Laplacian,
        Matern32,
        Matern52,
        StateActionKernel,
    )
    from kdrc.kernels.features import Nystrom, RandomFourier
    from kdrc.pipeline import solve_config
    from kdrc.reference.groundtruth import (
        embedding_error,
        grid_dp,
        grid_dp_nd,
        monte_carlo,
        tensor_grid,
    )
    from kdrc.reference.systems import (
        CWH,
        SYSTEMS,
        TCL,
        AdditiveNoiseSystem,
        DiagonalGaussian,
        DoubleIntegrator,
        PowerTCL,
        SystemSpec,
        TransitionSampler,
        authors_tcl_noise,
        sample_transitions,
    )
    from kdrc.validation import validate_result
