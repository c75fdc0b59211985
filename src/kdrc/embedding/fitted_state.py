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

from kdrc.core.errors import ShapeError
from kdrc.core.transitions import Transitions
from kdrc.embedding.selection import Selection
from kdrc.kernels.base import StateActionKernel, kernel_from_dict, kernel_to_dict
from kdrc.kernels.features import approximation_from_dict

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
    }


def _selection_from_dict(d: Mapping) -> Selection:
    return Selection(
        candidates=tuple(kernel_from_dict(k) for k in d["candidates"]),
        lambdas_paper=tuple(float(x) for x in d["lambdas_paper"]),
        scores=tuple(tuple(float(x) for x in row) for row in d["scores"]),
        state_kernel=None if d["state_kernel"] is None else kernel_from_dict(d["state_kernel"]),
        lambda_paper=float(d["lambda_paper"]),
        subsample=int(d["subsample"]),
    )
