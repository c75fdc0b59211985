"""Kernels on states and actions, low-rank factors of their Gram matrices, feature maps."""

from kdrc.kernels.base import (
    AutoAction,
    CubicSpline,
    Delta,
    Gaussian,
    Kernel,
    Laplacian,
    Matern32,
    Matern52,
    StateActionKernel,
    kernel_from_dict,
    kernel_to_dict,
)
from kdrc.kernels.features import Nystrom, RandomFourier
from kdrc.kernels.lowrank import pivoted_cholesky

__all__ = [
    "AutoAction",
    "CubicSpline",
    "Delta",
    "Gaussian",
    "Kernel",
    "Laplacian",
    "Matern32",
    "Matern52",
    "Nystrom",
    "RandomFourier",
    "StateActionKernel",
    "kernel_from_dict",
    "kernel_to_dict",
    "pivoted_cholesky",
]
