"""Saving and loading an :class:`~kdrc.control.additive.AdditiveResult` (a folder), atomically.

The folder has the layout of a :class:`~kdrc.control.result.DPResult`'s
(:mod:`kdrc.control.store`): ``values.csv`` (one "radius", 0), ``result.npz``,
``problem.toml`` (the resolved problem file, ``[embedding] noise = "additive"``),
``metadata.json``, the figures, ``transitions.csv`` when the result did not come from a
data file, and ``manifest.json`` written last.  The manifest and ``result.npz``'s spec
carry ``"kind": "additive"``, so :func:`kdrc.load_result` knows which result to rebuild
and :func:`kdrc.control.store.read_result` (a DPResult's fields) refuses the folder by
name.  Writing goes through the same :class:`~kdrc.io.folders.Staging` as a DPResult's:
an interrupted save leaves nothing that loads, and an existing non-empty folder is refused
unless ``force`` (then only kdrc's own files are replaced).

``result.npz`` holds the output arrays, the grid DP's arrays (values, policy and, in 1-D,
continuation values at the cell centres; the cell edges) and the transitions.  Loading
takes the values and the policy from those arrays as saved, and fits the model again on
the saved transitions with the saved parameters (the fit is deterministic: a seeded
Nyström subsample and closed-form selections); the refitted model's residuals must equal
the saved ones (to 1e-9 relative, a margin for another BLAS), or the folder is refused.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kdrc.ambiguity.calibrated import Calibrated
from kdrc.ambiguity.nominal import Nominal
from kdrc.config import (
    Config,
    config_from_result,
    parse_config,
    resolve_config,
)
from kdrc.control.store import (
    FORMAT,
    _check_version,
    _same,
    read_manifest,
    write_result_folder,
)
from kdrc.core.errors import KdrcError, ResultError
from kdrc.core.transitions import Transitions
from kdrc.embedding.additive import AdditiveNoiseModel
from kdrc.io.folders import jsonable
from kdrc.reference.grid import GridDPResult
from kdrc.reference.grid_nd import GridDPNDResult

__all__ = ["KIND", "additive_results_equal", "read_additive_result", "save_additive_result"]

# (AdditiveResult is not imported: kdrc.control.additive imports this module, and
# read_additive_result returns the fields it is built from, as read_result does.)

#: The ``kind`` of an additive result in its manifest and spec.
KIND = "additive"
#: Relative tolerance of the refitted model's residuals against the saved ones.
REFIT_RTOL = 1e-9


def _grid_arrays(grid: GridDPResult | GridDPNDResult) -> dict[str, np.ndarray]:
    edges = (grid.edges,) if isinstance(grid, GridDPResult) else tuple(grid.edges)
    centres = (grid.centres,) if isinstance(grid, GridDPResult) else tuple(grid.centres)
    out = {
        "grid_values": grid.values,
        "grid_policy_index": grid.policy_index,
        "grid_actions": grid.actions,
        **{f"grid_edges_{i}": e for i, e in enumerate(edges)},
        **{f"grid_centres_{i}": c for i, c in enumerate(centres)},
    }
    if isinstance(grid, GridDPResult):
        out["grid_continuation"] = grid.continuation
    return out


def save_additive_result(
    result,
    directory: str | os.PathLike,
    *,
    force: bool = False,
    config: Config | None = None,
    metadata: Mapping[str, Any] | None = None,
    plots: bool = True,
) -> Path:
    """Write an additive result into ``directory`` atomically (see the module docstring).

    Parameters
    ----------
    result : AdditiveResult
    directory : path-like
        Created (with its parents) if needed.
    force : bool
        Write into an existing non-empty folder, replacing only kdrc's own files.
    config : Config, optional
        The problem file the result was solved from (its data path is kept); by default
        the problem is described from the result and the transitions are written to
        ``transitions.csv``.
    metadata : mapping, optional
        Extra entries for ``metadata.json``.
    plots : bool
        Write ``value_function.png`` and ``policy.png`` (1-D and 2-D states).

    Returns
    -------
    Path

    Raises
    ------
    ResultError
        The folder is not empty (without ``force``) or cannot be written; the problem or
        the model cannot be described in a problem file (custom costs, a model parameter
        that a problem file does not set).
    """
    if not (hasattr(result, "model") and hasattr(result, "grid")):
        raise ResultError(f"save_additive_result takes an AdditiveResult, got {type(result)}")
    t0 = time.perf_counter()
    resolved = resolve_config(config, result) if config is not None else config_from_result(result)
    model, grid = result.model, result.grid
    spec = {
        "model": {"params": jsonable(model.get_params()), "actions": model.actions_.tolist()},
        "grid": {
            "kind": grid.kind,
            "evaluated": bool(grid.evaluated),
            "clamp": bool(getattr(grid, "clamp", False)),
            "dim": int(result.transitions.state_dim),
        },
    }
    arrays = {"residuals": model.residuals_, **_grid_arrays(grid)}
    return write_result_folder(
        result,
        directory,
        resolved,
        spec=spec,
        arrays=arrays,
        meta_last={"seed": int(model.seed)},
        kind=KIND,
        force=force,
        metadata=metadata,
        plots=plots,
        started=t0,
    )


def _params(saved: Mapping[str, Any]) -> dict[str, Any]:
    """The model's parameters as saved (JSON lists back to tuples)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}


