"""Parameter sweeps as dask tasks (:func:`sweep`); see :mod:`kdrc.distributed`."""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from kdrc.ambiguity import AmbiguitySet, MMDBall, Nominal
from kdrc.control.dp import solve
from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.core.problems import Problem
from kdrc.core.transitions import Transitions
from kdrc.core.validation import as_matrix
from kdrc.distributed.cluster import _STATS, Scheduler, _scatter_one, connect
from kdrc.embedding.base import clone
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import AutoAction, Gaussian, StateActionKernel

__all__ = ["sweep"]


@dataclass(frozen=True)
class _Config:
    """One sweep task: a data set and the embedding parameters it changes."""

    task: int
    dataset: int
    seed: int | None
    regularization: float | str | None
    gamma: float | tuple[float, ...] | None


@dataclass(frozen=True, eq=False)
class _SweepSpec:
    """What every sweep task shares."""

    problem: Problem
    embedding: ConditionalMeanEmbedding  # unfitted template; each task fits a clone
    ambiguity: AmbiguitySet
    points: np.ndarray | None
    reference: np.ndarray | None
    threads: int


def _kernel_for(template: StateActionKernel | None, gamma) -> StateActionKernel | None:
    if gamma is None:
        return template
    if template is None:
        return StateActionKernel(Gaussian(gamma), AutoAction())
    if not isinstance(template.state, Gaussian):
        raise InputError(
            f"gamma sweeps need a Gaussian state kernel, the kernel has "
            f"{type(template.state).__name__}"
        )
    return replace(template, state=Gaussian(gamma))


def _point_embedding(template: ConditionalMeanEmbedding, cfg: _Config) -> ConditionalMeanEmbedding:
    """The template with this configuration's λ and γ (a γ fixes the bandwidth)."""
    changes: dict[str, Any] = {}
    if cfg.regularization is not None:
        changes["regularization"] = cfg.regularization
    if cfg.gamma is not None:
        changes["kernel"] = _kernel_for(template.kernel, cfg.gamma)
        changes["bandwidth"] = None
    return clone(template).set_params(**changes)


def _gamma_of(kernel) -> Any:
    g = getattr(kernel, "gamma", None)
    return list(g) if isinstance(g, tuple) else g


def _fit(cme: ConditionalMeanEmbedding, tr: Transitions, actions=None) -> ConditionalMeanEmbedding:
    _STATS["fits"] += 1
    return cme.fit(tr, actions=actions)


def _sweep_task(data: Any, spec: _SweepSpec, cfg: _Config) -> list[dict[str, Any]]:
    """Fit one embedding and solve every radius; one row per radius."""
    with threadpool_limits(limits=spec.threads):
        tr = data(cfg.seed) if callable(data) else data
        if not isinstance(tr, Transitions):
            raise InputError(
                f"the data of task {cfg.task} is a {type(tr).__name__}, not kdrc.Transitions"
            )
        cme = _point_embedding(spec.embedding, cfg)
        t0 = time.perf_counter()
        _fit(cme, tr, spec.problem.action_array)
        t1 = time.perf_counter()
        res = solve(spec.problem, cme, spec.ambiguity, points=spec.points)
        t2 = time.perf_counter()
    rows = []
    for r, radius in enumerate(res.radii):
        v0 = res.values[r, 0].copy()
        row: dict[str, Any] = {
            "task": cfg.task,
            "dataset": cfg.dataset,
            "seed": cfg.seed,
            "regularization": cme.regularization,
            "gamma": list(cfg.gamma) if isinstance(cfg.gamma, tuple) else cfg.gamma,
            "radius": float(radius),
            "m": tr.m,
            "lambda": float(cme.regularization_),
            "lambda_eff": float(cme.lambda_eff_),
            "gamma_used": _gamma_of(cme.kernel_.state),
            "rank": cme.rank_,
            "values": v0,
            "policy_index": res.policy_index[r, 0].copy(),
            "mean_value": float(v0.mean()) if v0.size else float("nan"),
            "fit_seconds": t1 - t0,
            "solve_seconds": t2 - t1,
        }
        if spec.reference is not None:
            err = np.abs(v0 - spec.reference)
            row["mae"] = float(err.mean())
            row["max_error"] = float(err.max())
        rows.append(row)
    return rows


def _as_list(x, name: str) -> list:
    if isinstance(x, str) or np.ndim(x) == 0:
        return [x]
    out = list(x)
    if not out:
        raise InputError(f"{name} is empty")
    return out


def _gamma_value(g):
    if g is None:
        return None
    if np.ndim(g) == 0:
        return float(g)
    return tuple(float(v) for v in np.asarray(g, dtype=float).ravel())


