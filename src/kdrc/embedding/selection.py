"""Selection of the embedding's regulariser λ and state-kernel bandwidth by closed-form
leave-one-out error, the bandwidth candidates, and the default state kernel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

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
    rng = np.random.default_rng(seed)
    m = transitions.m
    n = min(m, subsample)
    idx = np.sort(rng.choice(m, size=n, replace=False)) if n < m else np.arange(m)
    X, A, Xn = transitions.states[idx], transitions.actions[idx], transitions.next_states[idx]
    G = _test_functions(Xn, n_functions, rng)
    lams = np.asarray(lambdas_paper, dtype=float)

    def scores_of(kernels: list[StateActionKernel]) -> np.ndarray:
        out = []
        for k in kernels:
            groups = action_groups(k, A) or [np.arange(n)]
            per_row = [loo_scores(_pair_gram(k, X[ix], A[ix]), G[ix], n * lams) for ix in groups]
            out.append(np.concatenate(per_row).mean(axis=0) / G.shape[1])
        return np.asarray(out)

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
