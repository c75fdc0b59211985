"""Known systems and exact ground truth: grid dynamic programming, Monte Carlo rollouts.

:mod:`~kdrc.reference.groundtruth` exports the ground truth, defined in
:mod:`~kdrc.reference.grid` (1-D), :mod:`~kdrc.reference.grid_nd` (N-D, with
``_axes``), :mod:`~kdrc.reference.montecarlo` and :mod:`~kdrc.reference.cme_error`.
"""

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
