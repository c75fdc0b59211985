"""The conditional mean embedding (CME) estimator.

The CME of a transition law learned from m transitions ``(x_i, a_i, x_i^+)``
gives, at a query ``y = (x, a)``, weights

    beta(y) = (K_Y + lambda_eff I)^{-1} k_Y(Y, y),

so that ``E[f(X+) | y] ≈ sum_i beta_i(y) f(x_i^+)``.  Two conventions for the
regulariser are offered and must be named: ``"paper"`` (Theorem 2 of the
paper, ``lambda_eff = m lambda``) and ``"unscaled"`` (the paper's experiment,
``lambda_eff = lambda``).  The Gram matrix is factorised once (Cholesky) and
the factor is reused for every query, stage and radius.

Beside it: :mod:`kdrc.embedding.mmd` (mean embeddings, MMD),
:mod:`kdrc.embedding.gram` (Gram matrices, factors, the query Gram),
:mod:`kdrc.embedding.selection` (leave-one-out choice of λ and bandwidth) and
:mod:`kdrc.embedding.fitted_state` (the saved state's plain forms).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.transitions import Transitions
from kdrc.core.validation import as_matrix, check_is_fitted, positive
from kdrc.embedding.actions import choose_action_kernel, kernel_name, length_scale_of
from kdrc.embedding.base import BaseEstimator
from kdrc.embedding.fitted_state import FittedStateMixin
from kdrc.embedding.gram import (
    BlockCholesky,
    QueryGram,
    _pair_gram,
    action_groups,
    state_gram,
)
from kdrc.embedding.selection import (
    DEFAULT_LAMBDAS_PAPER,
    bandwidth_candidates,
    default_state_kernel,
    select_per_dimension,
    select_regularization,
)
from kdrc.kernels.base import (
    DEFAULT_BLOCK_BYTES,
    AutoAction,
    Kernel,
    StateActionKernel,
)
from kdrc.kernels.features import Approximation, FeatureCME, Nystrom, RandomFourier
from kdrc.kernels.lowrank import (
    DEFAULT_MAX_RANK_FRACTION,
    PairKernel,
    factorize_kernel,
)

Convention = Literal["unscaled", "paper"]
Bandwidth = Literal["auto", "shared", "per-dimension", "fixed"]

#: What ``bandwidth="auto"`` selects: ``"shared"`` (one factor × the states' std for all
#: dimensions) or ``"per-dimension"`` (:func:`kdrc.embedding.selection.select_per_dimension`).
#: ``"shared"``: on the double integrator of docs/accuracy.md the per-dimension LOO choice
#: has the larger value error (0.028 against 0.024).
AUTO_BANDWIDTH: Literal["shared", "per-dimension"] = "shared"


@dataclass(eq=False)
class ConditionalMeanEmbedding(FittedStateMixin, BaseEstimator):
    """Conditional mean embedding of a transition law, estimated from transitions.

    Follows scikit-learn's estimator contract: ``__init__`` only stores the
    parameters (they are checked by ``fit``), ``fit`` does the work and returns
    ``self``, fitted attributes end in ``_``; :meth:`get_params`,
    :meth:`set_params` and :func:`kdrc.embedding.clone` (or ``sklearn.base.clone``)
    work as in scikit-learn, and :func:`kdrc.embedding.check_is_fitted` tells a
    fitted embedding.  Equality is identity, as for scikit-learn estimators.
    :meth:`fitted_state` and :meth:`from_fitted_state` save and restore a fitted
    embedding without fitting again.

    Parameters
    ----------
    kernel : StateActionKernel, optional
        Kernel on state-action pairs.  Default: product of a Gaussian state
        kernel (length scale 0.1 × std of the next states) and the automatic
        action kernel (:class:`~kdrc.kernels.base.AutoAction`): a delta kernel
        when the data's actions are a few repeated values (holding the actions
        given to :meth:`fit`), else a Gaussian whose length scale the
        leave-one-out selection picks (:mod:`kdrc.embedding.actions`).  An
        ``AutoAction`` may also be given explicitly in a kernel.  Its state kernel
        is also the *output* kernel ``k_X`` that defines the RKHS of next-state
        functions (MMD, RKHS norms).
    regularization : float or "auto"
        λ > 0 in the named ``convention``, or ``"auto"``: chosen by closed-form
        leave-one-out error (see :func:`select_regularization`).
    convention : {"unscaled", "paper"}
        ``"unscaled"``: ``(K + λI)`` (the paper's experiment); ``"paper"``:
        ``(K + mλI)`` (Theorem 2).
    bandwidth : {"auto", "shared", "per-dimension", "fixed"} or None
        ``"shared"`` also selects the bandwidth of the state kernel *inside k_Y*
        (γ of a Gaussian, the length scale of a Laplacian or Matérn) by LOO, over
        length scales ``DEFAULT_LENGTH_FACTORS`` × the per-dimension std of the
        states (one factor for all dimensions); ``"per-dimension"`` refines that
        choice to one factor per dimension, jointly with λ, by coordinate descent on
        the same LOO error (:func:`~kdrc.embedding.selection.select_per_dimension`;
        in one dimension it is ``"shared"``).  ``"auto"`` (default) is
        :data:`AUTO_BANDWIDTH`.  Kernels without a bandwidth are kept.  The output
        kernel is unchanged.  ``"fixed"`` (the problem file's word) or None keeps
        the given bandwidth.
    normalize : bool
        Normalise the weights β(y) to sum to one (default True).  Without it,
        ridge shrinkage makes the weights sum to slightly less than one, and a
        safety value over N stages shrinks by that factor to the N-th power;
        see the README for the measured effect.  The paper does not normalise.
    selection_subsample : int
        Size of the random subsample used by the automatic selection.
    seed : int
        Seed of the subsample.
    factorization : {"auto", "dense"}
        Exact path only.  ``"auto"``: rank-revealing pivoted Cholesky, exact to a
        relative 1e-8 (:mod:`kdrc.kernels.lowrank`), dense Cholesky when the numerical
        rank is large; ``"dense"``: always the dense Cholesky (O(m³)).
    approximation : Nystrom or RandomFourier, optional
        Low-rank path (see :mod:`kdrc.kernels.features`): O(m r) memory, no m × m array
        is formed anywhere (embedding, RKHS norm, DP).  None: the exact path.
    output_kernel : Kernel, optional
        The kernel on next states whose RKHS the embedding lives in (it defines the
        MMD of the ambiguity sets).  None: the state kernel as given, before any
        bandwidth selection changes the one inside ``k_Y``.

    Attributes
    ----------
    transitions_ : Transitions
    kernel_ : StateActionKernel
        The kernel actually used (γ possibly selected; an automatic action kernel
        replaced by the one chosen).
    action_kernel_ : Kernel
        ``kernel_.action``: the action kernel used.
    action_length_scale_ : float, tuple of float or None
        Its length scale(s) (None for a delta or a kernel without one).
    action_rule_ : str
        How it was chosen, in words (``"delta: the data's actions take 2 distinct
        values, repeated"``, ``"gaussian: ..."``, or ``"given: ..."``); also in a
        result's ``metadata["action_kernel"]`` with the support check's counts.
    output_kernel_ : Kernel
        ``output_kernel``, or the state kernel as given.
    lambda_eff_ : float
        The value added to the Gram diagonal.
    regularization_ : float
        λ in the named convention.
    selection_ : Selection or None
    jitter_ : float
    rank_ : int or None
        Numerical rank of ``K_Y`` when the low-rank factorisation was used
        (exact to a relative 1e-8, see :mod:`kdrc.kernels.lowrank`), None if dense.
    order_ : ndarray or None
        For product kernels with a delta action kernel the data are held
        internally ordered by action, ``transitions_.subset(order_)``, so each
        block of ``K_Y`` is a contiguous slice.  Every public input and output
        (values, weights) stays in the order of ``transitions_``.
    """

    kernel: StateActionKernel | None = None
    regularization: float | Literal["auto"] = "auto"
    convention: Convention = "unscaled"
    bandwidth: Bandwidth | None = "auto"
    normalize: bool = True
    selection_subsample: int = 1000
    seed: int = 0
    approximation: Approximation | None = None
    factorization: Literal["auto", "dense"] = "auto"
    output_kernel: Kernel | None = None

    # -- fitting
    def _validate_params(self) -> None:
        """Check the parameters (at fit time: ``__init__`` and ``set_params`` only store them)."""
        if self.kernel is not None and not isinstance(self.kernel, StateActionKernel):
            raise InputError(
                f"kernel must be a StateActionKernel or None, got {type(self.kernel).__name__} "
                "(wrap a state kernel as StateActionKernel(state, Delta()))"
            )
        if self.output_kernel is not None and not isinstance(self.output_kernel, Kernel):
            raise InputError(
                f"output_kernel must be a kernel on states or None, got "
                f"{type(self.output_kernel).__name__}"
            )
        if self.convention not in ("unscaled", "paper"):
            raise InputError(f"convention must be 'unscaled' or 'paper', got {self.convention!r}")
        if self.regularization != "auto":
            if isinstance(self.regularization, str | bool) or self.regularization is None:
                raise InputError(
                    f"regularization must be a number > 0 or 'auto', got {self.regularization!r}"
                )
            positive(self.regularization, "regularization λ")
        if self.factorization not in ("auto", "dense"):
            raise InputError(f"factorization must be 'auto' or 'dense', got {self.factorization!r}")
        if self.bandwidth not in (None, "auto", "shared", "per-dimension", "fixed"):
            raise InputError(
                "bandwidth must be 'auto', 'shared', 'per-dimension', 'fixed' or None "
                f"(= 'fixed'), got {self.bandwidth!r}"
            )
        if not isinstance(self.normalize, bool | np.bool_):
            raise InputError(f"normalize must be True or False, got {self.normalize!r}")
        for name, low in (("selection_subsample", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
                raise InputError(f"{name} must be an integer >= {low}, got {v!r}")
        if self.approximation is not None and not isinstance(
            self.approximation, Nystrom | RandomFourier
        ):
            raise InputError(
                "approximation must be None, kdrc.Nystrom(...) or kdrc.RandomFourier(...), got "
                f"{type(self.approximation).__name__}"
            )

    def __sklearn_is_fitted__(self) -> bool:
        """Whether :meth:`fit` (or :meth:`from_fitted_state`) has completed."""
        return "_factor" in vars(self)

    def fit(self, transitions: Transitions, *, actions=None) -> ConditionalMeanEmbedding:
        """Fit the embedding to ``transitions`` (one Cholesky factorisation).

        Parameters are checked here.  A failed fit leaves the estimator unfitted.

        Parameters
        ----------
        transitions : Transitions
        actions : (M, p) array, optional
            The actions the embedding will be queried at (a problem's).  Used only by
            the automatic action kernel: data with a few repeated action values get a
            delta kernel only when these actions are among them
            (:func:`kdrc.embedding.actions.choose_action_kernel`).

        Returns
        -------
        self
        """
        self._reset_fitted()
        try:
            if actions is not None:
                actions = as_matrix(actions, "actions", transitions.action_dim)
            self._fit(transitions, actions)
        except BaseException:
            self._reset_fitted()
            raise
        return self

    def _set_action_attrs(self, rule: str | None) -> None:
        """``action_kernel_``, ``action_length_scale_`` and ``action_rule_`` from ``kernel_``."""
        ka = self.kernel_.action
        self.action_kernel_ = ka
        self.action_length_scale_ = length_scale_of(ka)
        self.action_rule_ = rule if rule is not None else f"given: {kernel_name(ka)}"

    def action_summary(self) -> dict:
        """The action kernel the fit used, in a JSON form: name, length scale, rule."""
        check_is_fitted(self)
        ls = self.action_length_scale_
        return {
            "kernel": kernel_name(self.action_kernel_),
            "length_scale": list(ls) if isinstance(ls, tuple) else ls,
            "rule": self.action_rule_,
        }

    def length_scales(self) -> dict:
        """The fitted kernels' length scales per dimension, in a JSON form.

        ``{"state": ..., "output": ..., "action": ..., "regularization": λ,
        "convention": ...}``: ``state`` is the state kernel inside ``k_Y`` (after any
        bandwidth selection; with ``"selection"``: ``"per-dimension"``, ``"shared"`` or
        ``"given"``, and ``"factors"``: its length scales over the states' std, where a
        selection chose them), ``output`` the output kernel ``k_X`` (the RKHS of the
        ambiguity sets), ``action`` the action kernel.  Each is ``{"kernel": name,
        "length_scale": [one per dimension] or None}`` (None for a delta kernel or one
        without a length scale; a Gaussian's is ``1 / sqrt(2 γ)``).  Recorded in a
        result's ``metadata["length_scales"]``.
        """
        check_is_fitted(self)
        tr = self.transitions_

        def one(kernel: Kernel, dim: int) -> dict:
            ls = length_scale_of(kernel)
            if ls is not None:
                arr = np.broadcast_to(np.asarray(ls, dtype=float).reshape(-1), (dim,))
                ls = [float(v) for v in arr]
            return {"kernel": kernel_name(kernel), "length_scale": ls}

        state = one(self.kernel_.state, tr.state_dim)
        sel = self.selection_
        state["selection"] = "given"
        if sel is not None and sel.dimension_factors:
            state["selection"] = "per-dimension" if tr.state_dim > 1 else "shared"
            state["factors"] = [float(f) for f in sel.dimension_factors]
        elif sel is not None and sel.candidates and state["length_scale"] is not None:
            sd = np.std(tr.states, axis=0)
            sd = np.where(sd > 0, sd, 1.0)
            state["selection"] = "shared"
            state["factors"] = [float(v) for v in np.asarray(state["length_scale"]) / sd]
        return {
            "state": state,
            "output": one(self.output_kernel_, tr.state_dim),
            "action": one(self.kernel_.action, tr.action_dim),
            "combine": self.kernel_.combine,
            "regularization": float(self.regularization_),
            "convention": self.convention,
        }

    def _fit(self, transitions: Transitions, actions: np.ndarray | None = None) -> None:
        self._validate_params()
        if not isinstance(transitions, Transitions):
            raise InputError("fit expects a kdrc.Transitions object")
        kernel = self.kernel or StateActionKernel(
            default_state_kernel(transitions.next_states), AutoAction()
        )
        if isinstance(kernel.state, AutoAction):
            raise InputError(
                "the automatic kernel ('auto') is an action kernel; give a state kernel "
                "(e.g. Gaussian) or None for the default"
            )
        action_rule = None
        action_cands: tuple = ()
        if isinstance(kernel.action, AutoAction):
            choice = choose_action_kernel(kernel.action, transitions.actions, actions)
            kernel = replace(kernel, action=choice.kernel)
            action_rule, action_cands = choice.rule, choice.candidates
        if kernel.state.dim is not None and kernel.state.dim != transitions.state_dim:
            raise ShapeError(
                f"the state kernel has dimension {kernel.state.dim}, the data's states have "
                f"dimension {transitions.state_dim}"
            )
        m = transitions.m
        self.output_kernel_ = kernel.state if self.output_kernel is None else self.output_kernel
        self.selection_ = None
        if self.regularization != "auto":
            lam = float(self.regularization)
            lam_eff = m * lam if self.convention == "paper" else lam
        rule = AUTO_BANDWIDTH if self.bandwidth == "auto" else self.bandwidth
        selects = rule in ("shared", "per-dimension")
        if self.regularization == "auto" or selects or action_cands:
            candidates = None
            if selects:
                candidates = bandwidth_candidates(kernel.state, transitions.states)
            lambdas = DEFAULT_LAMBDAS_PAPER if self.regularization == "auto" else (lam_eff / m,)
            sel = select_regularization(
                transitions,
                kernel,
                lambdas_paper=lambdas,
                candidates=candidates,
                action_candidates=action_cands,
                subsample=self.selection_subsample,
                seed=self.seed,
            )
            if rule == "per-dimension" and candidates is not None:
                base = (
                    kernel
                    if sel.action_kernel is None
                    else replace(kernel, action=sel.action_kernel)
                )
                sel = select_per_dimension(
                    transitions,
                    base,
                    sel,
                    subsample=self.selection_subsample,
                    seed=self.seed,
                )
            self.selection_ = sel
            if sel.action_kernel is not None:
                kernel = replace(kernel, action=sel.action_kernel)
            if sel.state_kernel is not None:
                kernel = replace(kernel, state=sel.state_kernel)
            if self.regularization == "auto":
                lam_eff = m * sel.lambda_paper
        self.kernel_ = kernel
        self._set_action_attrs(action_rule)
        self.lambda_eff_ = float(lam_eff)
        self.regularization_ = lam_eff / m if self.convention == "paper" else lam_eff
        self.transitions_ = transitions
        self.order_ = None
        if self.approximation is not None:
            X, A = transitions.states, transitions.actions
            self._X = X
            factor = FeatureCME.fit(self.approximation, kernel, X, A, lam_eff)
            self.jitter_ = 0.0
            self.rank_ = factor.rank
            self._ones_alpha = factor.coefficients(np.ones((m, 1))) if self.normalize else None
            self._factor = factor
            return
        groups = self._prepare_groups()
        X, A = self._X, self._internal(transitions.actions)
        pk = PairKernel(kernel, X.shape[1])
        Z = np.hstack([X, A])
        factors = tuple(
            factorize_kernel(
                pk,
                Z[ix],
                lam_eff,
                lambda ix=ix: _pair_gram(kernel, X[ix], A[ix]),
                max_rank_fraction=0.0
                if self.factorization == "dense"
                else DEFAULT_MAX_RANK_FRACTION,
                what="state-action Gram",
            )
            for ix in (groups or [slice(None)])
        )
        factor = BlockCholesky(None if groups is None else tuple(groups), factors)
        self.jitter_ = factor.jitter
        ranks = [f.rank for f in factors]
        self.rank_ = None if None in ranks else int(sum(ranks))
        self._ones_alpha = factor.solve(np.ones(m)) if self.normalize else None
        self._factor = factor

    def _prepare_groups(self) -> list[slice] | None:
        """Order the data by action (``order_``, ``_X``, ``_group_actions``) when ``K_Y`` is
        block diagonal over the actions; the contiguous blocks, or None."""
        transitions, m = self.transitions_, self.transitions_.m
        groups = action_groups(self.kernel_, transitions.actions)
        slices = None
        if groups is not None:
            # order the data by action so that each block is a contiguous slice
            order = np.concatenate(groups)
            if np.any(order != np.arange(m)):
                self.order_ = order
            sizes = np.cumsum([0] + [len(g) for g in groups])
            slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(sizes)]
        self._X = self._internal(transitions.states)
        if slices is not None:
            A = self._internal(transitions.actions)
            self._group_actions = np.stack([A[g.start] for g in slices])
        return slices

    # -- queries
    @property
    def m(self) -> int:
        check_is_fitted(self)
        return self.transitions_.m

    def query_gram(self, states, max_bytes: int = DEFAULT_BLOCK_BYTES) -> QueryGram:
        """State-kernel Gram ``k_X^in(states, X)`` (n, m) between queries and data states.

        Together with the action kernel it gives every ``k_Y(Y, (x, a))``; the
        dynamic programme computes it once and reuses it across stages and radii.
        On the low-rank path it holds the query features (n, r) instead.
        """
        check_is_fitted(self)
        Q = as_matrix(states, "states", self.transitions_.state_dim)
        if isinstance(self._factor, FeatureCME):
            return QueryGram(None, self._factor.state_map.transform(Q, max_bytes), self.m, states=Q)
        return QueryGram(state_gram(self.kernel_.state, Q, self._X, max_bytes), states=Q)

    def query_bytes(self, n: int) -> int:
        """Bytes of the query Gram (or query features) of ``n`` query states."""
        check_is_fitted(self)
        width = self._factor.state_map.dim if isinstance(self._factor, FeatureCME) else self.m
        return 8 * n * width

    def solve(self, values: np.ndarray) -> np.ndarray:
        """``(K_Y + λ_eff I)^{-1} values`` with the stored factor (internal data order)."""
        check_is_fitted(self)
        return self._factor.solve(values)

    def _internal(self, V: np.ndarray) -> np.ndarray:
        return V if self.order_ is None else V[self.order_]

    def expect(
        self, values, states=None, actions=None, *, gram: np.ndarray | QueryGram | None = None
    ) -> np.ndarray:
        """Estimated conditional expectations ``Σ_i β_i(x, a) f(x_i^+)``.

        Parameters
        ----------
        values : (m,) or (m, R) array
            ``f`` at the data's next states, in the order of ``transitions_``
            (one column per function).
        states : (n, d) array, optional
            Query states (or give ``gram``).
        actions : (M, p) array
            Query actions; every state is paired with every action.
        gram : array or QueryGram, optional
            ``query_gram(states)``; wrap it in :class:`QueryGram` to reuse it
            across calls (the weight sums used by ``normalize`` are then
            computed once).

        Returns
        -------
        (n, M) or (n, M, R) array
        """
        check_is_fitted(self)
        V = np.asarray(values, dtype=float)
        squeeze = V.ndim == 1
        V = V.reshape(V.shape[0], -1)
        if V.shape[0] != self.m:
            raise ShapeError(f"values has {V.shape[0]} rows, the embedding has {self.m} samples")
        if gram is None:
            if states is None:
                raise InputError("give states or gram")
            gram = self.query_gram(states)
        if actions is None:
            raise InputError("give the query actions")
        qg = gram if isinstance(gram, QueryGram) else QueryGram(np.asarray(gram))
        acts = as_matrix(actions, "actions", self.transitions_.action_dim)
        if acts.shape[0] == 0:
            raise InputError("empty action set")
        if isinstance(self._factor, FeatureCME):
            fc = self._factor
            out = fc.evaluate(qg.features, acts, fc.coefficients(V))
            ones_of = lambda: fc.evaluate(qg.features, acts, self._ones_alpha)[..., 0]  # noqa: E731
        else:
            out = self._expect_alpha(self.solve(self._internal(V)), qg.matrix, acts)
            ones_of = lambda: self._expect_alpha(  # noqa: E731
                self._ones_alpha[:, None], qg.matrix, acts
            )[..., 0]
        if self.normalize:
            key = ("sums", acts.tobytes())
            if key not in qg.cache:
                qg.cache[key] = _safe_denominator(ones_of())
            out = out / qg.cache[key][..., None]
        return out[..., 0] if squeeze else out

    def _expect_alpha(self, alpha: np.ndarray, gram: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``k_Y(Y, (q, a_j))^T alpha`` for all queries q and actions j: (n, M, R)."""
        M, R = actions.shape[0], alpha.shape[1]
        groups = self._factor.groups
        if groups is not None:
            # product with a delta action kernel: only the block of action j contributes
            out = np.zeros((gram.shape[0], M, R))
            for j, a in enumerate(actions):
                hit = np.flatnonzero(np.all(self._group_actions == a, axis=1))
                if hit.size:
                    sl = groups[int(hit[0])]
                    out[:, j, :] = gram[:, sl] @ alpha[sl]
            return out
        KA = self.kernel_.action.matrix(actions, self.transitions_.actions)
        if self.kernel_.combine == "product":
            W = (KA.T[:, :, None] * alpha[:, None, :]).reshape(alpha.shape[0], M * R)
            return (gram @ W).reshape(gram.shape[0], M, R)
        base = gram @ alpha  # (n, R)
        return base[:, None, :] + (KA @ alpha)[None, :, :]

    def _feature_weights(self, gram: QueryGram, Aq: np.ndarray) -> np.ndarray:
        import scipy.linalg as sla

        fc = self._factor
        FAq = fc.action_map.transform(Aq)
        n = gram.features.shape[0]
        B = np.empty((n, Aq.shape[0], self.m))
        for j in range(Aq.shape[0]):
            if fc.combine == "product":
                phi = np.einsum("ns,t->nst", gram.features, FAq[j]).reshape(n, -1)
            else:
                phi = np.hstack([gram.features, np.repeat(FAq[j][None], n, 0)])
            W = sla.cho_solve(fc.inner, phi.T, check_finite=False)
            B[:, j, :] = fc.data_features_times(W).T
        if self.normalize:
            B = B / _safe_denominator(B.sum(axis=2))[..., None]
        return B

    def effective_sizes(self, actions, *, gram: np.ndarray | QueryGram, block: int = 512):
        """Kish effective sample size ``(Σ_i β_i)² / Σ_i β_i²`` at every query and action.

        Without the (n, M, m) array of :meth:`weights`: queries are taken ``block`` at a
        time and, for a product with a delta action kernel, each action's weights are
        solved in its own block of ``K_Y`` only.  The size does not depend on the
        normalisation of the weights; it is 0 where every weight is 0.

        Returns
        -------
        (n, M) array
        """
        check_is_fitted(self)
        qg = gram if isinstance(gram, QueryGram) else QueryGram(np.asarray(gram))
        acts = as_matrix(actions, "actions", self.transitions_.action_dim)
        n, M = qg.shape[0], acts.shape[0]
        s1, s2 = np.zeros((n, M)), np.zeros((n, M))
        groups = None if isinstance(self._factor, FeatureCME) else self._factor.groups
        for lo in range(0, n, block):
            sl = slice(lo, min(n, lo + block))
            if groups is None:
                if qg.matrix is not None:
                    part = QueryGram(qg.matrix[sl])
                else:
                    part = QueryGram(None, qg.features[sl], qg.m)
                W = self.weights(None, acts, gram=part)
                s1[sl] = W.sum(axis=2)
                s2[sl] = np.einsum("nam,nam->na", W, W)
                continue
            G = qg.matrix[sl]
            for j, a in enumerate(acts):
                hit = np.flatnonzero(np.all(self._group_actions == a, axis=1))
                if not hit.size:
                    continue
                g = int(hit[0])
                B = self._factor.factors[g].solve(G[:, groups[g]].T)  # (m_g, block)
                s1[sl, j] = B.sum(axis=0)
                s2[sl, j] = np.einsum("ib,ib->b", B, B)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(s2 > 0, s1 * s1 / np.where(s2 > 0, s2, 1.0), 0.0)

    def weight_bytes(self, n: int, actions: int) -> int:
        """Bytes of :meth:`weight_blocks` at ``n`` queries and ``actions`` actions.

        ``8 n m`` for a product with a delta action kernel on the exact path (each
        action's weights live on its own block of the data: the size of the query
        Gram); ``8 n M m`` otherwise.
        """
        check_is_fitted(self)
        groups = None if isinstance(self._factor, FeatureCME) else self._factor.groups
        return 8 * int(n) * self.m * (1 if groups is not None else int(actions))

    def weight_blocks(
        self, actions, *, gram: np.ndarray | QueryGram, block: int = 512, dtype=np.float64
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """The weights β(x, a) at every query, action by action, sample-major.

        For action j: ``(idx, B)`` with ``idx`` the data indices (order of
        ``transitions_``) the weights can be nonzero on and ``B`` (len(idx), n) the
        weights there (normalised when ``normalize``), so that
        ``expect(values)[:, j] == B.T @ values[idx]`` (to rounding).  For a product with
        a delta action kernel each action's weights are solved in its own block of
        ``K_Y`` only (``idx`` the transitions that took it; empty when none did) and
        the blocks together hold ``8 n m`` bytes (:meth:`weight_bytes`), the query
        Gram's size; queries are solved ``block`` at a time.  No inverse is formed.
        ``dtype``: of the stored ``B`` (each block is solved and normalised in float64,
        then stored: ``np.float32`` halves the memory, at a relative 6e-8 per weight).
        """
        check_is_fitted(self)
        qg = gram if isinstance(gram, QueryGram) else QueryGram(np.asarray(gram))
        acts = as_matrix(actions, "actions", self.transitions_.action_dim)
        n, M, m = qg.shape[0], acts.shape[0], self.m
        groups = None if isinstance(self._factor, FeatureCME) else self._factor.groups
        out: list[tuple[np.ndarray, np.ndarray]] = []
        if groups is None:
            Bs = [np.empty((m, n), dtype=dtype) for _ in range(M)]
            for lo in range(0, n, block):
                sl = slice(lo, min(n, lo + block))
                if qg.matrix is not None:
                    part = QueryGram(qg.matrix[sl])
                else:
                    part = QueryGram(None, qg.features[sl], qg.m)
                W = self.weights(None, acts, gram=part)  # (rows, M, m), public order
                for j in range(M):
                    Bs[j][:, sl] = W[:, j, :].T
            return [(np.arange(m), B) for B in Bs]
        order = np.arange(m) if self.order_ is None else self.order_
        for a in acts:
            hit = np.flatnonzero(np.all(self._group_actions == a, axis=1))
            if not hit.size:
                out.append((np.empty(0, dtype=np.int64), np.zeros((0, n), dtype=dtype)))
                continue
            g = int(hit[0])
            cols = groups[g]
            B = np.empty((cols.stop - cols.start, n), dtype=dtype)
            for lo in range(0, n, block):
                sl = slice(lo, min(n, lo + block))
                part = self._factor.factors[g].solve(qg.matrix[sl, cols].T)
                if self.normalize:
                    part /= _safe_denominator(part.sum(axis=0))[None, :]
                B[:, sl] = part
            out.append((order[cols], B))
        return out

    def weights(self, states, actions, *, gram: np.ndarray | None = None) -> np.ndarray:
        """CME weights β(x, a) for every query state and action: (n, M, m).

        Forms an (n·M, m) array; prefer :meth:`expect` for large queries.
        """
        check_is_fitted(self)
        if gram is None:
            gram = self.query_gram(states)
        if isinstance(self._factor, FeatureCME):
            return self._feature_weights(gram, as_matrix(actions, "actions"))
        gram = gram.matrix if isinstance(gram, QueryGram) else np.asarray(gram)
        Aq = as_matrix(actions, "actions", self.transitions_.action_dim)
        KA = self.kernel_.action.matrix(Aq, self._internal(self.transitions_.actions))
        M = KA.shape[0]
        if self.kernel_.combine == "product":
            rhs = gram[:, None, :] * KA[None, :, :]
        else:
            rhs = gram[:, None, :] + KA[None, :, :]
        n, m = gram.shape
        B = self.solve(rhs.reshape(n * M, m).T).T.reshape(n, M, m)
        if self.normalize:
            B = B / _safe_denominator(B.sum(axis=2))[..., None]
        if self.order_ is not None:
            out = np.empty_like(B)
            out[..., self.order_] = B
            B = out
        return B

    def effective_sample_size(
        self, states, actions, *, gram: np.ndarray | QueryGram | None = None, block: int = 256
    ) -> np.ndarray:
        """Kish effective sample size of the weights, ``(Σ_i β_i)² / Σ_i β_i²``: (n, M).

        The number of transitions the estimate at ``(x, a)`` effectively averages
        (m for equal weights, 1 for a single transition; below 1 when negative
        weights cancel).  Far from the data the weights concentrate on the few
        nearest transitions and it falls towards 1 (see :func:`kdrc.solve`, which
        warns below :data:`kdrc.control.dp.MIN_EFFECTIVE_SAMPLES`).  It is
        :meth:`effective_sizes` at these states: ``block`` states at a time, and for a
        product kernel with a delta action kernel only the block of the transitions
        that took each action is solved.

        Parameters
        ----------
        states : (n, d) array
            Query states (or give ``gram``, their :meth:`query_gram`).
        actions : (M, p) array
        gram : array or QueryGram, optional

        Returns
        -------
        (n, M) array
        """
        check_is_fitted(self)
        if gram is None:
            gram = self.query_gram(states)
        return self.effective_sizes(actions, gram=gram, block=block)


def _safe_denominator(s: np.ndarray) -> np.ndarray:
    return np.where(np.abs(s) > 1e-12, s, np.where(s >= 0, 1e-12, -1e-12))
