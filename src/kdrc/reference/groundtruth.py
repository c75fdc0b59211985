"""Independent ground truth for systems with a known model.

Two references that do not use kernels, data or embeddings at all, so that the
estimators of kdrc can be judged against them:

* :func:`grid_dp` -- dynamic programming on a fine grid with the exact
  transition probabilities of a 1-D additive-noise system
  ``x+ = f(x, a) + w`` (``w`` a frozen scipy univariate distribution);
* :func:`grid_dp_nd` -- the same on a tensor grid for an N-D system whose
  noise has independent coordinates (2-D at 200 × 200 cells in seconds);
* :func:`monte_carlo` -- seeded Monte Carlo rollouts of any system with a
  ``step`` method under any policy, with confidence intervals;
* :func:`embedding_error` -- the exact RKHS distance between a fitted
  conditional mean embedding and the true one (Gaussian output kernel,
  normal additive noise), the quantity an MMD radius is meant to bound.

Conventions (as everywhere in kdrc): ``horizon = N`` counts transitions, stage
0 is the initial stage and decisions are taken at stages ``0, ..., N - 1``.

* Safety: ``v_N = 1_S``, ``v_k(x) = 1_S(x) max_a E[v_{k+1}(x+) | x, a]``;
  ``v_0(x) = P(x_0, ..., x_N all in S)``.
* Reach-avoid: ``v_N = 1_T``,
  ``v_k = 1_T + 1_{S \\ T} max_a E[v_{k+1}(x+) | x, a]``.
* Cost: ``v_N = g``, ``v_k(x) = min_a [c(x, a) + E[v_{k+1}(x+) | x, a]]``.

A policy is any callable ``policy(stage, states (n, d)) -> actions (n, p)``.
"""

from kdrc.reference._common import Policy as Policy
from kdrc.reference.cme_error import embedding_error
from kdrc.reference.grid import GridDPResult, grid_dp
from kdrc.reference.grid_nd import GridDPNDResult, grid_dp_nd, tensor_grid
from kdrc.reference.montecarlo import MonteCarloResult, monte_carlo

__all__ = [
    "GridDPNDResult",
    "GridDPResult",
    "MonteCarloResult",
    "embedding_error",
    "grid_dp",
    "grid_dp_nd",
    "monte_carlo",
    "tensor_grid",
]
