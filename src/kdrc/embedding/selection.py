"""Selection of the embedding's regulariser λ and state-kernel bandwidth by closed-form
leave-one-out error, the bandwidth candidates, and the default state kernel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from kdrc.core.errors import InputError
from kdrc.core.transitions import Transitions
from kdrc.embedding.gram import _pair_gram, action_groups
from kdrc.kernels.base import Gaussian, Kernel, StateActionKernel


@dataclass(frozen=True)
class Selection:
    """Outcome of the leave-one-out selection of the regulariser (and bandwidth).

    ``scores[g, l]`` is the LOO error for ``candidates[g]`` (the given state
    kernel when there are no candidates) and ``lambdas_paper[l]`` (λ in the
    scale-free ``"paper"`` convention).
    """

    candidates: tuple
    lambdas_paper: tuple[float, ...]
    scores: tuple[tuple[float, ...], ...]
    state_kernel: Kernel | None
    lambda_paper: float
    subsample: int
    action_candidates: tuple = ()
    action_scores: tuple[tuple[float, ...], ...] = ()
    action_kernel: Kernel | None = None
    #: Per-dimension refinement (:func:`select_per_dimension`): the chosen factors × the
    #: states' std, one per dimension (empty for the shared selection), the number of
    #: kernels it scored and its best score (the LOO error at the chosen kernel and λ).
    dimension_factors: tuple[float, ...] = ()
    dimension_evaluations: int = 0
    dimension_score: float | None = None


def _test_functions(Xn: np.ndarray, n_functions: int, rng: np.random.Generator) -> np.ndarray:
    """Values at the next states of a fixed bank of test functions: indicators
    ``1{x <= z_l}`` (componentwise) at reference points ``z_l`` (sample quantiles
    in 1-D, random next states otherwise), i.e. the conditional CDF."""
    if Xn.shape[1] == 1:
        levels = (np.arange(n_functions) + 0.5) / n_functions
        Z = np.quantile(Xn[:, 0], levels)[:, None]
    else:
        Z = Xn[rng.choice(Xn.shape[0], size=min(n_functions, Xn.shape[0]), replace=False)]
    return np.all(Xn[:, None, :] <= Z[None, :, :], axis=2).astype(float)


def loo_scores(K: np.ndarray, G: np.ndarray, lambdas_eff: np.ndarray) -> np.ndarray:
    """Closed-form leave-one-out errors of kernel ridge regression for many λ.

    For the hat matrix ``H = K (K + λI)^{-1}``, the LOO residual of row i is
    ``((I - H) G)_i / (1 - H_ii)``.  One eigendecomposition of ``K`` serves all λ.

    Returns
    -------
    (n, L) array
        For each row and λ, the squared LOO residual summed over the columns of ``G``.
    """
    s, U = np.linalg.eigh(K)
    s = np.maximum(s, 0.0)
    UtG = U.T @ G
    U2 = U * U
    out = np.empty((K.shape[0], len(lambdas_eff)))
    for i, lam in enumerate(lambdas_eff):
        shrink = lam / (s + lam)
        resid = U @ (shrink[:, None] * UtG)
        one_minus_h = U2 @ shrink
        out[:, i] = np.sum(resid**2, axis=1) / np.maximum(one_minus_h, 1e-12) ** 2
    return out


def _loo_sample(
    transitions: Transitions, subsample: int, n_functions: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The selection's seeded subsample (states, actions) and its test-function values."""
    rng = np.random.default_rng(seed)
    m = transitions.m
    n = min(m, subsample)
    idx = np.sort(rng.choice(m, size=n, replace=False)) if n < m else np.arange(m)
    X, A, Xn = transitions.states[idx], transitions.actions[idx], transitions.next_states[idx]
    return X, A, _test_functions(Xn, n_functions, rng)


def _mean_loo(
    kernels: Sequence[StateActionKernel],
    X: np.ndarray,
    A: np.ndarray,
    G: np.ndarray,
    lams: np.ndarray,
) -> np.ndarray:
    """(len(kernels), len(lams)) mean LOO error per test function, block-wise over actions."""
    n = X.shape[0]
    out = []
    for k in kernels:
        groups = action_groups(k, A) or [np.arange(n)]
        per_row = [loo_scores(_pair_gram(k, X[ix], A[ix]), G[ix], n * lams) for ix in groups]
        out.append(np.concatenate(per_row).mean(axis=0) / G.shape[1])
    return np.asarray(out)


DEFAULT_LAMBDAS_PAPER = tuple(np.logspace(-7, 0, 22).tolist())
DEFAULT_LENGTH_FACTORS = (0.01, 0.02, 0.04, 0.08, 0.16, 0.32)


