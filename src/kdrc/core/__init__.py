"""The foundation: errors, input validation, transitions and control problems.

Nothing here imports any other part of kdrc.
"""

from kdrc.core.errors import (
    ConfigError,
    DataError,
    InputError,
    KdrcError,
    NotFittedError,
    NumericalError,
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
)
from kdrc.core.transitions import Transitions

__all__ = [
    "Box",
    "ConfigError",
    "CostProblem",
    "DataError",
    "InputError",
    "KdrcError",
    "NotFittedError",
    "NumericalError",
    "Predicate",
    "QuadraticCost",
    "ReachAvoidProblem",
    "ResultError",
    "SafetyProblem",
    "ShapeError",
    "Transitions",
]
