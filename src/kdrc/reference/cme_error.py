"""The exact RKHS error of a fitted conditional mean embedding (:func:`embedding_error`)."""

from __future__ import annotations

import numpy as np

from kdrc.core.errors import InputError
from kdrc.core.validation import as_matrix, check_is_fitted
from kdrc.reference._axes import _marginals, _means


def embedding_error(cme, system, states, actions, *, block: int = 2048) -> np.ndarray:
    """Exact RKHS distance between the estimated and the true conditional mean embedding.

    ``‖ψ̂(x, a) − ψ(x, a)‖_H`` for every query state ``x`` and action ``a``, where
    ``ψ̂(x, a) = Σ_i β_i(x, a) φ(x⁺_i)`` is the fitted embedding and ``ψ(x, a) =
    E[φ(X⁺) | x, a]`` the true one.  This is the quantity the MMD radius is meant to
    bound (the true law lies in the ball exactly when it is at most ε).  In closed
    form for a Gaussian output kernel ``exp(−Σ_d γ_d (x_d − y_d)²)`` and an
    additive noise with independent normal coordinates ``N(μ_d, σ_d²)``,
    ``X⁺ = f(x, a) + w``:

        ‖ψ̂ − ψ‖² = βᵀ L β − 2 βᵀ g + c,
        g_i = Π_d (1 + 2γ_dσ_d²)^{−1/2} exp(−γ_d (x⁺_{i,d} − f_d − μ_d)² / (1 + 2γ_dσ_d²)),
        c = Π_d (1 + 4γ_dσ_d²)^{−1/2},

    with ``L`` the output Gram of the next states (evaluated in blocks of
    ``block`` columns, never stored whole).

    Parameters
    ----------
    cme : ConditionalMeanEmbedding
        Fitted, with a :class:`~kdrc.kernels.base.Gaussian` output kernel.
    system
        Additive-noise system with ``mean_next`` and normal noise coordinates
        (``system.noise`` a frozen ``scipy.stats.norm``, or ``noise.marginals``).
    states : (n, d) array
    actions : (M, p) array

    Returns
    -------
    (n, M) array
    """
    from kdrc.kernels.base import Gaussian

    check_is_fitted(cme)
    kernel = cme.output_kernel_
    if not isinstance(kernel, Gaussian):
        raise InputError(
            f"embedding_error needs a Gaussian output kernel, got {type(kernel).__name__}"
        )
    tr = cme.transitions_
    d = tr.state_dim
    X = as_matrix(states, "states", d)
    A = as_matrix(actions, "actions", tr.action_dim)
    marg = _marginals(system, d)
    for k, mg in enumerate(marg):
        if getattr(getattr(mg, "dist", None), "name", None) != "norm":
            raise InputError(f"embedding_error needs normal noise; coordinate {k} is not")
    loc = np.array([float(mg.mean()) for mg in marg])
    var = np.array([float(mg.var()) for mg in marg])
    gamma = np.broadcast_to(np.asarray(kernel.gamma, dtype=float), (d,))
    Xn = tr.next_states
    B = cme.weights(X, A)  # (n, M, m)
    n, M, m = B.shape
    Bf = B.reshape(n * M, m)
    quad = np.zeros(n * M)
    for start in range(0, m, int(block)):
        sl = slice(start, min(start + int(block), m))
        L = kernel.matrix(Xn, Xn[sl])  # (m, b)
        quad += np.einsum("qb,qb->q", Bf @ L, Bf[:, sl])
    # g is a Gaussian kernel with γ_d / (1 + 2γ_dσ_d²) between the means and the next states
    s2 = 1.0 + 2.0 * gamma * var
    smoothed = Gaussian(tuple((gamma / s2).tolist()))
    cross = np.empty((n, M))
    for j in range(M):
        mu = _means(system, X, A[j]) + loc  # (n, d)
        for start in range(0, n, int(block)):
            sl = slice(start, min(start + int(block), n))
            cross[sl, j] = np.einsum("bm,bm->b", B[sl, j], smoothed.matrix(mu[sl], Xn))
    cross /= np.sqrt(np.prod(s2))
    c = 1.0 / np.sqrt(np.prod(1.0 + 4.0 * gamma * var))
    err2 = quad.reshape(n, M) - 2.0 * cross + c
    return np.sqrt(np.maximum(err2, 0.0))
