"""The support path solver in worker processes (kdrc.solvers.path_workers).

The independent answer is the same path solved in this process: a worker runs the
same calls in the same order on the same arrays, so its solutions must be equal.
"""

from __future__ import annotations

import numpy as np
import pytest

from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.solvers.path_workers import PathWorkers
from kdrc.solvers.support_path import SupportPath
from test_support_path import _path_instance


@pytest.fixture
def workers():
    """``PathWorkers(...)`` factory; every pool it made is closed after the test."""
    made = []

    def make(*args, **kwargs):
        made.append(PathWorkers(*args, **kwargs))
        return made[-1]

    yield make
    for pool in made:
        pool.close()


def _fields(sol):
    return (sol.values, sol.primal, sol.dual, sol.anchor)


def test_worker_paths_equal_in_process_paths_call_after_call(workers):
    _z, xq, beta, F, v = _path_instance(seed=3)
    pool = workers(2, threads=1)
    local = [SupportPath(beta, factor=F, states=xq), SupportPath(beta[::-1], factor=F)]
    pool.create("a", beta, F, xq)
    pool.create("b", beta[::-1], F, None)
    assert pool.alive and set(pool.keys) == {"a", "b"}
    for eps, vv in ((0.05, v), (0.05, 0.7 * v + 0.1), (0.2, v)):
        pool.submit("a", vv, eps, tol=1e-5)
        pool.submit("b", vv, eps, sense="sup", tol=1e-5)
        got = [pool.result("a"), pool.result("b")]
        want = [
            local[0].solve(vv, eps, tol=1e-5),
            local[1].solve(vv, eps, sense="sup", tol=1e-5),
        ]
        for g, w in zip(got, want, strict=True):
            for a, b in zip(_fields(g), _fields(w), strict=True):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    pool.drop("a")
    assert set(pool.keys) == {"b"}
    pool.close()
    assert not pool.alive


def test_worker_errors_reach_the_caller_with_their_type(workers):
    _z, xq, beta, F, v = _path_instance()
    pool = workers(1)
    pool.create("bad", beta, F, np.zeros(3))  # states of the wrong length
    pool.submit("bad", v, 0.05)
    with pytest.raises(ShapeError, match="states must have one row per query"):
        pool.result("bad")
    assert not pool.alive  # stopped: the replies still owed would be out of step
    pool.create("ok", beta, F, xq)  # a later request starts fresh processes
    pool.submit("ok", v, -1.0)
    with pytest.raises(InputError, match="eps must be finite and >= 0"):
        pool.result("ok")


def test_a_dead_worker_is_a_numerical_error(workers):
    _z, xq, beta, F, v = _path_instance()
    pool = workers(1)
    pool.create("p", beta, F, xq)
    pool.submit("p", v, 0.05)
    pool.result("p")
    pool._procs[0].kill()
    pool._procs[0].wait()
    with pytest.raises(NumericalError, match="worker process exited unexpectedly"):
        pool.submit("p", v, 0.05)
        pool.result("p")


@pytest.mark.parametrize("n", [0, -1, 1.5, True, "2"])
def test_bad_number_of_workers(n):
    with pytest.raises(InputError, match="integer >= 1"):
        PathWorkers(n)


def test_two_paths_in_one_process_answer_in_any_order(workers):
    _z, xq, beta, F, v = _path_instance(seed=5)
    pool = workers(1)
    pool.create("a", beta, F, xq)
    pool.create("b", beta[::-1], F, None)
    pool.submit("a", v, 0.05, tol=1e-5)
    pool.submit("b", v, 0.1, tol=1e-5)
    with pytest.raises(RuntimeError, match="already has a solve in flight"):
        pool.submit("a", v, 0.05)
    b = pool.result("b")  # a's reply comes first and is kept for it
    a = pool.result("a")
    want_a = SupportPath(beta, factor=F, states=xq).solve(v, 0.05, tol=1e-5)
    want_b = SupportPath(beta[::-1], factor=F).solve(v, 0.1, tol=1e-5)
    np.testing.assert_allclose(a.values, want_a.values, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.values, want_b.values, rtol=0, atol=1e-12)


def test_a_freed_handle_frees_its_path_in_the_worker(workers):
    import gc

    from kdrc.ambiguity.mmd_support import _PathHandle

    _z, xq, beta, F, v = _path_instance()
    pool = workers(1)
    h = _PathHandle.new(beta, F, xq, pool)
    first = h.key
    h.submit(v, 0.05)
    assert np.all(np.isfinite(h.result().values))
    del h
    gc.collect()
    h2 = _PathHandle.new(beta, F, xq, pool)  # the stale path is dropped first
    assert set(pool.keys) == {h2.key} and first != h2.key
    h2.submit(v, 0.05)
    assert np.all(np.isfinite(h2.result().values))
