"""The parts of a fitted embedding's saved state that are not the estimator's own.

Used by :meth:`kdrc.embedding.cme.ConditionalMeanEmbedding.fitted_state` and
``from_fitted_state``: the state's version, array and shape checks, the digest of
the transitions, and plain (JSON) forms of the state-action kernel, the parameters
and the selection's outcome.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.transitions import Transitions
from kdrc.core.validation import check_is_fitted
from kdrc.embedding.gram import BlockCholesky, _dense_block
from kdrc.embedding.selection import Selection
from kdrc.kernels.base import StateActionKernel, kernel_from_dict, kernel_to_dict
from kdrc.kernels.features import FeatureCME, FeatureMap, approximation_from_dict
from kdrc.kernels.lowrank import DenseSolver, LowRankSolver

#: Version of the dictionary :meth:`ConditionalMeanEmbedding.fitted_state` returns.
STATE_VERSION = 1


def _array(x: Any) -> np.ndarray | None:
    return None if x is None else np.asarray(x)


def _rows(x: Any, rows: int, what: str) -> np.ndarray:
    """``x`` as a 2-D array with ``rows`` rows, else :class:`ShapeError` naming ``what``."""
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[0] != rows:
        raise ShapeError(f"the fitted state's {what} has shape {a.shape}, expected {rows} rows")
    return a


def _transitions_digest(tr: Transitions) -> str:
    """SHA-256 of the transition arrays (their shapes and float64 values)."""
    h = hashlib.sha256()
    for arr in (tr.states, tr.actions, tr.next_states):
        a = np.ascontiguousarray(arr, dtype=np.float64)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _pair_kernel_to_dict(kernel: StateActionKernel) -> dict:
    return {
        "state": kernel_to_dict(kernel.state),
        "action": kernel_to_dict(kernel.action),
        "combine": kernel.combine,
    }


def _pair_kernel_from_dict(d: Mapping) -> StateActionKernel:
    return StateActionKernel(
        kernel_from_dict(d["state"]), kernel_from_dict(d["action"]), d["combine"]
    )


def _params_to_plain(params: Mapping[str, Any]) -> dict:
    out = dict(params)
    if out["kernel"] is not None:
        out["kernel"] = _pair_kernel_to_dict(out["kernel"])
    if out["approximation"] is not None:
        out["approximation"] = dataclasses.asdict(out["approximation"])
    if out.get("output_kernel") is not None:
        out["output_kernel"] = kernel_to_dict(out["output_kernel"])
    if isinstance(out["normalize"], np.bool_):
        out["normalize"] = bool(out["normalize"])
    for k in ("selection_subsample", "seed"):
        out[k] = int(out[k])
    if out["regularization"] != "auto":
        out["regularization"] = float(out["regularization"])
    return out


def _params_from_plain(d: Mapping[str, Any]) -> dict:
    out = dict(d)
    if out.get("kernel") is not None:
        out["kernel"] = _pair_kernel_from_dict(out["kernel"])
    if out.get("approximation") is not None:
        out["approximation"] = approximation_from_dict(dict(out["approximation"]))
    if out.get("output_kernel") is not None:
        out["output_kernel"] = kernel_from_dict(out["output_kernel"])
    return out


def _selection_to_dict(sel: Selection) -> dict:
    return {
        "candidates": [kernel_to_dict(k) for k in sel.candidates],
        "lambdas_paper": [float(x) for x in sel.lambdas_paper],
        "scores": [[float(x) for x in row] for row in sel.scores],
        "state_kernel": None if sel.state_kernel is None else kernel_to_dict(sel.state_kernel),
        "lambda_paper": float(sel.lambda_paper),
        "subsample": int(sel.subsample),
        "action_candidates": [kernel_to_dict(k) for k in sel.action_candidates],
        "action_scores": [[float(x) for x in row] for row in sel.action_scores],
        "action_kernel": None if sel.action_kernel is None else kernel_to_dict(sel.action_kernel),
        "dimension_factors": [float(x) for x in sel.dimension_factors],
        "dimension_evaluations": int(sel.dimension_evaluations),
        "dimension_score": None if sel.dimension_score is None else float(sel.dimension_score),
    }


def _selection_from_dict(d: Mapping) -> Selection:
    return Selection(
        candidates=tuple(kernel_from_dict(k) for k in d["candidates"]),
        lambdas_paper=tuple(float(x) for x in d["lambdas_paper"]),
        scores=tuple(tuple(float(x) for x in row) for row in d["scores"]),
        state_kernel=None if d["state_kernel"] is None else kernel_from_dict(d["state_kernel"]),
        lambda_paper=float(d["lambda_paper"]),
        subsample=int(d["subsample"]),
        action_candidates=tuple(kernel_from_dict(k) for k in d.get("action_candidates", ())),
        action_scores=tuple(tuple(float(x) for x in row) for row in d.get("action_scores", ())),
        action_kernel=None
        if d.get("action_kernel") is None
        else kernel_from_dict(d["action_kernel"]),
        dimension_factors=tuple(float(x) for x in d.get("dimension_factors", ())),
        dimension_evaluations=int(d.get("dimension_evaluations", 0)),
        dimension_score=None if d.get("dimension_score") is None else float(d["dimension_score"]),
    )


class FittedStateMixin:
    """Saving and restoring a fitted :class:`~kdrc.embedding.cme.ConditionalMeanEmbedding`
    without fitting it again (the methods are the embedding's; they live here, beside
    the helpers that encode its state)."""

    def fitted_state(self, *, dense_factors: bool = False) -> dict[str, Any]:
        """Everything :meth:`from_fitted_state` needs to restore this fitted embedding.

        What is stored: the parameters, the fitted attributes (kernel and λ
        used, the selection's outcome, rank, jitter, the data order, the weight
        sums) and the factorisation of ``K_Y + λ_eff I`` when it is low-rank —
        per block the pivoted-Cholesky factor F (m_g × r_g) and the Cholesky
        factor of the r_g × r_g inner matrix, or on the approximation path the
        feature maps, the data's features (m × r) and the inner factor: O(m r)
        numbers, restored as they are, so the restored embedding gives the
        same numbers bit for bit.

        A dense Cholesky factor (m_g × m_g per block) is not stored unless
        ``dense_factors``: restoring rebuilds that block's Gram matrix and
        factorises it with the saved λ_eff and jitter (the arithmetic of
        :meth:`fit`, so the same numbers).  Measured on the TCL example at
        m = 7000 (two action blocks of 3500, one shared 2-core machine):
        low-rank (rank 217), the stored factors add 6.1 MB to ``result.npz``
        (2.8 → 8.9 MB) and restore in 0.17 s against 0.31 s to refit; dense
        (``factorization="dense"``), the two lower triangles are 196 MB (97 MB
        compressed, 3.3 s more to save) and load in 1.3 s (0.3 s uncompressed)
        against 5.4 s to rebuild from the Gram matrix.  A 35× larger result
        folder for about 4 s per load — of a load that also refactorises the
        MMD ball's dense RKHS norm (about 10 s there) — is not the default.

        Parameters
        ----------
        dense_factors : bool
            Also store dense Cholesky factors (lower triangles, m_g × m_g each).

        Returns
        -------
        dict
            Every value is a numpy array or a JSON value (str, number, bool,
            None, list, dict), so that arrays can go into an ``.npz`` file and
            the rest into JSON.

        Raises
        ------
        NotFittedError
            The embedding is not fitted.
        """
        check_is_fitted(self)
        sel = self.selection_
        state: dict[str, Any] = {
            "state_version": STATE_VERSION,
            "m": int(self.transitions_.m),
            "transitions_sha256": _transitions_digest(self.transitions_),
            "params": _params_to_plain(self.get_params(deep=False)),
            "kernel_": _pair_kernel_to_dict(self.kernel_),
            "output_kernel_": kernel_to_dict(self.output_kernel_),
            "lambda_eff_": float(self.lambda_eff_),
            "regularization_": float(self.regularization_),
            "jitter_": float(self.jitter_),
            "rank_": None if self.rank_ is None else int(self.rank_),
            "selection_": None if sel is None else _selection_to_dict(sel),
            "action_rule_": self.action_rule_,
        }
        if self.order_ is not None:
            state["order_"] = np.asarray(self.order_)
        if self._ones_alpha is not None:
            state["ones_alpha"] = np.asarray(self._ones_alpha)
        f = self._factor
        if isinstance(f, FeatureCME):
            state["factor"] = "features"
            state["combine"] = f.combine
            state["lam"] = float(f.lam)
            state["inner_lower"] = bool(f.inner[1])
            state["inner"] = f.inner[0]
            state["FX"], state["FA"] = f.FX, f.FA
            for name, fm in (("state_map", f.state_map), ("action_map", f.action_map)):
                state[f"{name}.kind"] = fm.kind
                state[f"{name}.kernel"] = kernel_to_dict(fm.kernel)
                state[f"{name}.W"] = fm.W
                if fm.landmarks is not None:
                    state[f"{name}.landmarks"] = fm.landmarks
                if fm.b is not None:
                    state[f"{name}.b"] = fm.b
            return state
        state["factor"] = "blocks"
        state["groups"] = None if f.groups is None else [[g.start, g.stop] for g in f.groups]
        blocks = []
        for i, b in enumerate(f.factors):
            if isinstance(b, LowRankSolver):
                blocks.append(
                    {
                        "kind": "low-rank",
                        "lam": float(b.lam),
                        "residual_trace": float(b.residual_trace),
                        "jitter": float(b.jitter),
                        "lower": bool(b.inner[1]),
                    }
                )
                state[f"block{i}.F"], state[f"block{i}.inner"] = b.F, b.inner[0]
            else:
                blocks.append(
                    {
                        "kind": "dense",
                        "lam": float(b.lam),
                        "jitter": float(b.jitter),
                        "lower": bool(b.factor[1]),
                    }
                )
                if dense_factors:
                    c = b.factor[0]
                    state[f"block{i}.factor"] = np.tril(c) if b.factor[1] else np.triu(c)
        state["blocks"] = blocks
        return state

    @classmethod
    def from_fitted_state(cls, transitions: Transitions, state: Mapping[str, Any]) -> Any:
        """A fitted embedding restored from :meth:`fitted_state`, without fitting.

        Nothing is selected or factorised again except dense blocks whose
        factor was not stored (rebuilt with the saved λ_eff and jitter, see
        :meth:`fitted_state`); queries then give the same numbers as the
        embedding that was saved.

        Parameters
        ----------
        transitions : Transitions
            The transitions the embedding was fitted to (checked by a digest).
        state : mapping
            From :meth:`fitted_state` (arrays may be read back from a file).

        Raises
        ------
        InputError
            The state is of another version, incomplete, or inconsistent.
        ShapeError
            It belongs to other transitions.
        """
        if not isinstance(transitions, Transitions):
            raise InputError("from_fitted_state expects kdrc.Transitions")
        try:
            return cls._restore(transitions, state)
        except KeyError as exc:
            raise InputError(f"the fitted state lacks {exc.args[0]!r}") from None

    @classmethod
    def _restore(cls, transitions: Transitions, state: Mapping[str, Any]) -> Any:
        version = state.get("state_version")
        if version != STATE_VERSION:
            raise InputError(
                f"fitted state version {version!r}; this kdrc reads version {STATE_VERSION}"
            )
        m = transitions.m
        if int(state["m"]) != m or state["transitions_sha256"] != _transitions_digest(transitions):
            raise ShapeError(
                f"the fitted state belongs to other transitions ({state['m']} of them; these are "
                f"{m}, or their values differ)"
            )
        cme = cls(**_params_from_plain(state["params"]))
        cme._validate_params()
        cme.kernel_ = _pair_kernel_from_dict(state["kernel_"])
        cme.output_kernel_ = kernel_from_dict(state["output_kernel_"])
        cme.lambda_eff_ = float(state["lambda_eff_"])
        cme.regularization_ = float(state["regularization_"])
        cme.jitter_ = float(state["jitter_"])
        cme.rank_ = None if state["rank_"] is None else int(state["rank_"])
        sel = state["selection_"]
        cme.selection_ = None if sel is None else _selection_from_dict(sel)
        cme._set_action_attrs(state.get("action_rule_"))
        cme.transitions_ = transitions
        cme.order_ = None
        ones = state.get("ones_alpha")
        if (ones is None) == bool(cme.normalize):
            raise InputError("the fitted state's weight sums do not match its normalize setting")
        if state["factor"] == "features":
            if cme.approximation is None:
                raise InputError("the fitted state has features but no approximation")
            cme._X = transitions.states
            maps = {}
            for name in ("state_map", "action_map"):
                maps[name] = FeatureMap(
                    state[f"{name}.kind"],
                    kernel_from_dict(state[f"{name}.kernel"]),
                    _array(state.get(f"{name}.landmarks")),
                    _array(state[f"{name}.W"]),
                    _array(state.get(f"{name}.b")),
                )
            FX = _rows(state["FX"], m, "the data's state features")
            FA = _rows(state["FA"], m, "the data's action features")
            factor: FeatureCME | BlockCholesky = FeatureCME(
                maps["state_map"],
                maps["action_map"],
                FX,
                FA,
                str(state["combine"]),
                float(state["lam"]),
                (_array(state["inner"]), bool(state["inner_lower"])),
            )
        elif state["factor"] == "blocks":
            if cme.approximation is not None:
                raise InputError("the fitted state has no features but an approximation")
            slices = cme._prepare_groups()  # the data order by action, as fit made it
            groups, order = state["groups"], _array(state.get("order_"))
            saved = None if groups is None else [slice(int(a), int(b)) for a, b in groups]
            same_order = (order is None and cme.order_ is None) or (
                order is not None and cme.order_ is not None and np.array_equal(order, cme.order_)
            )
            if saved != slices or not same_order:
                raise InputError("the fitted state's blocks do not match the data's actions")
            X, A = cme._X, cme._internal(transitions.actions)
            blocks = saved or [slice(0, m)]
            if len(state["blocks"]) != len(blocks):
                raise InputError(
                    f"the fitted state has {len(state['blocks'])} factor(s) for {len(blocks)} "
                    "block(s)"
                )
            factors = []
            for i, (meta, ix) in enumerate(zip(state["blocks"], blocks, strict=True)):
                lam, jitter, lower = float(meta["lam"]), float(meta["jitter"]), bool(meta["lower"])
                size = ix.stop - ix.start
                if meta["kind"] == "low-rank":
                    F = _rows(state[f"block{i}.F"], size, f"block {i}'s factor")
                    inner = (_array(state[f"block{i}.inner"]), lower)
                    factors.append(
                        LowRankSolver(F, lam, inner, float(meta["residual_trace"]), jitter)
                    )
                elif meta["kind"] != "dense":
                    raise InputError(f"unknown factor kind {meta['kind']!r} of block {i}")
                elif f"block{i}.factor" in state:
                    c = _rows(state[f"block{i}.factor"], size, f"block {i}'s dense factor")
                    factors.append(DenseSolver((c, lower), lam, jitter))
                else:
                    factors.append(_dense_block(cme.kernel_, X[ix], A[ix], lam, jitter))
            factor = BlockCholesky(None if saved is None else tuple(saved), tuple(factors))
        else:
            raise InputError(f"unknown factor kind {state['factor']!r} in the fitted state")
        cme._ones_alpha = None if ones is None else _array(ones)
        cme._factor = factor
        return cme
