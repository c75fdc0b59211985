"""Connecting to dask, the workers' BLAS environment and per-process diagnostics
(:func:`connect`, :func:`worker_stats`); see :mod:`kdrc.distributed`."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from typing import Any

from threadpoolctl import threadpool_info

from kdrc.core.errors import InputError, KdrcError

__all__ = ["BLAS_ENV", "Scheduler", "connect", "worker_stats"]

#: Environment of LocalCluster workers: single-threaded BLAS / OpenMP.
BLAS_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}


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
            # The active memory manager's ReduceReplicas policy drops the replicas that
            # ``scatter(broadcast=True)`` made (dask/distributed#8657), and a worker whose
            # copy was dropped fetches and deserialises the shared model again: off for the
            # clusters started here (a user's own cluster keeps its configuration).
            import dask  # present wherever distributed is

            with dask.config.set({"distributed.scheduler.active-memory-manager.start": False}):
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
