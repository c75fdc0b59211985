"""The exact MMD ball restricted to distributions on a finite support (``mmd-support``).

The convex programmes themselves are in :mod:`kdrc.solvers.mmd_support` (one
query at a time, column generation) and :mod:`kdrc.solvers.support_path` (all
queries of a stage along the path of query states); each action's path may live
in a worker process (:mod:`kdrc.solvers.path_workers`).
"""

from __future__ import annotations

import functools
import itertools
import warnings
import weakref
from dataclasses import dataclass, field

import numpy as np

from kdrc.ambiguity.base import (
    Bound,
    Sense,
    WorstCase,
    _check_calibration,
    _radii,
    check_values,
    per_gram,
    register,
    resolve_radii,
    row_block,
)
from kdrc.ambiguity.calibration import RadiusCalibration
from kdrc.core.errors import InputError, NumericalError, ShapeError
from kdrc.core.validation import positive
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.lowrank import pivoted_cholesky
from kdrc.solvers.mmd_support import support_worst_case
from kdrc.solvers.path_workers import PathWorkers, blas_threads, usable_cpus
from kdrc.solvers.support_path import SupportPath

__all__ = ["EXACT_FLOPS", "PARALLEL_MIN_SIZE", "PATH_FLOPS", "MMDSupport"]

#: Flop equivalents of one worst case per support point, for the resource estimate:
#: the path solver (0.37 ms a worst case over 7000 points, serial, in
#: benchmarks/bench_mmd_support.py) and column generation (about 25 ms), at 10⁹ flop/s.
PATH_FLOPS = 53.0
EXACT_FLOPS = 3600.0


