"""Saving and loading solved problems (a folder per result), atomically.

:func:`save_result` writes a :class:`~kdrc.control.dp.DPResult` into a folder:

``values.csv``
    Tidy table, one row per (radius, stage, grid point): ``radius``, ``stage``
    (0 is the initial stage), the state columns, ``value``, then the action
    columns holding the policy's action there (empty at the terminal stage,
    where no decision is taken).
``result.npz``
    Every array (values, policy, points, radii, values at the data's next
    states, the transitions), the fitted embedding's arrays (``cme_state.*``,
    see :meth:`~kdrc.embedding.cme.ConditionalMeanEmbedding.fitted_state`) and,
    as JSON in the array ``spec``, the resolved problem and the rest of the
    embedding's fitted state, so the file describes itself and loads without
    fitting.
``problem.toml``
    The resolved problem file (defaults filled in, e.g. the λ that ``auto``
    chose); ``kdrc solve`` on it gives the same result.
``metadata.json``
    Package version, time, seed, SHA-256 of the data file, run times, the
    command line and the resolved config.
``value_function.png``, ``policy.png``
    Figures (for 1-D and 2-D states).
``transitions.csv``
    Only when the result did not come from a data file (Python API).
``manifest.json``
    Written last: the format and the SHA-256 of every other file.

The folder is written next to its destination under a temporary name and
renamed into place, so an interrupted save leaves nothing that
:func:`load_result` accepts (it requires the manifest and checks every
hash).  An existing non-empty folder is refused unless ``force``; with
``force`` only kdrc's own file names are written or replaced, and nothing
else there is touched.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kdrc._version import __version__
from kdrc.ambiguity.calibration import RadiusCalibration
from kdrc.config import (
    Config,
    config_from_result,
    config_to_dict,
    config_to_toml,
    parse_config,
    resolve_config,
    resolved_ambiguity,
)
from kdrc.control.bounds import ValueBounds
from kdrc.core.errors import KdrcError, ResultError
from kdrc.core.provenance import run_metadata
from kdrc.core.transitions import Transitions
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.io.folders import MANIFEST, Staging, json_text, jsonable
from kdrc.io.tables import (
    atomic_write_chunks,
    atomic_write_text,
    file_sha256,
    table_csv,
    write_transitions_csv,
)
from kdrc.kernels.base import kernel_from_dict, kernel_to_dict

__all__ = [
    "OWN_FILES",
    "read_result",
    "results_equal",
    "save_result",
    "values_csv_chunks",
    "values_table",
    "write_result_folder",
]

FORMAT = "kdrc-result"
#: Version 1 throughout: the embedding's fitted state was added to version 1 folders
#: (extra arrays and one extra ``spec`` key, which older readers ignore); a folder
#: without it (written before) is loaded by fitting the embedding again.
FORMAT_VERSION = 1
#: Prefix of the embedding's fitted-state arrays in ``result.npz``.
STATE_PREFIX = "cme_state."
#: Names kdrc writes in a result folder (the only ones ``force`` replaces).
OWN_FILES = (
    "values.csv",
    "result.npz",
    "problem.toml",
    "metadata.json",
    "value_function.png",
    "policy.png",
    "transitions.csv",
    "validation.csv",
    "validation.json",
    "validation.png",
    "validation-env.json",
    MANIFEST,
)
# ------------------------------------------------------------------ writing


def values_table(result) -> tuple[list[str], list[list]]:
    """Header and rows of ``values.csv`` (see the module docstring)."""
    tr = result.transitions
    acts = result.problem.action_array
    header = ["radius", "stage", *tr.state_names, "value", *tr.action_names]
    rows = []
    R, N1, G = result.values.shape
    P = result.points
    empty = [None] * acts.shape[1]
    for r in range(R):
        for k in range(N1):
            a = acts[result.policy_index[r, k]] if k < N1 - 1 else None
            for g in range(G):
                rows.append(
                    [
                        result.radii[r],
                        k,
                        *P[g].tolist(),
                        result.values[r, k, g],
                        *(a[g].tolist() if a is not None else empty),
                    ]
                )
    return header, rows


#: Rows of values.csv formatted at a time (a few MB of text).
CSV_BLOCK_ROWS = 2**15


def _cells(column: np.ndarray) -> list[str]:
    """CSV cells of a 1-D array, as :func:`kdrc.io.tables.table_csv` writes them
    (floats by ``repr``, so they read back exactly; NaN as an empty cell)."""
    if column.dtype.kind in "iub":
        return [str(int(v)) for v in column.tolist()]
    return ["" if v != v else repr(v) for v in column.astype(float).tolist()]


def values_csv_chunks(result) -> Iterator[str]:
    """The text of ``values.csv`` in pieces of at most :data:`CSV_BLOCK_ROWS` rows.

    The same text as ``table_csv(*values_table(result))``, but each point's and each
    action's cells are formatted once and each value once, not cell by cell: about
    ten times faster, in the memory of one piece and the points' cells (a horizon of
    10⁵ writes 10⁷ rows).
    """
    tr = result.transitions
    acts = np.asarray(result.problem.action_array)
    header = ["radius", "stage", *tr.state_names, "value", *tr.action_names]
    yield table_csv(header, [])
    R, N1, G = result.values.shape
    P = np.asarray(result.points).reshape(G, -1)
    points = [",".join(c) for c in zip(*(_cells(P[:, j]) for j in range(P.shape[1])), strict=True)]
    actions = [",".join(_cells(row)) for row in acts]
    empty = "," * max(acts.shape[1] - 1, 0)
    radii = _cells(np.asarray(result.radii, dtype=float))
    for r in range(R):
        for k in range(N1):
            head = f"{radii[r]},{k},"
            for lo in range(0, G, CSV_BLOCK_ROWS):
                sl = slice(lo, lo + CSV_BLOCK_ROWS)
                values = _cells(result.values[r, k, sl])
                if k < N1 - 1:
                    tail = [actions[i] for i in result.policy_index[r, k, sl].tolist()]
                else:
                    tail = [empty] * len(values)
                yield "".join(
                    f"{head}{p},{v},{a}\n" for p, v, a in zip(points[sl], values, tail, strict=True)
                )


def _embedding_info(cme) -> dict:
    sel = getattr(cme, "selection_", None)
    return {
        "kernel": {
            "state": kernel_to_dict(cme.kernel_.state),
            "action": kernel_to_dict(cme.kernel_.action),
            "combine": cme.kernel_.combine,
        },
        "output_kernel": kernel_to_dict(cme.output_kernel_),
        "regularization": float(cme.regularization_),
        "lambda_eff": float(cme.lambda_eff_),
        "convention": cme.convention,
        "normalize": bool(cme.normalize),
        "jitter": float(getattr(cme, "jitter_", 0.0)),
        "selection": None if sel is None else jsonable(sel),
        "approximation": (
            None
            if getattr(cme, "approximation", None) is None
            else jsonable(dataclasses.asdict(cme.approximation))
        ),
        "factorization": getattr(cme, "factorization", None),
        "rank": None if getattr(cme, "rank_", None) is None else int(cme.rank_),
    }


def save_result(
    result,
    directory: str | os.PathLike,
    *,
    force: bool = False,
    config: Config | None = None,
    metadata: Mapping[str, Any] | None = None,
    plots: bool = True,
    dense_factors: bool = False,
) -> Path:
    """Write a result into ``directory`` atomically (see the module docstring).

    Parameters
    ----------
    result : DPResult
    directory : path-like
        Created (with its parents) if needed.
    force : bool
        Write into an existing non-empty folder, replacing only kdrc's own
        files (:data:`OWN_FILES`); nothing else there is deleted or changed.
    config : Config, optional
        The problem file the result was solved from (its data path is kept);
        by default the problem is described from the result itself and the
        transitions are written to ``transitions.csv``.
    metadata : mapping, optional
        Extra entries for ``metadata.json`` (command line, run times, ...).
    plots : bool
        Write ``value_function.png`` and ``policy.png``.
    dense_factors : bool
        Also store the embedding's dense Cholesky factors, if it has any (see
        :meth:`~kdrc.embedding.cme.ConditionalMeanEmbedding.fitted_state`): a
        larger folder that loads faster.  Low-rank factors are always stored.

    Returns
    -------
    Path
        The result folder.

    Raises
    ------
    ResultError
        The folder is not empty (without ``force``) or cannot be written, or
        the problem cannot be described in a problem file (custom Python
        costs or sets).
    """
    t0 = time.perf_counter()
    resolved = resolve_config(config, result) if config is not None else config_from_result(result)
    state = result.cme.fitted_state(dense_factors=dense_factors)
    info = _embedding_info(result.cme)
    spec = {
        "embedding": info,
        "embedding_state": {k: v for k, v in state.items() if not isinstance(v, np.ndarray)},
    }
    arrays = {
        **{STATE_PREFIX + k: v for k, v in state.items() if isinstance(v, np.ndarray)},
        "sample_values": result.sample_values,
        **({"support_values": result.support_values} if result.support_values is not None else {}),
        **(
            {"tiebreak_values": result.tiebreak_values}
            if result.tiebreak_values is not None
            else {}
        ),
        **_typed_arrays(result),
    }
    return write_result_folder(
        result,
        directory,
        resolved,
        spec=spec,
        arrays=arrays,
        meta_first=_typed_metadata(result),
        meta_last={"seed": int(result.cme.seed), "embedding": info},
        force=force,
        metadata=metadata,
        plots=plots,
        started=t0,
    )


def write_result_folder(
    result,
    directory: str | os.PathLike,
    resolved: Config,
    *,
    spec: Mapping[str, Any],
    arrays: Mapping[str, np.ndarray],
    meta_first: Mapping[str, Any] | None = None,
    meta_last: Mapping[str, Any] | None = None,
    kind: str | None = None,
    force: bool = False,
    metadata: Mapping[str, Any] | None = None,
    plots: bool = True,
    started: float | None = None,
) -> Path:
    """Write a result folder atomically: the layout every saved result shares.

    ``transitions.csv`` (the result's ``transitions``, when ``resolved`` names no data
    file), ``values.csv``,
    ``result.npz`` (the output arrays, ``arrays``, the transitions and a JSON ``spec``
    with the format, the resolved config, the names and ``spec``), ``problem.toml``,
    the figures (``plots``, 1-D and 2-D states), ``metadata.json`` (``meta_first``, the
    result's metadata, the run stamp, ``meta_last``, the data and points files' hashes,
    ``metadata``, the save time) and, last, ``manifest.json`` with every file's hash.
    ``kind`` (None: a :class:`~kdrc.control.result.DPResult`) is recorded in the spec
    and the manifest so that a reader knows which result it is.  Used by
    :func:`save_result` and by :func:`kdrc.control.additive_store.save_additive_result`.
    """
    t0 = time.perf_counter() if started is None else started
    tr: Transitions = result.transitions
    tagged = {} if kind is None else {"kind": kind}
    staging = Staging(directory, force)
    final = staging.final
    with staging as tmp:
        files: list[str] = []
        data_path = resolved.data.path
        if data_path is None:
            write_transitions_csv(
                tr, tmp / "transitions.csv", next_state_names=resolved.data.next_state
            )
            files.append("transitions.csv")
            resolved = dataclasses.replace(
                resolved, data=dataclasses.replace(resolved.data, path=tmp / "transitions.csv")
            )
        cfg_dict = config_to_dict(resolved, relative_to=tmp)

        atomic_write_chunks(tmp / "values.csv", values_csv_chunks(result))
        files.append("values.csv")

        full_spec = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            **tagged,
            "kdrc_version": __version__,
            "config": cfg_dict,
            "state_names": list(tr.state_names),
            "action_names": list(tr.action_names),
            "next_state_names": list(resolved.data.next_state),
            **spec,
        }
        full_arrays = {
            "values": result.values,
            "policy_index": result.policy_index,
            "points": result.points,
            "radii": np.asarray(result.radii, dtype=float),
            **arrays,
            "states": tr.states,
            "actions": tr.actions,
            "next_states": tr.next_states,
            "spec": np.asarray(json.dumps(jsonable(full_spec))),
        }
        try:
            with open(tmp / "result.npz", "wb") as fh:
                np.savez_compressed(fh, **full_arrays)
        except OSError as exc:
            raise ResultError(f"{final}: cannot write result.npz: {exc.strerror}") from None
        files.append("result.npz")

        atomic_write_text(tmp / "problem.toml", config_to_toml(resolved, relative_to=tmp))
        files.append("problem.toml")

        if plots and result.points.size and result.points.shape[1] <= 2:
            from kdrc.io.plots import save_result_figures

            files.extend(save_result_figures(result, tmp))

        meta = {**dict(result.metadata), **dict(meta_first or {})}
        stamp = run_metadata()
        saved = stamp.pop("created")  # "created" stays the solve's own time
        meta.update(stamp, saved=saved, **dict(meta_last or {}), config=cfg_dict, **tagged)
        if data_path is not None and Path(data_path).is_file():
            meta.setdefault("data_file", str(data_path))
            meta["data_sha256"] = file_sha256(data_path)
        points_file = resolved.output.file
        if points_file is not None and Path(points_file).is_file():
            meta["points_file"] = str(points_file)
            meta["points_sha256"] = file_sha256(points_file)
        if metadata:
            meta.update(metadata)
        meta["save_seconds"] = round(time.perf_counter() - t0, 3)
        atomic_write_text(tmp / "metadata.json", json_text(meta))
        files.append("metadata.json")

        manifest = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            **tagged,
            "kdrc_version": __version__,
            "created": meta["saved"],
            "files": {f: file_sha256(tmp / f) for f in files},
        }
        atomic_write_text(tmp / MANIFEST, json_text(manifest))
    return final


# ------------------------------------------------------------------ loading


def read_manifest(directory: str | os.PathLike, *, check_hashes: bool = True) -> dict:
    """The manifest of a complete result folder, after checking every listed file.

    Raises
    ------
    ResultError
        No such folder, no manifest (an interrupted save, or not a result
        folder), another format, or a file missing or changed.
    """
    d = Path(directory)
    if not d.is_dir():
        raise ResultError(f"{directory}: no such result folder")
    mpath = d / MANIFEST
    if not mpath.is_file():
        raise ResultError(
            f"{directory}: not a complete kdrc result (no {MANIFEST}: the save did not finish, "
            "or this is not a result folder)"
        )
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ResultError(f"{mpath}: unreadable manifest: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        fmt = manifest.get("format") if isinstance(manifest, dict) else None
        raise ResultError(f"{directory}: not a kdrc result folder (format {fmt!r})")
    _check_version(manifest.get("version"), directory)
    files = manifest.get("files")
    if not isinstance(files, dict) or "result.npz" not in files:
        raise ResultError(f"{mpath}: the manifest lists no result.npz")
    for name, digest in files.items():
        p = d / name
        if not p.is_file():
            raise ResultError(f"{directory}: incomplete result: {name} is missing")
        if check_hashes and file_sha256(p) != digest:
            raise ResultError(f"{directory}: {name} was changed or damaged since it was saved")
    return manifest


def _check_version(version: Any, where: str | os.PathLike) -> None:
    """Refuse a format version other than :data:`FORMAT_VERSION` (a later kdrc's folder, or
    an edited one) before anything in it is read as this version's."""
    if type(version) is not int or version != FORMAT_VERSION:  # not True, 1.0 or "1"
        shown = version if type(version) is int else repr(version)
        raise ResultError(
            f"{where}: result format version {shown}; this kdrc reads version {FORMAT_VERSION}"
            + (
                " (written by a newer kdrc: upgrade kdrc to read it)"
                if type(version) is int and version > FORMAT_VERSION
                else ""
            )
        )