def select_regularization(
    transitions: Transitions,
    kernel: StateActionKernel,
    *,
    lambdas_paper=DEFAULT_LAMBDAS_PAPER,
    candidates: Sequence[Kernel] | None = None,
    action_candidates: Sequence[Kernel] | None = None,
    subsample: int = 1000,
    n_functions: int = 32,
    seed: int = 0,
) -> Selection:
    """Choose λ (and optionally the state kernel's γ) by closed-form LOO error.

    The error is the leave-one-out error of the embedding measured on a fixed
    bank of test functions (indicators ``1{x <= z}`` of the next state: the
    conditional CDF), which keeps scores comparable across γ.  It is computed
    on a random subsample of at most ``subsample`` transitions, with λ in the
    scale-free ``"paper"`` convention (``λ_eff = n λ``), so that the chosen λ
    transfers to the full data set as ``λ_eff = m λ``.

    Parameters
    ----------
    candidates : sequence of Kernel, optional
        Candidate state kernels (e.g. from :func:`bandwidth_candidates`);
        None keeps the kernel's own.
    action_candidates : sequence of Kernel, optional
        Candidate action kernels (e.g. a smooth kernel at several length scales,
        :func:`kdrc.embedding.actions.action_candidates`).  Chosen first, with the
        state kernel as given (over every λ); the state candidates are then scored
        with the chosen action kernel.  None or empty keeps the kernel's own.
    """
    X, A, G = _loo_sample(transitions, subsample, n_functions, seed)
    n = X.shape[0]
    lams = np.asarray(lambdas_paper, dtype=float)

    def scores_of(kernels: list[StateActionKernel]) -> np.ndarray:
        return _mean_loo(kernels, X, A, G, lams)

    action_kernel = None
    SA: np.ndarray | None = None
    if action_candidates:
        # the action kernel's length scale first (the state kernel as given), then the
        # state kernel's bandwidth with that action kernel
        SA = scores_of([replace(kernel, action=a) for a in action_candidates])
        ai = int(np.unravel_index(int(np.argmin(SA)), SA.shape)[0])
        action_kernel = action_candidates[ai]
        kernel = replace(kernel, action=action_kernel)
    cand: list[Kernel | None] = [None] if candidates is None else list(candidates)
    S = scores_of([kernel if g is None else replace(kernel, state=g) for g in cand])
    gi, li = np.unravel_index(int(np.argmin(S)), S.shape)
    return Selection(
        candidates=tuple(c for c in cand if c is not None),
        lambdas_paper=tuple(lams.tolist()),
        scores=tuple(map(tuple, S.tolist())),
        state_kernel=cand[gi],
        lambda_paper=float(lams[li]),
        subsample=n,
        action_candidates=tuple(action_candidates or ()),
        action_scores=() if SA is None else tuple(map(tuple, SA.tolist())),
        action_kernel=action_kernel,
    )


#: Factors × the per-dimension std of the states that :func:`select_per_dimension` tries
#: for each dimension: ratio √2 from 0.01 to 5.12 (the shared grid's factors are among
#: them; the top lets a dimension the next state does not depend on drop out).
DIMENSION_LENGTH_FACTORS = tuple(float(0.01 * 2.0 ** (k / 2)) for k in range(19))
#: Most coordinate sweeps of :func:`select_per_dimension`.
MAX_DIMENSION_SWEEPS = 3


def with_length_scales(state_kernel: Kernel, length_scales: Sequence[float]) -> Kernel | None:
    """A copy of a stationary state kernel with the given per-dimension length scales.

    A Gaussian, or a kernel with a ``length_scale`` field; None for any other kernel.
    One dimension gives a scalar length scale (as :func:`bandwidth_candidates` does).
    """
    ls = np.asarray(length_scales, dtype=float).reshape(-1)
    value: float | tuple[float, ...] = float(ls[0]) if ls.size == 1 else tuple(ls.tolist())
    if isinstance(state_kernel, Gaussian):
        return Gaussian.from_length_scale(value)
    if hasattr(state_kernel, "length_scale"):
        return replace(state_kernel, length_scale=value)
    return None


