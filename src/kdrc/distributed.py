"""Scale-out on dask.distributed: parameter sweeps and blockwise evaluation.

Two jobs run as dask tasks:

* :func:`sweep` -- a parameter sweep over data sets (or data seeds) × λ × γ,
  each configuration one task that fits a clone of a template embedding once
  (``clone(embedding).set_params(regularization=..., ...)``) and solves every
  radius of any ambiguity set in one pass; the result is a tidy table (a list
  of dicts, one row per configuration and radius).
* :func:`evaluate` -- values and policy of a solved :class:`~kdrc.control.dp.DPResult`
  at a large set of query states, one task per block of queries.  The fitted
  embedding (its Cholesky or low-rank factor, and the RKHS-norm factor of the
  ambiguity set) is computed once, in the calling process, and scattered to
  every worker once (``client.scatter(..., broadcast=True)``); the tasks only
  receive a reference to it, nothing is refitted or re-sent per task.

Where the tasks run is chosen by ``scheduler``:

* ``None`` (default): a :class:`distributed.LocalCluster` created in this
  process for the call (``processes=True``, ``n_workers=2``,
  ``threads_per_worker=1``) and closed afterwards.  Worker processes are
  spawned, so a script that uses it needs the usual
  ``if __name__ == "__main__":`` guard.  To reuse one cluster across calls,
  open it once with :func:`connect` and pass the client.
* ``"tcp://HOST:PORT"`` (any dask address): a cluster the user already runs
  (``dask scheduler`` + ``dask worker``), through ``distributed.Client(address)``.
* a :class:`distributed.Client`: used as it is (not closed).
* ``"serial"``: no dask at all; the same task functions run one after the
  other in this process.  Results are identical to the dask path.

BLAS threads.  numpy and scipy each load an OpenBLAS (or MKL) thread pool
sized to the machine; processes that each run a multi-threaded BLAS on the
same cores oversubscribe them (workers were measured about 6× slower).  So:
the LocalCluster's workers get ``OMP_NUM_THREADS = OPENBLAS_NUM_THREADS =
MKL_NUM_THREADS = 1`` in their environment before they start (nanny ``env``),
and *every task*, on a worker or on the serial path, runs inside
``threadpoolctl.threadpool_limits(threads)`` with ``threads = 1`` by
default -- so a serial run does not oversubscribe either (one process, one
BLAS thread per task), and the serial and dask paths execute the same
single-threaded kernels, which is what makes their results bit-for-bit
equal.  Workers of a user's own cluster should be started with
``OMP_NUM_THREADS=1`` and ``--nthreads 1`` (see the README); the per-task
limit applies there as well.  ``threads > 1`` on the serial path uses more
BLAS threads per task (faster on an idle machine) and may change results in
the last bits.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from kdrc.ambiguity import AmbiguitySet, MMDBall, Nominal
from kdrc.control.dp import DPResult, solve
from kdrc.core.errors import InputError, KdrcError, ShapeError
from kdrc.core.problems import Problem
from kdrc.core.transitions import Transitions
from kdrc.core.validation import as_matrix
from kdrc.embedding.base import clone
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import Delta, Gaussian, StateActionKernel

__all__ = [
    "BLAS_ENV",
    "Evaluation",
    "connect",
    "evaluate",
    "sweep",
    "worker_stats",
]

#: Environment of LocalCluster workers: single-threaded BLAS / OpenMP.
BLAS_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

#: Default bytes of one block's query Gram matrix in :func:`evaluate`.
DEFAULT_BLOCK_BYTES = 64 * 2**20

Scheduler = Any  # None | "serial" | address string | distributed.Client

# Per-process diagnostics (read on workers with ``client.run(worker_stats)``).
_STATS: dict[str, Any] = {"fits": 0, "unpickled": 0, "blocks": 0, "factor_ids": set()}


def worker_stats() -> dict[str, Any]:
    """Diagnostics of this process: what kdrc's dask tasks did here.

    ``fits``: embeddings fitted by sweep tasks; ``unpickled``: shared models
    received (deserialised) by :func:`evaluate`; ``blocks``: query blocks
    evaluated; ``factor_ids``: ``id`` of the embedding factor each block used
    (one id per received model: the blocks shared it); ``blas_threads``: the
    largest BLAS/OpenMP pool size outside any task; ``pid``.  Run it on the
    workers with ``client.run(worker_stats)``.
    """
    pools = [int(p.get("num_threads", 0)) for p in threadpool_info()]
    return {
        "fits": int(_STATS["fits"]),
        "unpickled": int(_STATS["unpickled"]),
        "blocks": int(_STATS["blocks"]),
        "factor_ids": sorted(_STATS["factor_ids"]),
        "blas_threads": max(pools, default=0),
        "pid": os.getpid(),
    }


# ------------------------------------------------------------------ connecting


def _distributed():
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise KdrcError(
            "dask.distributed is not installed: pip install 'kdrc[dask]' "
            "(or use scheduler='serial')"
        ) from exc
    return distributed


@contextlib.contextmanager
def connect(
    scheduler: Scheduler = None,
    *,
    n_workers: int = 2,
    threads_per_worker: int = 1,
    timeout: float = 30.0,
) -> Iterator[Any]:
    """A :class:`distributed.Client` for ``scheduler``, closed on exit if opened here.

    Parameters
    ----------
    scheduler : None, str or Client
        None: start a :class:`distributed.LocalCluster` in this process with
        ``n_workers`` worker processes of ``threads_per_worker`` threads and
        single-threaded BLAS (:data:`BLAS_ENV`); it is shut down on exit.
        A string: the address of a running scheduler (``"tcp://HOST:PORT"``).
        A Client: yielded as it is and left open.
    n_workers, threads_per_worker : int
        Size of the LocalCluster (ignored otherwise).
    timeout : float
        Seconds to wait for a remote scheduler.

    Yields
    ------
    distributed.Client
    """
    distributed = _distributed()
    if isinstance(scheduler, distributed.Client):
        yield scheduler
        return
    if scheduler is None:
        if int(n_workers) < 1 or int(threads_per_worker) < 1:
            raise InputError("n_workers and threads_per_worker must be >= 1")
        try:
            cluster = distributed.LocalCluster(
                n_workers=int(n_workers),
                threads_per_worker=int(threads_per_worker),
                processes=True,
                host="127.0.0.1",
                dashboard_address=":0",  # no fixed port: several clusters may run at once
                scheduler_kwargs={"dashboard": False},
                env=dict(BLAS_ENV),
                silence_logs=logging.ERROR,
            )
        except (RuntimeError, OSError) as exc:
            raise KdrcError(
                f"could not start a dask LocalCluster ({exc}); its workers are spawned "
                'processes, so a script needs the `if __name__ == "__main__":` guard '
                "(and cannot be read from stdin); or use scheduler='serial'"
            ) from exc
        try:
            with distributed.Client(cluster) as client:
                yield client
        finally:
            cluster.close()
        return
    if not isinstance(scheduler, str) or scheduler in ("", "serial"):
        raise InputError(
            f"scheduler must be None, 'serial', an address such as 'tcp://HOST:PORT' or a "
            f"distributed.Client, got {scheduler!r}"
        )
    try:
        client = distributed.Client(scheduler, timeout=timeout)
    except OSError as exc:
        raise KdrcError(f"cannot connect to the dask scheduler at {scheduler}: {exc}") from exc
    with client:
        yield client


def _scatter_one(client, obj: Any, broadcast: bool = True):
    """Scatter a single object (wrapped so that lists and dicts are not split)."""
    return client.scatter([obj], broadcast=broadcast, hash=False)[0]


# ----------------------------------------------------------------------- sweep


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
        return StateActionKernel(Gaussian(gamma), Delta())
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


def _fit(cme: ConditionalMeanEmbedding, tr: Transitions) -> ConditionalMeanEmbedding:
    _STATS["fits"] += 1
    return cme.fit(tr)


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
        _fit(cme, tr)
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
        Gaussian(γ) and a delta action kernel), and the bandwidth is not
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
            out = client.gather(futures)
    return [row for rows in out for row in rows]


# ------------------------------------------------------------- blockwise values


class _SharedResult:
    """A solved DP result as shipped to workers; counts its deserialisations."""

    def __init__(self, result: DPResult):
        self.result = result

    def __getstate__(self) -> dict:
        return {"result": self.result}

    def __setstate__(self, state: dict) -> None:
        self.result = state["result"]
        _STATS["unpickled"] += 1


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Values and policy of a DP result at query states (from :func:`evaluate`).

    Attributes
    ----------
    states : (n, d) array
    stage : int
    values : (n, R) array
        One column per radius of the result.
    policy_index : (n, R) int array
        Index into ``actions`` (zeros at the terminal stage).
    actions : (M, p) array
    radii : tuple of float
    blocks : int
        Number of blocks (tasks) evaluated.
    """

    states: np.ndarray
    stage: int
    values: np.ndarray
    policy_index: np.ndarray
    actions: np.ndarray
    radii: tuple[float, ...]
    blocks: int

    def policy(self, radius_index: int = 0) -> np.ndarray:
        """The policy's actions (n, p) for one radius."""
        return self.actions[self.policy_index[:, radius_index]]