def _has_radii(ambiguity: Any) -> bool:
    """Whether the set's radii are a parameter (MMDBall, MMDSupport), not fixed at 0."""
    return dataclasses.is_dataclass(ambiguity) and any(
        f.name == "radii" and f.init for f in dataclasses.fields(ambiguity)
    )


def _sweep_ambiguity(ambiguity: AmbiguitySet | None, radii) -> AmbiguitySet:
    """The ambiguity set of every task: ``ambiguity`` with ``radii`` where it has radii."""
    if isinstance(radii, str):
        if radii != "auto":
            raise InputError(f"radii must be numbers >= 0 or 'auto', got {radii!r}")
    elif radii is not None:
        rad = tuple(float(r) for r in np.atleast_1d(np.asarray(radii, dtype=float)))
        if not rad or any(not np.isfinite(r) or r < 0 for r in rad):
            raise InputError(f"radii must be finite and >= 0, got {list(rad)}")
        radii = rad
    if ambiguity is None:  # the MMD ball when a radius is swept, else no ambiguity
        if radii == "auto" or (radii is not None and any(r > 0 for r in radii)):
            return MMDBall(radii)
        return Nominal()
    if not callable(getattr(ambiguity, "bind", None)):
        raise InputError(f"ambiguity must be an ambiguity set, got {type(ambiguity).__name__}")
    if radii is None:
        return ambiguity
    if _has_radii(ambiguity):
        return replace(ambiguity, radii=radii)
    if radii == tuple(ambiguity.radii):
        return ambiguity
    # a real limit: the set has no radius to sweep (nominal, moment: ε = 0 always)
    raise InputError(
        f"the ambiguity set {getattr(ambiguity, 'name', type(ambiguity).__name__)!r} has no "
        f"radii to sweep (its radius is {list(ambiguity.radii)}); give radii only with a set "
        "that has them, e.g. MMDBall or MMDSupport"
    )


