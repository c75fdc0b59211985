"""Worker processes that each own the :class:`~kdrc.solvers.support_path.SupportPath` of
some actions.

A stage of the support-ball DP solves one path per action, and the paths of
different actions are independent: each only depends on its own earlier calls
(its anchors and warm pools).  Their interior-point iterations are many small
numpy operations that hold the GIL, so threads do not overlap them; separate
processes do.  :class:`PathWorkers` starts ``n`` plain ``python -c`` subprocesses
that serve requests (not :mod:`multiprocessing`, so the user's
``__main__`` is never re-imported and a script without an ``if __name__ ==
"__main__"`` guard still works), sends each path's weights once, and then per
call only the values and radii; every path stays in its process from stage to
stage.  A path's results are therefore those of the same path in this process
(the same calls in the same order on the same arrays) up to round-off: a
worker's BLAS may run on fewer threads.

The protocol is pickle over the child's stdin and a duplicate of its stdout
(the child's own stdout is redirected to stderr, so a stray print cannot
corrupt it).  An exception raised in a worker is re-raised in the caller; a
worker that dies is reported as a :class:`~kdrc.core.errors.NumericalError`.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import weakref
from collections import deque
from pathlib import Path

from kdrc.core.errors import InputError, NumericalError

__all__ = ["PathWorkers", "blas_threads", "usable_cpus"]


#: What a worker process runs.  ``kdrc`` is registered as a bare package over this
#: directory, so only the path solver's modules are imported (about 0.5 s), not the
#: whole library through ``kdrc/__init__`` (scipy.stats, scipy.optimize, ...:
#: seconds); ``-c`` rather than ``-m`` because runpy warns about a module run as
#: ``__main__`` that its package has already imported.
_CHILD = (
    "import sys, types\n"
    "pkg = types.ModuleType('kdrc')\n"
    "pkg.__path__ = [{path!r}]\n"
    "sys.modules['kdrc'] = pkg\n"
    "from kdrc.solvers.path_workers import _serve\n"
    "_serve()\n"
)


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def blas_threads() -> int:
    """The BLAS thread budget of this process now (``threadpoolctl``; the CPUs if no BLAS).

    Inside ``threadpool_limits(1)`` (a dask task, or a user who runs jobs side by
    side) it is 1, and ``workers = "auto"`` then stays in this process.
    """
    from threadpoolctl import threadpool_info

    counts = [int(p["num_threads"]) for p in threadpool_info() if p.get("user_api") == "blas"]
    return max(1, max(counts)) if counts else usable_cpus()


def _close(procs: list, kill: bool = False) -> None:
    """End the processes: EOF on their input (they exit when idle), or kill them."""
    for p in procs:
        if kill:
            p.kill()
        try:
            p.stdin.close()
        except OSError:
            pass
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        try:
            p.stdout.close()
        except OSError:
            pass


class PathWorkers:
    """``n`` worker processes; each path (a key) lives in one of them.

    Parameters
    ----------
    n : int
        Number of processes (>= 1), started on first use.
    threads : int, optional
        BLAS threads per process; default ``max(1, usable_cpus() // n)``.
    """

    def __init__(self, n: int, threads: int | None = None) -> None:
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise InputError(f"number of worker processes must be an integer >= 1, got {n!r}")
        self.n = int(n)
        self.threads = max(1, usable_cpus() // self.n) if threads is None else int(threads)
        self._procs: list[subprocess.Popen] = []
        self._owner: dict = {}  # key -> process index
        self._owed = [deque() for _ in range(self.n)]  # per process: (key, request) in order
        self._stale: list = []  # keys to drop at the next create (see forget)
        self._ready: dict = {}  # solve replies read while waiting for another one
        self._finalizer = weakref.finalize(self, _close, self._procs)

    @property
    def keys(self):
        """The paths held by the workers."""
        return self._owner.keys()

    @property
    def alive(self) -> bool:
        """Whether the processes are running (False before the first use and after close)."""
        return bool(self._procs) and all(p.poll() is None for p in self._procs)

    def start(self) -> None:
        """Start the processes (done by the first :meth:`create` otherwise)."""
        if self._procs:
            return
        env = dict(os.environ)
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(self.threads)
        try:
            for _ in range(self.n):
                self._procs.append(
                    subprocess.Popen(
                        [
                            sys.executable,
                            "-c",
                            _CHILD.format(path=str(Path(__file__).resolve().parents[1])),
                        ],
                        stdin=subprocess.PIPE,
                        stdout=subprocess.PIPE,
                        env=env,
                    )
                )
        except OSError as exc:
            _close(self._procs)
            self._procs.clear()
            raise NumericalError(f"could not start the path worker processes: {exc}") from exc

    def _send(self, i: int, msg: tuple) -> None:
        p = self._procs[i]
        try:
            pickle.dump(msg, p.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            p.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            raise self._died(i) from exc

    def _recv(self, i: int):
        p = self._procs[i]
        try:
            status, payload = pickle.load(p.stdout)
        except (EOFError, OSError, pickle.UnpicklingError) as exc:
            raise self._died(i) from exc
        if status == "error":
            raise payload
        return payload

    def _died(self, i: int) -> NumericalError:
        code = self._procs[i].poll()
        self.close(kill=True)
        return NumericalError(
            f"an mmd-support path worker process exited unexpectedly (exit code {code}); "
            "run with workers=1 to solve in this process"
        )

    def create(self, key, beta, factor, states, **kwargs) -> None:
        """Build ``SupportPath(beta, factor=factor, states=states, **kwargs)`` in a worker.

        Returns once the arrays are sent; the worker builds the path while the
        caller goes on (an error is raised at the path's next :meth:`result`).
        """
        self.start()
        while self._stale:  # paths nobody holds any more: free them before adding one
            self.drop(self._stale.pop())
        self.drop(key)
        load = [0] * self.n
        for j in self._owner.values():
            load[j] += 1
        i = min(range(self.n), key=load.__getitem__)
        self._send(i, ("create", key, beta, factor, states, kwargs))
        self._owner[key] = i
        self._owed[i].append((key, "create"))

    def submit(self, key, v, eps, **kwargs) -> None:
        """Start ``path.solve(v, eps, **kwargs)``; collect it with :meth:`result`."""
        i = self._owner[key]
        if (key, "solve") in self._owed[i] or (key, "solve") in self._ready:
            raise RuntimeError(f"path {key!r} already has a solve in flight")
        self._send(i, ("solve", key, v, eps, kwargs))
        self._owed[i].append((key, "solve"))

    def result(self, key):
        """The :class:`~kdrc.solvers.support_path.PathSolution` of the last :meth:`submit`."""
        return self._collect(self._owner[key], (key, "solve"))

    def _collect(self, i: int, wanted):
        """Read process ``i``'s replies in order up to ``wanted``; raise the first error.

        A solve reply read on the way (another path of the same process) is kept
        for its own :meth:`result`.
        """
        if wanted in self._ready:
            return self._ready.pop(wanted)
        owed = self._owed[i]
        if wanted not in owed:
            raise RuntimeError(f"no reply owed for {wanted!r}")
        try:
            while True:
                tag = owed.popleft()
                payload = self._recv(i)
                if tag == wanted:
                    return payload
                if tag[1] == "solve":
                    self._ready[tag] = payload
        except BaseException:
            self.close(kill=True)  # the replies still owed would be out of step
            raise

    def drop(self, key) -> None:
        """Forget a path (frees its memory in the worker; its reply is read with the next).

        Nothing happens for a key no worker holds.
        """
        i = self._owner.pop(key, None)
        if i is not None and self.alive:
            self._send(i, ("drop", key))
            self._owed[i].append((key, "drop"))

    def forget(self, key) -> None:
        """Mark a path for dropping at the next :meth:`create`.

        Safe to call from a finalizer (it sends nothing): a handle's finalizer
        calls it when the query Gram that held the handle is freed.
        """
        self._stale.append(key)

    def close(self, kill: bool = False) -> None:
        """Stop the processes (their paths are lost); a later :meth:`create` starts new ones.

        ``kill`` stops them at once, even in the middle of a solve (after an error
        or an interrupt); otherwise each exits after its current request.
        """
        _close(self._procs, kill)
        self._procs.clear()
        self._owner.clear()
        self._stale.clear()
        self._ready.clear()
        for owed in self._owed:
            owed.clear()


def _serve() -> None:  # pragma: no cover - runs in the child process
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the caller handles Ctrl-C and stops us
    inp = sys.stdin.buffer
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # stray prints go to stderr
    from threadpoolctl import threadpool_limits

    from kdrc.solvers.support_path import SupportPath

    paths: dict = {}
    threads = int(os.environ.get("OPENBLAS_NUM_THREADS", "1") or 1)
    with threadpool_limits(threads):
        while True:
            try:
                msg = pickle.load(inp)
            except EOFError:
                return
            try:
                op, key = msg[0], msg[1]
                if op == "create":
                    _, _, beta, factor, states, kwargs = msg
                    paths[key] = SupportPath(beta, factor=factor, states=states, **kwargs)
                    reply = ("ok", None)
                elif op == "solve":
                    _, _, v, eps, kwargs = msg
                    reply = ("ok", paths[key].solve(v, eps, **kwargs))
                elif op == "drop":
                    paths.pop(key, None)
                    reply = ("ok", None)
                else:
                    raise ValueError(f"unknown request {op!r}")
            except Exception as exc:  # sent back and re-raised by the caller
                try:
                    pickle.dumps(exc)
                except Exception:  # an exception that cannot be pickled
                    exc = RuntimeError(f"{type(exc).__name__}: {exc}")
                reply = ("error", exc)
            pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