def read_result(directory: str | os.PathLike) -> dict[str, Any]:
    """The fields of a result saved by :func:`save_result` (``DPResult(**fields)``).

    The embedding is restored from its saved fitted state
    (:meth:`~kdrc.embedding.cme.ConditionalMeanEmbedding.from_fitted_state`):
    nothing is selected or factorised again, except a dense factor, which is
    not saved and is rebuilt with the saved λ and jitter.  Folders written
    before the state was saved refit the embedding from the resolved problem
    (the kernel and λ that were used, so no selection runs again).  Then
    :meth:`~kdrc.control.dp.DPResult.policy` and :meth:`~kdrc.control.dp.DPResult.value`
    work at any state and give the numbers of the result that was saved.
    The ambiguity set is bound to the embedding again (for the MMD ball, its
    RKHS-norm factorisation).

    Raises
    ------
    ResultError
        The folder is missing, incomplete, damaged or of another format.
    """
    d = Path(directory)
    if read_manifest(d).get("kind") == "additive":
        raise ResultError(
            f"{d}: an additive-noise result (noise = 'additive'), not a DPResult's folder: "
            "kdrc.load_result reads it as an AdditiveResult"
        )
    try:
        with np.load(d / "result.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        spec = json.loads(str(arrays["spec"]))
    except (OSError, ValueError, KeyError) as exc:
        raise ResultError(f"{d / 'result.npz'}: unreadable: {exc}") from None
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        raise ResultError(f"{d / 'result.npz'}: not a kdrc result")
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
        saved_state = spec.get("embedding_state")
        if saved_state is not None:
            n = len(STATE_PREFIX)
            state = {
                **saved_state,
                **{k[n:]: v for k, v in arrays.items() if k.startswith(STATE_PREFIX)},
            }
            cme = ConditionalMeanEmbedding.from_fitted_state(tr, state)
        else:
            cme = _refit(cfg, tr, spec.get("embedding", {}), d)
        problem = cfg.build_problem()
        ambiguity = cfg.build_ambiguity()
        bind_spec = ambiguity
        if getattr(ambiguity, "radii", None) == "auto":
            # the calibrated radius was saved: bind at it instead of re-running the bootstrap
            bind_spec = dataclasses.replace(
                ambiguity, radii=tuple(float(r) for r in arrays["radii"])
            )
        bound = bind_spec.bind(cme, problem.action_array)
    except ResultError:
        raise
    except KdrcError as exc:
        raise ResultError(f"{d}: cannot rebuild the result: {exc}") from None
    metadata: dict = {}
    with contextlib.suppress(OSError, ValueError):
        metadata = json.loads((d / "metadata.json").read_text(encoding="utf-8"))
    return dict(
        **_typed_fields(arrays, metadata),
        problem=problem,
        ambiguity=ambiguity,
        cme=cme,
        radii=tuple(float(r) for r in arrays["radii"]),
        sample_values=arrays["sample_values"],
        points=arrays["points"],
        values=arrays["values"],
        policy_index=arrays["policy_index"],
        bound=bound,
        metadata=metadata,
        support_values=arrays["support_values"] if "support_values" in arrays else None,
        tiebreak_values=arrays["tiebreak_values"] if "tiebreak_values" in arrays else None,
    )


def _refit(cfg: Config, tr: Transitions, emb: Mapping[str, Any], d: Path):
    """The embedding of a folder saved without its fitted state, fitted again."""
    cme = cfg.build_embedding(tr).fit(tr)
    if "output_kernel" in emb:
        out_k = kernel_from_dict(emb["output_kernel"])
        if out_k != cme.output_kernel_:
            cme.output_kernel_ = out_k
    if "lambda_eff" in emb and not math.isclose(cme.lambda_eff_, emb["lambda_eff"], rel_tol=1e-9):
        raise ResultError(
            f"{d}: the refitted embedding has λ_eff = {cme.lambda_eff_}, the saved one "
            f"{emb['lambda_eff']}"
        )
    return cme


# ------------------------------------------------ the result's typed side records


def _typed_arrays(result) -> dict[str, np.ndarray]:
    """The arrays of a result's value bounds and radius calibration, for result.npz."""
    out: dict[str, np.ndarray] = {}
    if result.bounds is not None:
        b = result.bounds
        out.update(bounds_step=b.step, bounds_value=b.value, bounds_sup_gap=b.sup_gap)
    if result.calibration is not None:
        c = result.calibration
        out.update(calibration_distances=c.distances, calibration_per_query=c.per_query)
    return out


def _typed_metadata(result) -> dict[str, Any]:
    """The same records as JSON for metadata.json (readable without kdrc)."""
    out: dict[str, Any] = {}
    if result.diagnostics is not None:
        out["ambiguity_diagnostics"] = dict(result.diagnostics)
    if result.bounds is not None:
        b = result.bounds
        out["bellman_bounds"] = {"side": b.side, "values": b.step}
        out["value_bounds"] = {"side": b.side, "values": b.value, "sup_gap": b.sup_gap}
    if result.calibration is not None:
        out["radius_calibration"] = result.calibration.to_dict()
    return out


def _typed_fields(arrays: Mapping[str, np.ndarray], metadata: Mapping[str, Any]) -> dict:
    """``bounds``, ``diagnostics`` and ``calibration`` of a saved result."""
    bounds = calibration = None
    if "bounds_step" in arrays:
        bounds = ValueBounds(
            side=str(metadata.get("value_bounds", {}).get("side", "upper")),
            step=arrays["bounds_step"],
            value=arrays["bounds_value"],
            sup_gap=arrays["bounds_sup_gap"],
        )
    cal = metadata.get("radius_calibration")
    if "calibration_distances" in arrays and isinstance(cal, Mapping):
        calibration = RadiusCalibration(
            radius=float(cal["radius"]),
            confidence=float(cal["confidence"]),
            distances=arrays["calibration_distances"],
            per_query=arrays["calibration_per_query"],
            uniform=bool(cal["uniform"]),
            replicates=int(cal["replicates"]),
            seed=int(cal["seed"]),
        )
    diag = metadata.get("ambiguity_diagnostics")
    return {
        "bounds": bounds,
        "calibration": calibration,
        "diagnostics": dict(diag) if isinstance(diag, Mapping) else None,
    }


# ----------------------------------------------------------------- equality


def _same(a: Any, b: Any) -> bool:
    """Specifications equal field by field: dataclasses recursively, arrays by value,
    floats exactly (specs round-trip through files exactly), anything else by ``==``
    (a Python callable only equals itself)."""
    if a is b:
        return True
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        if type(a) is not type(b):
            return False
        return all(
            _same(getattr(a, f.name), getattr(b, f.name))
            for f in dataclasses.fields(a)
            if f.compare
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        x, y = np.asarray(a), np.asarray(b)
        return x.shape == y.shape and bool(np.array_equal(x, y))
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    try:
        return bool(a == b)
    except (TypeError, ValueError):
        return False


#: The arrays of a result, compared by value.
_ARRAYS = ("values", "policy_index", "points", "sample_values", "support_values", "tiebreak_values")
#: The embedding's settings that change its numbers once its kernel and λ are known.
_EMBEDDING = ("convention", "normalize", "approximation", "factorization")


def results_equal(a, b) -> bool:
    """Whether two results describe the same solved problem.

    Equal when the arrays (values, policy, points, radii, values at the data's
    next states and on a set's own support, the tie-break values, the transitions
    and their names) are identical, the value bounds are identical, the problem
    and the ambiguity set are the same specifications (an ``"auto"`` norm kernel
    resolved to the embedding's output kernel), and the embeddings agree: the
    fitted kernel, output kernel and λ_eff (to 1e-12) and the settings that act
    after them (convention, normalisation, approximation, factorisation).
    Metadata (times, command lines) are ignored.
    """
    if a is b:
        return True
    if tuple(a.radii) != tuple(b.radii):
        return False
    if not all(_same(getattr(a, n), getattr(b, n)) for n in _ARRAYS):
        return False
    ta, tb = a.cme.transitions_, b.cme.transitions_
    if ta is not tb:
        for name in ("states", "actions", "next_states"):
            if not np.array_equal(getattr(ta, name), getattr(tb, name)):
                return False
        if ta.state_names != tb.state_names or ta.action_names != tb.action_names:
            return False
    if not (_same(a.bounds, b.bounds) and _same(a.problem, b.problem)):
        return False
    if not _same(resolved_ambiguity(a.ambiguity, a.cme), resolved_ambiguity(b.ambiguity, b.cme)):
        return False
    ca, cb = a.cme, b.cme
    return (
        _same(ca.kernel_, cb.kernel_)
        and _same(ca.output_kernel_, cb.output_kernel_)
        and math.isclose(ca.lambda_eff_, cb.lambda_eff_, rel_tol=1e-12)
        and all(_same(getattr(ca, n), getattr(cb, n)) for n in _EMBEDDING)
    )