def _evaluate_block(
    shared: _SharedResult | DPResult, X: np.ndarray, stage: int, threads: int
) -> tuple[np.ndarray, np.ndarray]:
    """Values (n, R) and policy indices (n, R) of one block at ``stage``."""
    res = shared.result if isinstance(shared, _SharedResult) else shared
    _STATS["blocks"] += 1
    _STATS["factor_ids"].add(id(getattr(res.cme, "_factor", None)))
    with threadpool_limits(limits=threads):
        return res.evaluate(X, stage)


def evaluate(
    result: DPResult,
    states,
    *,
    stage: int = 0,
    block_size: int | None = None,
    scheduler: Scheduler = None,
    n_workers: int = 2,
    threads: int = 1,
) -> Evaluation:
    """Values and policy of a solved DP at many query states, block by block.

    Each block of ``block_size`` query states is one task: the query Gram
    matrix of the block against the data, then one robust Bellman step from
    the stored next-stage values (what :meth:`DPResult.value` and
    :meth:`DPResult.policy` compute).  Nothing is fitted: ``result`` carries
    the fitted embedding (its factorisation) and the bound ambiguity set; on
    dask it is scattered to every worker once, and the tasks refer to that one
    copy.

    Parameters
    ----------
    result : DPResult
        From :func:`kdrc.solve`.
    states : (n, d) array
    stage : int
        0..horizon (at the horizon the terminal value is returned).
    block_size : int, optional
        Query states per task; default: as many as keep a block's Gram matrix
        within 64 MiB (``2**23 // m``).
    scheduler, n_workers, threads
        As for :func:`sweep`.

    Returns
    -------
    Evaluation
    """
    if not isinstance(result, DPResult):
        raise InputError(f"evaluate needs a DPResult, got {type(result).__name__}")
    X = as_matrix(states, "states", result.cme.transitions_.state_dim)
    N = result.horizon
    if isinstance(stage, bool) or int(stage) != stage or not 0 <= int(stage) <= N:
        raise InputError(f"stage must be an integer in 0..{N}, got {stage!r}")
    stage = int(stage)
    m = result.cme.m
    bs = max(1, DEFAULT_BLOCK_BYTES // (8 * m)) if block_size is None else int(block_size)
    if bs < 1:
        raise InputError(f"block_size must be >= 1, got {block_size!r}")
    blocks = [X[s : s + bs] for s in range(0, X.shape[0], bs)]
    if isinstance(scheduler, str) and scheduler == "serial":
        parts = [_evaluate_block(result, b, stage, int(threads)) for b in blocks]
    else:
        with connect(scheduler, n_workers=n_workers) as client:
            shared = _scatter_one(client, _SharedResult(result), broadcast=True)
            futures = [
                client.submit(_evaluate_block, shared, b, stage, int(threads), pure=False)
                for b in blocks
            ]
            parts = client.gather(futures)
    R = len(result.radii)
    values = np.concatenate([p[0] for p in parts]) if parts else np.empty((0, R))
    policy = np.concatenate([p[1] for p in parts]) if parts else np.empty((0, R), dtype=np.int64)
    return Evaluation(
        states=X,
        stage=stage,
        values=values,
        policy_index=policy,
        actions=result.problem.action_array,
        radii=tuple(result.radii),
        blocks=len(blocks),
    )