def sweep(
    data: Transitions | Sequence[Transitions] | Callable[[int], Transitions],
    problem: Problem,
    *,
    embedding: ConditionalMeanEmbedding | None = None,
    ambiguity: AmbiguitySet | None = None,
    radii: Sequence[float] | str | None = None,
    regularizations: Sequence[float | str] | None = None,
    gammas: Sequence[float | Sequence[float] | None] = (None,),
    seeds: Sequence[int] | None = None,
    points=None,
    reference=None,
    scheduler: Scheduler = None,
    n_workers: int = 2,
    threads: int = 1,
) -> list[dict[str, Any]]:
    """Fit and solve every configuration of a parameter grid, as dask tasks.

    The grid is data sets (or data seeds) × ``regularizations`` × ``gammas``;
    each configuration is one task that fits its embedding once and solves
    every radius of the ambiguity set in one pass.  A configuration's
    embedding is ``clone(embedding).set_params(...)`` with its λ and γ, so
    every other setting of ``embedding`` (kernel, convention, normalisation,
    selection, approximation, factorisation, seed) holds at every point, and
    the ambiguity set is ``ambiguity`` itself (with ``radii`` where the set
    has radii): each point is what :func:`kdrc.solve` gives for that
    embedding and set.  Fixed data sets are scattered to the workers once; a
    data factory runs inside the task.

    Parameters
    ----------
    data : Transitions, sequence of Transitions, or callable
        One data set, several (column ``dataset`` is the index), or
        ``data(seed) -> Transitions`` called with each of ``seeds`` (it must be
        picklable; a module-level function or a ``functools.partial`` of one).
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    embedding : ConditionalMeanEmbedding, optional
        The template (fitted or not: only its parameters are used); default
        ``ConditionalMeanEmbedding()``.
    ambiguity : ambiguity set, optional
        Any set :func:`kdrc.solve` takes (its radii, norm, support, ...).  None:
        :class:`~kdrc.ambiguity.Nominal` when every radius is 0, else
        :class:`~kdrc.ambiguity.MMDBall` with its default norm.
    radii : sequence of float or "auto", optional
        Radii ε solved in each task, replacing the set's own; only for sets
        with radii (MMDBall, MMDSupport; "auto": each data set calibrates its
        own).  Default: the set's radii (radius 0 without a set).
    regularizations : sequence of float or "auto", optional
        λ of the embedding, in its convention; default: the template's.
    gammas : sequence of (float, sequence of float or None)
        γ of a Gaussian state kernel (one value or one per dimension): the
        template's kernel with its state kernel replaced (default: a product of
        Gaussian(γ) and the automatic action kernel), and the bandwidth is not
        selected.  None: the template's kernel and bandwidth setting.
    seeds : sequence of int, optional
        Seeds passed to a callable ``data`` (required with one, not allowed
        otherwise).
    points : (G, d) array, optional
        Output points; the table holds the stage-0 values and policy there.
    reference : (G,) array, optional
        True values at ``points`` (e.g. a ground truth): adds ``mae`` and
        ``max_error`` columns.
    scheduler : None, "serial", address or Client
        See the module docstring.  None starts a LocalCluster for this call.
    n_workers : int
        Workers of that LocalCluster.
    threads : int
        BLAS threads per task (``threadpool_limits``), default 1.

    Returns
    -------
    list of dict
        One row per configuration and radius, in the order of
        ``itertools.product(datasets, regularizations, gammas)`` then radii,
        with columns ``task, dataset, seed, regularization, gamma, radius, m,
        lambda, lambda_eff, gamma_used, rank, values (G,), policy_index (G,),
        mean_value, fit_seconds, solve_seconds`` (and ``mae, max_error``).
        Everything except the two timing columns is identical between the
        serial and the dask path.
    """
    if callable(data) and not isinstance(data, Transitions):
        if seeds is None:
            raise InputError("a data factory needs seeds: sweep(factory, ..., seeds=[0, 1, ...])")
        seed_list = [int(s) for s in _as_list(seeds, "seeds")]
        datasets: list[Any] = [data]
        plan = [(i, 0, s) for i, s in enumerate(seed_list)]
    else:
        if seeds is not None:
            raise InputError("seeds are for a data factory; give the data sets themselves here")
        datasets = [data] if isinstance(data, Transitions) else list(data)
        if not datasets or not all(isinstance(d, Transitions) for d in datasets):
            raise InputError("data must be Transitions, a non-empty sequence of them, or a factory")
        plan = [(i, i, None) for i in range(len(datasets))]
    if embedding is None:
        embedding = ConditionalMeanEmbedding()
    elif not isinstance(embedding, ConditionalMeanEmbedding):
        raise InputError(
            f"embedding must be a ConditionalMeanEmbedding, got {type(embedding).__name__}"
        )
    regs: list[Any] = (
        [None] if regularizations is None else _as_list(regularizations, "regularizations")
    )
    for r in regs:
        if not (r is None or r == "auto" or (not isinstance(r, str) and np.isfinite(r) and r > 0)):
            raise InputError(f"regularizations must be numbers > 0 or 'auto', got {r!r}")
    gams = [_gamma_value(g) for g in (list(gammas) if gammas is not None else [None])]
    if not gams:
        raise InputError("gammas is empty")
    amb = _sweep_ambiguity(ambiguity, radii)
    P = None
    if points is not None:
        P = as_matrix(points, "points", None)
    ref = None
    if reference is not None:
        if P is None:
            raise InputError("a reference needs the points it was computed at")
        ref = np.asarray(reference, dtype=float).reshape(-1)
        if ref.shape[0] != P.shape[0]:
            raise ShapeError(f"reference has {ref.shape[0]} values for {P.shape[0]} points")
    spec = _SweepSpec(
        problem=problem,
        embedding=clone(embedding),  # nothing fitted travels to the workers
        ambiguity=amb,
        points=P,
        reference=ref,
        threads=int(threads),
    )
    configs = [
        _Config(t, ds, seed, reg, gam)
        for t, ((ds, src, seed), reg, gam) in enumerate(itertools.product(plan, regs, gams))
    ]
    # every point's embedding is checked here, before any task runs
    for c in configs:
        _point_embedding(spec.embedding, c)._validate_params()
    sources = [datasets[src] for (_, src, _), _, _ in itertools.product(plan, regs, gams)]

    if isinstance(scheduler, str) and scheduler == "serial":
        out = [_sweep_task(src, spec, c) for src, c in zip(sources, configs, strict=True)]
    else:
        with connect(scheduler, n_workers=n_workers) as client:
            spec_f = _scatter_one(client, spec)
            refs = [_scatter_one(client, d, broadcast=len(datasets) == 1) for d in datasets]
            ref_of = {id(d): f for d, f in zip(datasets, refs, strict=True)}
            futures = [
                client.submit(_sweep_task, ref_of[id(src)], spec_f, c, pure=False)
                for src, c in zip(sources, configs, strict=True)
            ]
            out = _gather(client, futures)
    return [row for rows in out for row in rows]


def _gather(client, futures) -> list:
    """The tasks' results; a worker that died more often than the scheduler allows
    (dask's ``KilledWorker``) is a :class:`~kdrc.core.errors.NumericalError`, not a
    traceback. A task's own error (a KdrcError) reaches the caller as it is."""
    from distributed import KilledWorker

    try:
        return client.gather(futures)
    except KilledWorker as exc:
        raise NumericalError(
            f"a dask worker died while running a sweep task ({exc}); nothing was written. "
            "Rerun (dask retries a task on another worker), give the workers more memory, "
            "or use --scheduler serial"
        ) from None