def select_per_dimension(
    transitions: Transitions,
    kernel: StateActionKernel,
    start: Selection,
    *,
    factors: Sequence[float] = DIMENSION_LENGTH_FACTORS,
    subsample: int = 1000,
    n_functions: int = 32,
    seed: int = 0,
    max_sweeps: int = MAX_DIMENSION_SWEEPS,
) -> Selection:
    """Refine a shared bandwidth choice to one length scale per dimension, jointly with λ.

    Coordinate descent on the closed-form leave-one-out error of
    :func:`select_regularization` (the same seeded subsample, test functions and λ grid
    ``start.lambdas_paper``): from the shared choice ``start.state_kernel`` (its factor of
    the states' std, moved to the nearest of ``factors``), each dimension in turn takes
    a line search along the grid ``factors`` (steps to the neighbouring factor, down then
    up, while the best score over λ falls), the others held; sweeps repeat until none
    moves (at most ``max_sweeps``).  Each sweep scores about ``d · (2 + steps)`` kernels
    (each kernel once), so its cost grows linearly with the dimension d.  A move is
    taken only when it lowers the score, so the result never scores worse than the
    start.

    In one dimension, or when the kernel has no length scale, ``start`` is returned
    unchanged (with ``dimension_factors`` recorded in 1-D): the per-dimension selection
    reduces to the shared one.

    Parameters
    ----------
    transitions : Transitions
    kernel : StateActionKernel
        The kernel the shared selection scored (its action kernel is kept).
    start : Selection
        The shared selection (:func:`select_regularization` with bandwidth candidates).
    factors : sequence of float
        Factors × the per-dimension std of the states tried for each dimension.

    Returns
    -------
    Selection
        ``start`` with ``state_kernel``, ``lambda_paper`` and the ``dimension_*`` fields
        of the refinement.
    """
    state = start.state_kernel
    d = transitions.state_dim
    ls0 = _length_scale_array(state, d)
    if ls0 is None:
        return start
    sd = np.std(transitions.states, axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    if d == 1:
        return replace(start, dimension_factors=(float(ls0[0] / sd[0]),))
    grid = np.asarray(factors, dtype=float)
    if grid.ndim != 1 or grid.size == 0 or np.any(grid <= 0):
        raise InputError(f"factors must be a non-empty sequence of numbers > 0, got {factors!r}")
    lams = np.asarray(start.lambdas_paper, dtype=float)
    X, A, G = _loo_sample(transitions, subsample, n_functions, seed)
    cache: dict[tuple[int, ...], np.ndarray] = {}

    def score(ix: tuple[int, ...]) -> np.ndarray:
        if ix not in cache:
            k = with_length_scales(state, grid[list(ix)] * sd)
            cache[ix] = _mean_loo([replace(kernel, state=k)], X, A, G, lams)[0]
        return cache[ix]

    log_grid = np.log(grid)
    current = tuple(int(np.argmin(np.abs(log_grid - np.log(f)))) for f in ls0 / sd)
    best = float(np.min(score(current)))
    for _ in range(max_sweeps):
        moved = False
        for j in range(d):
            # a line search along dimension j: step down or up the grid while it improves
            for step in (-1, 1):
                while 0 <= current[j] + step < grid.size:
                    trial = (*current[:j], current[j] + step, *current[j + 1 :])
                    s = float(np.min(score(trial)))
                    if s >= best:
                        break
                    best, current, moved = s, trial, True
        if not moved:
            break
    chosen = grid[list(current)]
    li = int(np.argmin(score(current)))
    return replace(
        start,
        state_kernel=with_length_scales(state, chosen * sd),
        lambda_paper=float(lams[li]),
        dimension_factors=tuple(float(f) for f in chosen),
        dimension_evaluations=len(cache),
        dimension_score=best,
    )


def _length_scale_array(kernel: Kernel | None, dim: int) -> np.ndarray | None:
    """The kernel's length scales broadcast to ``dim`` values, or None without any."""
    if isinstance(kernel, Gaussian):
        ls = np.sqrt(1.0 / (2.0 * np.asarray(kernel.gamma, dtype=float)))
    elif kernel is not None and isinstance(getattr(kernel, "length_scale", None), float | tuple):
        ls = np.asarray(kernel.length_scale, dtype=float)
    else:
        return None
    return np.broadcast_to(ls.reshape(-1), (dim,)).astype(float)


def bandwidth_candidates(state_kernel: Kernel, states: np.ndarray) -> list[Kernel] | None:
    """Copies of ``state_kernel`` with length scales ``DEFAULT_LENGTH_FACTORS`` × std.

    None if the kernel has no bandwidth parameter.
    """
    sd = np.std(states, axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    out: list[Kernel] = []
    for f in DEFAULT_LENGTH_FACTORS:
        ls = f * sd
        if isinstance(state_kernel, Gaussian):
            out.append(Gaussian.from_length_scale(float(ls[0]) if ls.size == 1 else tuple(ls)))
        elif hasattr(state_kernel, "length_scale"):
            value = float(ls[0]) if ls.size == 1 else tuple(ls.tolist())
            out.append(replace(state_kernel, length_scale=value))
        else:
            return None
    return out


def default_state_kernel(next_states: np.ndarray) -> Gaussian:
    """Gaussian kernel with length scale 0.1 × the per-dimension std of the next states."""
    sd = np.std(next_states, axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    return Gaussian.from_length_scale(
        tuple((0.1 * sd).tolist()) if sd.size > 1 else float(0.1 * sd[0])
    )