def read_additive_result(directory: str | os.PathLike) -> dict[str, Any]:
    """The fields of an additive result saved by :func:`save_additive_result`
    (``AdditiveResult(**fields)``; :func:`kdrc.load_result` builds it).

    The values, policy and grid come from ``result.npz`` as saved; the model is fitted
    again on the saved transitions with the saved parameters and checked against the
    saved residuals.

    Raises
    ------
    ResultError
        The folder is missing, incomplete, damaged, of another format or kind, or the
        refitted model differs from the saved one.
    """
    d = Path(directory)
    manifest = read_manifest(d)
    if manifest.get("kind") != KIND:
        raise ResultError(f"{d}: not an additive-noise result (kdrc.load_result reads it)")
    try:
        with np.load(d / "result.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        spec = json.loads(str(arrays["spec"]))
    except (OSError, ValueError, KeyError) as exc:
        raise ResultError(f"{d / 'result.npz'}: unreadable: {exc}") from None
    if not isinstance(spec, dict) or spec.get("format") != FORMAT or spec.get("kind") != KIND:
        raise ResultError(f"{d / 'result.npz'}: not a kdrc additive-noise result")
    _check_version(spec.get("version"), d / "result.npz")
    try:
        cfg = parse_config(spec["config"], base_dir=d, source=str(d / "result.npz"))
        tr = Transitions(
            arrays["states"],
            arrays["actions"],
            arrays["next_states"],
            tuple(spec["state_names"]),
            tuple(spec["action_names"]),
        )
        problem = cfg.build_problem()
        ambiguity = cfg.build_ambiguity()
        model = AdditiveNoiseModel(**_params(spec["model"]["params"]))
        model.fit(tr, actions=np.asarray(spec["model"]["actions"], dtype=float))
        g = spec["grid"]
        dim = int(g["dim"])
        edges = tuple(arrays[f"grid_edges_{i}"] for i in range(dim))
        centres = tuple(arrays[f"grid_centres_{i}"] for i in range(dim))
        common = dict(
            kind=str(g["kind"]),
            horizon=int(problem.horizon),
            values=arrays["grid_values"],
            policy_index=arrays["grid_policy_index"],
            actions=arrays["grid_actions"],
            evaluated=bool(g["evaluated"]),
            problem=problem,
        )
        if dim == 1:
            grid: GridDPResult | GridDPNDResult = GridDPResult(
                edges=edges[0],
                centres=centres[0],
                continuation=arrays["grid_continuation"],
                **common,
            )
        else:
            grid = GridDPNDResult(
                edges=edges, centres=centres, system=model, clamp=bool(g["clamp"]), **common
            )
    except ResultError:
        raise
    except KdrcError as exc:
        raise ResultError(f"{d}: cannot rebuild the result: {exc}") from None
    except KeyError as exc:
        raise ResultError(f"{d / 'result.npz'}: incomplete: no {exc}") from None
    saved = arrays["residuals"]
    scale = max(1.0, float(np.abs(saved).max()) if saved.size else 1.0)
    if model.residuals_.shape != saved.shape or not np.allclose(
        model.residuals_, saved, rtol=REFIT_RTOL, atol=REFIT_RTOL * scale
    ):
        raise ResultError(
            f"{d}: the additive-noise model fitted again on the saved transitions differs "
            "from the saved one (its residuals): the folder was made by another kdrc"
        )
    if not isinstance(ambiguity, Nominal | Calibrated):
        raise ResultError(f"{d}: an additive result with ambiguity {type(ambiguity).__name__}")
    metadata: dict = {}
    try:
        metadata = json.loads((d / "metadata.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        metadata = {}
    return dict(
        problem=problem,
        model=model,
        grid=grid,
        points=arrays["points"],
        values=arrays["values"],
        policy_index=arrays["policy_index"],
        metadata=metadata,
        ambiguity=ambiguity,
    )


def additive_results_equal(a, b) -> bool:
    """Whether two additive results describe the same solved problem: the output and grid
    arrays identical, the transitions and their names identical, the problem and the
    ambiguity set the same specifications, the models' parameters equal and their
    residuals equal to :data:`REFIT_RTOL`.  Metadata (times, command lines) are ignored."""
    if a is b:
        return True
    for name in ("values", "policy_index", "points"):
        if not _same(getattr(a, name), getattr(b, name)):
            return False
    ga, gb = _grid_arrays(a.grid), _grid_arrays(b.grid)
    if ga.keys() != gb.keys() or not all(_same(ga[k], gb[k]) for k in ga):
        return False
    ta, tb = a.transitions, b.transitions
    if ta is not tb:
        for name in ("states", "actions", "next_states"):
            if not np.array_equal(getattr(ta, name), getattr(tb, name)):
                return False
        if ta.state_names != tb.state_names or ta.action_names != tb.action_names:
            return False
    if not (_same(a.problem, b.problem) and _same(a.ambiguity, b.ambiguity)):
        return False
    pa, pb = a.model.get_params(), b.model.get_params()
    if pa.keys() != pb.keys() or not all(
        np.array_equal(np.asarray(pa[k]), np.asarray(pb[k])) for k in pa
    ):
        return False
    ra, rb = a.model.residuals_, b.model.residuals_
    return ra.shape == rb.shape and bool(np.allclose(ra, rb, rtol=REFIT_RTOL, atol=REFIT_RTOL))
