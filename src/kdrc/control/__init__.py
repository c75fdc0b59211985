"""Robust dynamic programming over an ambiguity set, and its result record.

- :mod:`~kdrc.control.backup`: one Bellman backup at a batch of states (the step);
- :mod:`~kdrc.control.dp`: :func:`solve`, the recursion over the stages;
- :mod:`~kdrc.control.result`: :class:`DPResult`, the record it returns;
- :mod:`~kdrc.control.crossfit`: the cross-fitted (double) DP, :func:`solve_crossfit`,
  and the value of a fixed policy, :func:`evaluate_policy`;
- :mod:`~kdrc.control.additive`: the nominal DP of a fitted additive-noise model on a
  grid, :func:`solve_additive`;
- :mod:`~kdrc.control.store`: a result's folder on disk, written atomically.
"""

from kdrc.control.additive import AdditiveResult, solve_additive
from kdrc.control.backup import bellman_step
from kdrc.control.crossfit import evaluate_policy, solve_crossfit
from kdrc.control.dp import solve
from kdrc.control.result import DPResult, load_result
from kdrc.control.store import save_result

__all__ = [
    "AdditiveResult",
    "DPResult",
    "bellman_step",
    "evaluate_policy",
    "load_result",
    "save_result",
    "solve",
    "solve_additive",
    "solve_crossfit",
]