@register
@dataclass(frozen=True, eq=False)
class MMDSupport:
    """The exact MMD ball restricted to distributions on a finite support.

    ``P = Σ_j w_j δ_{z_j}``, ``w`` in the simplex, ``‖Σ_j w_j φ(z_j) − ψ̂(x, a)‖ ≤ ε``.
    It is a genuine set of probability distributions, so its safety value is never
    below the RKHS-ball relaxation (:class:`MMDBall`) at the same radius; the two
    bracket the value of the exact MMD ball (up to the support).  Each worst case
    is a convex programme solved with certified primal and dual bounds
    (:mod:`kdrc.solvers.mmd_support`); the DP uses the conservative (dual) side, so a
    safety value is a certified lower bound of the support-restricted robust value.
    The output kernel's Gram on the support is used through a pivoted-Cholesky
    factor (``rank_tol``); its ball contains the exact one, which is conservative.

    Parameters
    ----------
    radii : sequence of float, or "auto"
    support : (k, d) array, optional
        Support points; default the data's next states.  A user grid is
        allowed; the DP then also computes values there.
    confidence, replicates, seed
        For ``radii = "auto"`` (bootstrap, :mod:`kdrc.ambiguity.calibration`).
    tol : float
        Target certified gap per worst case, relative to the range of the values.
        The DP keeps the conservative (dual) side, so over ``N`` stages a safety
        value is at most about ``N · tol`` below the support-restricted optimum.
    rank_tol : float
        Pivoted-Cholesky tolerance of the support Gram (max residual diagonal,
        relative).
    block : int
        Queries solved together (``solver = "exact"``).
    solver : {"path", "exact"}
        ``"path"`` (default): all queries of a stage at once, a few anchors
        solved exactly and the others certified from their neighbours along
        the path of query states (:mod:`kdrc.solvers.support_path`); ``"exact"``: column
        generation at every query (:mod:`kdrc.solvers.mmd_support`).  Both report
        certified bounds; the path solver does far less work.  In a safety or
        reach-avoid DP only the queries whose values the DP uses (inside the
        safe set, outside the target) are solved; the others, whose values are
        then discarded, get the nominal expectation (which only ranks the
        actions reported there).
    report_bounds : bool
        Also keep the other (primal) bound of every worst case: the DP then
        records, at each output point and stage, the other side of that
        stage's Bellman backup (``DPResult.bounds.step``), so the certified gap
        of each step can be read off, and a bracket of the DP value itself
        (``DPResult.bounds.value``): the exact robust value,
        with every inner problem solved exactly, lies between ``result.values``
        and these values.  They carry the largest gap on the support from stage
        to stage (the backup is nonexpansive), so they are conservative.
    workers : int or "auto"
        Processes that solve the actions' paths side by side (``solver =
        "path"``); each action's path stays in one process from stage to
        stage, so the values do not depend on it (up to round-off: BLAS
        threading differs).  ``"auto"`` (default): one per action, up to the
        usable CPUs and this process's BLAS thread budget (so inside
        ``threadpool_limits(1)``, e.g. a dask task, it stays at 1), when a
        path has at least ``PARALLEL_MIN_SIZE`` (queries × support points)
        entries; else 1 (in this process).  The processes are plain Python
        subprocesses (:mod:`kdrc.solvers.path_workers`), stopped when the solve ends.
        If they cannot start, ``"auto"`` warns once and solves in this process;
        an explicit count raises :class:`~kdrc.core.errors.NumericalError`.
    """

    radii: tuple[float, ...] | str = (0.0, 0.01, 0.05)
    support: tuple[tuple[float, ...], ...] | None = None
    confidence: float = 0.95
    replicates: int = 100
    seed: int = 0
    tol: float = 1e-4
    rank_tol: float = 1e-8
    block: int = 1024
    solver: str = "path"
    report_bounds: bool = False
    workers: int | str = "auto"
    name: str = field(default="mmd-support", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "radii", _radii(self.radii))
        _check_calibration(self)
        if self.support is not None:
            Z = np.asarray(self.support, dtype=float)
            if Z.ndim == 1:
                Z = Z[:, None]
            if Z.ndim != 2 or Z.shape[0] < 1 or not np.all(np.isfinite(Z)):
                raise InputError("mmd-support: support must be a finite (k, d) array of points")
            object.__setattr__(self, "support", tuple(map(tuple, Z.tolist())))
        positive(self.tol, "mmd-support tol")
        if not isinstance(self.report_bounds, bool):
            raise InputError(
                f"mmd-support: report_bounds must be true or false, got {self.report_bounds!r}"
            )
        if self.solver not in ("path", "exact"):
            raise InputError(f"mmd-support: solver must be 'path' or 'exact', got {self.solver!r}")
        w = self.workers
        if w != "auto" and (
            isinstance(w, bool) or not isinstance(w, int | np.integer) or int(w) < 1
        ):
            raise InputError(f"mmd-support: workers must be 'auto' or an integer >= 1, got {w!r}")

    def stage_flops(self, *, m: int, queries: int, actions: int, radii: int) -> float:
        """Flops of one stage's programmes (:func:`kdrc.ambiguity.base.stage_flops`):
        ``queries × actions × radii`` worst cases over ``k`` support points (the data's
        next states by default), each about :data:`PATH_FLOPS` ``× k`` on the path
        solver and :data:`EXACT_FLOPS` ``× k`` by column generation — measured at the
        paper's size (docs/mmd-support.md: 0.37 ms and about 25 ms a worst case over
        7000 points, serial, at 10⁹ flop/s)."""
        k = m if self.support is None else len(self.support)
        per = PATH_FLOPS if self.solver == "path" else EXACT_FLOPS
        return float(queries) * actions * radii * per * k

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundMMDSupport:
        d = cme.transitions_.state_dim
        Zs = None if self.support is None else np.asarray(self.support, dtype=float)
        if Zs is not None and Zs.shape[1] != d:
            raise ShapeError(
                f"mmd-support: the support grid has dimension {Zs.shape[1]}, "
                f"the data's states have dimension {d}"
            )
        radii, cal = resolve_radii(self, cme, actions)
        return _BoundMMDSupport(cme, radii, self, Zs, cal)


