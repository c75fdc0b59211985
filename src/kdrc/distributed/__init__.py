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

from kdrc.distributed.cluster import BLAS_ENV, Scheduler, connect, worker_stats
from kdrc.distributed.evaluation import DEFAULT_BLOCK_BYTES, Evaluation, evaluate
from kdrc.distributed.sweeps import sweep

__all__ = [
    "BLAS_ENV",
    "DEFAULT_BLOCK_BYTES",
    "Evaluation",
    "Scheduler",
    "connect",
    "evaluate",
    "sweep",
    "worker_stats",
]
