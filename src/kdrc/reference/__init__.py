"""Known systems and exact ground truth: grid dynamic programming, Monte Carlo rollouts."""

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
    "DiagonalGaussian",
    "DoubleIntegrator",
    "SystemSpec",
    "TransitionSampler",
    "authors_tcl_noise",
    "embedding_error",
    "grid_dp",
    "grid_dp_nd",
    "monte_carlo",
    "sample_transitions",
    "tensor_grid",
]