@dataclass(eq=False)
class _BoundMMDSupport(Bound):
    cme: ConditionalMeanEmbedding
    radii: tuple[float, ...]
    spec: MMDSupport
    support_points: np.ndarray | None  # support points whose values the DP must provide
    calibration: RadiusCalibration | None = None
    # what the solver did so far (diagnostics()): the largest certified gap, restorations,
    # worst cases solved and, for the path solver, exact anchor solves
    _stats: dict = field(default_factory=lambda: {"max_gap": 0.0, "restored": 0, "solved": 0})
    _warm: dict = field(default_factory=dict)  # per-gram state for grams without a cache
    _processes: dict = field(default_factory=dict)  # "pool": the path solver's PathWorkers

    #: worst_case takes ``needed`` (the rows whose values the DP keeps)
    skips_rows = True

    @functools.cached_property
    def _factors(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Pivoted-Cholesky factor rows of the output kernel's Gram on the support and, for
        a custom support, on the next states (where the centre ψ̂ lives): computed at the
        first worst case, so binding (e.g. loading a saved result) factorises nothing."""
        Xn = self.cme.transitions_.next_states
        kernel, tol = self.cme.output_kernel_, self.spec.rank_tol
        if self.support_points is None:
            F, _ = pivoted_cholesky(kernel, Xn, tol=tol, max_rank=min(Xn.shape[0], 3000))
            return F, None
        U = np.vstack([self.support_points, Xn])  # the distributions live on Z
        F, _ = pivoted_cholesky(kernel, U, tol=tol, max_rank=min(U.shape[0], 3000))
        k = self.support_points.shape[0]
        return F[:k], F[k:]

    @property
    def F(self) -> np.ndarray:
        """Factor rows of the support points."""
        return self._factors[0]

    @property
    def F_centre(self) -> np.ndarray | None:
        """Factor rows of the next states (custom support only)."""
        return self._factors[1]

    @property
    def gap_tol(self) -> float:
        """Certified gap of each worst case, relative to the range of the values: the DP
        treats actions whose bounds differ by less as tied (broken by the nominal value)."""
        return float(self.spec.tol)

    @property
    def keeps_other_side(self) -> bool:
        return self.spec.report_bounds

    def diagnostics(self) -> dict:
        return dict(self._stats)

    def worst_case(
        self, values, gram, actions, sense: Sense, *, support_values=None, needed=None
    ) -> WorstCase:
        V = check_values(values, gram, len(self.radii))
        if self.support_points is not None:
            if support_values is None:
                raise InputError("mmd-support with a support grid needs the values on the grid")
            Vs = np.asarray(support_values, dtype=float)
        else:
            Vs = V
        acts = np.asarray(actions, dtype=float)
        n = gram.shape[0]
        rows = np.arange(n) if needed is None else np.nonzero(np.asarray(needed, dtype=bool))[0]
        out = np.empty((n, acts.shape[0], len(self.radii)))
        if rows.size < n:  # values the DP discards: the nominal expectation ranks the actions
            lo, hi = Vs.min(axis=0), Vs.max(axis=0)
            nom = self.cme.expect(V, gram=gram, actions=acts)
            out[:] = np.clip(nom, lo[None, None, :], hi[None, None, :])
        other = out.copy() if self.spec.report_bounds else None
        if rows.size:
            if self.spec.solver == "path":
                self._path_worst_case(Vs, gram, acts, sense, rows, out, other)
            else:
                self._exact_worst_case(Vs, gram, acts, sense, rows, out, other)
        return WorstCase(out, other)

    def _weights(self, gram, acts, rows: np.ndarray, j: int):
        """CME weights of action ``j`` at ``rows`` (re-expressed on a grid support) and the
        radius enlargement of that re-expression."""
        parts = []
        for start in range(0, gram.shape[0], self.spec.block):
            sl = slice(start, min(start + self.spec.block, gram.shape[0]))
            sel = rows[(rows >= sl.start) & (rows < sl.stop)]
            if sel.size:
                B = self.cme.weights(None, acts[j : j + 1], gram=row_block(gram, sl))[:, 0, :]
                parts.append(B[sel - sl.start])
        beta = np.vstack(parts)
        extra_eps = np.zeros(beta.shape[0])
        if self.F_centre is not None:
            # represent the centre on the support by least squares; the ball
            # around it is enlarged by the residual, so it contains the exact one
            b = beta @ self.F_centre
            coef, *_ = np.linalg.lstsq(self.F.T, b.T, rcond=None)
            beta = coef.T
            extra_eps = np.linalg.norm(beta @ self.F - b, axis=1)
        return beta, extra_eps

    def _record(self, sol) -> None:
        d = self._stats
        d["max_gap"] = max(d["max_gap"], float(np.max(sol.gap, initial=0.0)))
        d["restored"] += int(np.sum(sol.restored))
        d["solved"] += int(sol.values.shape[0])
        if hasattr(sol, "exact_solves"):
            d["exact_solves"] = d.get("exact_solves", 0) + int(sol.exact_solves)

    def _path_worst_case(self, Vs, gram, acts, sense, rows, out, other) -> None:
        states = getattr(gram, "states", None)
        M = acts.shape[0]
        pool = self._pool(M, rows.size)
        store = per_gram(self, gram)
        entries = []
        for j in range(M):
            entry = store.get(("path", j))
            if (
                entry is None
                or entry[0] is not gram
                or not np.array_equal(entry[1], rows)
                or (entry[2].pool is not pool)
                or not entry[2].usable
            ):
                if entry is not None:
                    entry[2].drop()
                beta, extra_eps = self._weights(gram, acts, rows, j)
                st = None if states is None or len(states) != gram.shape[0] else states[rows]
                entry = (gram, rows, _PathHandle.new(beta, self.F, st, pool), extra_eps)
                store[("path", j)] = entry
            entries.append(entry)
        for r, eps in enumerate(self.radii):
            # every action's path first (in parallel when they live in worker processes)
            for _, _, path, extra_eps in entries:
                path.submit(Vs[:, r], eps + extra_eps, sense=sense, tol=self.spec.tol)
            for j, (_, _, path, _) in enumerate(entries):
                sol = path.result()
                out[rows, j, r] = sol.values
                if other is not None:
                    other[rows, j, r] = sol.primal
                self._record(sol)

    def _pool(self, n_actions: int, n_queries: int) -> PathWorkers | None:
        """The worker processes of the path solver, or None to solve in this process."""
        w = self.spec.workers
        if w == "auto":
            big = n_queries * self.F.shape[0] >= PARALLEL_MIN_SIZE
            w = min(n_actions, usable_cpus(), blas_threads()) if big else 1
        w = min(int(w), n_actions)
        if w <= 1 or (self.spec.workers == "auto" and self._processes.get("unavailable")):
            return None
        pool = self._processes.get("pool")
        if pool is None or pool.n != w:
            if pool is not None:
                pool.close()
            pool = PathWorkers(w)
            try:
                pool.start()
            except NumericalError as exc:
                if self.spec.workers != "auto":
                    raise
                # e.g. an embedded interpreter without a usable sys.executable: say so once
                warnings.warn(f"mmd-support: {exc}; solving in this process", RuntimeWarning, 2)
                self._processes["unavailable"] = True
                return None
            self._processes["pool"] = pool
        return pool

    def release(self) -> None:
        """Stop the path solver's worker processes (started again when next needed)."""
        pool = self._processes.pop("pool", None)
        if pool is not None:
            pool.close()

    def _exact_worst_case(self, Vs, gram, acts, sense, rows, out, other) -> None:
        for j in range(acts.shape[0]):
            store = per_gram(self, gram)
            entry = store.get(("exact", j))
            if entry is None or entry[0] is not gram or not np.array_equal(entry[1], rows):
                beta, extra_eps = self._weights(gram, acts, rows, j)
                entry = (gram, rows, beta, extra_eps, {})
                store[("exact", j)] = entry
            _, _, beta, extra_eps, warm = entry
            for r, eps in enumerate(self.radii):
                for start in range(0, rows.size, self.spec.block):
                    sl = slice(start, min(start + self.spec.block, rows.size))
                    sol = support_worst_case(
                        Vs[:, r],
                        beta[sl],
                        eps + extra_eps[sl],
                        factor=self.F,
                        sense=sense,
                        tol=self.spec.tol,
                        warm=warm.get((start, r)),
                    )
                    warm[(start, r)] = sol
                    out[rows[sl], j, r] = sol.values
                    if other is not None:
                        other[rows[sl], j, r] = sol.primal
                    self._record(sol)


#: ``workers = "auto"`` solves the actions' paths in worker processes from this many
#: (queries × support points) of one action: below it the processes' start (about a
#: second) and the transfer of the weights cost more than the second core gains.
PARALLEL_MIN_SIZE = 4_000_000


class _PathHandle:
    """One action's :class:`SupportPath`, in this process or in a worker process."""

    _keys = itertools.count()

    def __init__(self, local: SupportPath | None, pool: PathWorkers | None, key) -> None:
        self.local, self.pool, self.key = local, pool, key
        self._args = None

    @classmethod
    def new(cls, beta, factor, states, pool: PathWorkers | None) -> _PathHandle:
        if pool is None:
            return cls(SupportPath(beta, factor=factor, states=states), None, None)
        key = next(cls._keys)
        pool.create(key, beta, factor, states)
        handle = cls(None, pool, key)
        # freed with the query Gram that holds it: the worker frees the path too
        weakref.finalize(handle, pool.forget, key)
        return handle

    @property
    def usable(self) -> bool:
        return self.pool is None or (self.pool.alive and self.key in self.pool.keys)

    def submit(self, v, eps, **kwargs) -> None:
        if self.pool is None:
            self._args = (v, eps, kwargs)
        else:
            self.pool.submit(self.key, v, eps, **kwargs)

    def result(self):
        if self.pool is None:
            v, eps, kwargs = self._args
            self._args = None
            return self.local.solve(v, eps, **kwargs)
        return self.pool.result(self.key)

    def drop(self) -> None:
        if self.pool is not None and self.usable:
            self.pool.drop(self.key)
