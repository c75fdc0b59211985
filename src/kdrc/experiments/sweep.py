"""A parameter sweep of a problem file (``kdrc sweep``): data sets × λ × γ, every radius.

:func:`plan_sweep` checks everything a sweep needs before any work starts: the
ambiguity set and the radii, the data (the file's, or fresh data sets of a known
system drawn per seed with :class:`~kdrc.reference.systems.TransitionSampler`), the
output points and the template embedding, and whether there is an exact ground truth
(:func:`kdrc.validation.exact_solver`).  :meth:`SweepPlan.run` computes the ground
truth, runs :func:`kdrc.distributed.sweep` (serially, on a LocalCluster or on a dask
scheduler) and writes ``sweep.csv``, ``sweep.npz`` and ``metadata.json`` into a folder,
atomically; it returns a :class:`SweepRun` with what it wrote::

    from kdrc.config import load_config
    from kdrc.experiments.sweep import plan_sweep

    cfg = load_config("problem.toml")
    run = plan_sweep(cfg, regularizations=[0.1, "auto"], problem_file="problem.toml").run(
        "sweep/", scheduler="serial"
    )
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kdrc.core.errors import InputError, KdrcError
from kdrc.core.provenance import run_metadata
from kdrc.experiments.tcl import Progress, _Steps

__all__ = ["SWEEP_COLUMNS", "SWEEP_FILES", "SweepPlan", "SweepRun", "check_sweepable", "plan_sweep"]

#: Files a sweep writes into its folder.
SWEEP_FILES = ("sweep.csv", "sweep.npz", "metadata.json")

#: Columns of ``sweep.csv``.
SWEEP_COLUMNS = (
    "task",
    "dataset",
    "seed",
    "regularization",
    "gamma",
    "radius",
    "m",
    "lambda",
    "lambda_eff",
    "gamma_used",
    "rank",
    "points",
    "mean_value",
    "mean_value_in_safe_set",
    "mae",
    "max_error",
    "fit_seconds",
    "solve_seconds",
)


def _radii_words(n: int) -> str:
    return f"{n} radius" if n == 1 else f"{n} radii"


def _sweep_ambiguity(cfg, radii: tuple[float, ...] | None) -> Any:
    """The sweep's ambiguity set: the problem file's own set (None for nominal, so that
    radii > 0 sweep the MMD ball), checked against the radii that replace the set's."""
    if radii is not None:
        bad = [r for r in radii if r < 0]
        if bad:
            raise InputError(f"--radii: a radius must be >= 0, got {bad[0]:g}")
    if cfg.ambiguity.type == "nominal":
        return None
    amb = cfg.build_ambiguity()
    has_radii = "radii" in {f.name for f in dataclasses.fields(amb) if f.init}
    if radii is not None and not has_radii and radii != tuple(amb.radii):
        # a real limit: this set's radius is fixed at 0, there is nothing to sweep
        raise InputError(
            f"{cfg.source or 'config'}: ambiguity.type = {cfg.ambiguity.type!r} has no radii; "
            "--radii needs a set with radii (mmd-ball, mmd-support)"
        )
    return amb


def _radii_label(amb: Any, given: tuple[float, ...] | None) -> tuple[Any, str]:
    """The radii of every sweep task (for metadata) and how many, in words."""
    if given is not None:
        return list(given), _radii_words(len(given))
    r = (0.0,) if amb is None else amb.radii
    if r == "auto":
        return "auto", "the calibrated radius"
    return list(r), _radii_words(len(r))


def _fmt_gamma(g: Any) -> Any:
    """A γ as written to sweep.csv and metadata.json: one per dimension joined by ':'."""
    if isinstance(g, list | tuple):
        return ":".join(f"{x:.10g}" for x in g)
    return g


def _where(scheduler: str | None, workers: int) -> str:
    """Where the tasks run, in words."""
    return {None: f"a LocalCluster of {workers} workers", "serial": "serial"}.get(
        scheduler, scheduler
    )


@contextlib.contextmanager
def _connect_quietly(scheduler: str | None, workers: int, timeout: float) -> Iterator[Any]:
    """:func:`kdrc.distributed.connect` with dask's own log lines held back (the error
    raised is one :class:`~kdrc.core.errors.KdrcError`)."""
    from kdrc.distributed import connect

    loggers = [logging.getLogger(n) for n in ("distributed", "tornado", "asyncio")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        with contextlib.ExitStack() as inner:
            try:
                client = inner.enter_context(connect(scheduler, n_workers=workers, timeout=timeout))
            except KdrcError:
                raise
            except Exception as exc:  # e.g. tls:// without a TLS configuration
                raise KdrcError(
                    f"cannot connect to the dask scheduler at {scheduler}: "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
            for lg in loggers:  # warnings of a working cluster are not errors of ours
                lg.setLevel(logging.ERROR)
            yield client
    finally:
        for lg, lv in zip(loggers, levels, strict=True):
            lg.setLevel(lv)


@dataclass(frozen=True, eq=False)
class SweepRun:
    """What :meth:`SweepPlan.run` computed and wrote to :attr:`path`.

    Attributes
    ----------
    path : Path
        The folder written.
    columns : tuple of str
        The columns of ``sweep.csv`` (:data:`SWEEP_COLUMNS`).
    table : list of list
        The rows of ``sweep.csv``, one per configuration and radius (None: empty).
    arrays : dict of str to array
        The arrays of ``sweep.npz``: ``values`` and ``policy_index`` (rows × points),
        ``points``, ``radius`` and ``task`` (per row), ``actions``, ``state_names``
        and, with a ground truth, ``reference``.
    metadata : dict
        The contents of ``metadata.json``.
    configurations : int
        Configurations (tasks) swept.
    seeded : bool
        Whether the data sets were drawn per seed.
    has_safe_set : bool
        Whether the problem has a safe set (column ``mean_value_in_safe_set``).
    has_reference : bool
        Whether there was an exact ground truth (columns ``mae``, ``max_error``).
    where : str
        Where the tasks ran, in words.
    sweep_seconds : float
        Seconds of :func:`kdrc.distributed.sweep`.
    """

    path: Path
    columns: tuple[str, ...]
    table: list[list[Any]]
    arrays: dict[str, np.ndarray]
    metadata: dict[str, Any]
    configurations: int
    seeded: bool
    has_safe_set: bool
    has_reference: bool
    where: str
    sweep_seconds: float

    @property
    def rows(self) -> int:
        """Rows of ``sweep.csv``."""
        return len(self.table)


@dataclass(frozen=True, eq=False)
class SweepPlan:
    """A checked sweep, ready to run (from :func:`plan_sweep`).

    Attributes
    ----------
    config : Config
        The problem file.
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    ambiguity : ambiguity set or None
        The file's set (None: nominal).
    radii : tuple of float or None
        Radii replacing the set's (None: the set's own).
    regularizations : list
        λ of the configurations (numbers or ``"auto"``).
    gammas : list
        γ of the configurations (None: the file's kernel).
    seeds : list of int or None
        Data seeds (None: the file's data).
    data : Transitions or TransitionSampler
        The data set, or the sampler called with each seed.
    points : (G, d) array
        The output points: the file's grid, or for a cost problem without one a tensor
        grid over the data's range.
    embedding : ConditionalMeanEmbedding
        The template embedding, unfitted.
    system : object or None
        The true system (for the ground truth and the seeded data).
    system_name : str or None
    noise : str or None
        The system's noise, in words.
    ground_truth : str
        The exact solver, or why there is none, in words.
    data_info : dict
        Where the data came from (``metadata.json``'s ``data``).
    problem_file : Path or None
    """

    config: Any
    problem: Any
    ambiguity: Any
    radii: tuple[float, ...] | None
    regularizations: list[float | str]
    gammas: list[float | tuple[float, ...] | None]
    seeds: list[int] | None
    data: Any
    points: np.ndarray
    embedding: Any
    system: Any
    system_name: str | None
    noise: str | None
    ground_truth: str
    data_info: dict[str, Any]
    problem_file: Path | None
    _solver: Any
    _cells: int | None
    _start: float

    @property
    def configurations(self) -> int:
        """Configurations (tasks): data sets × λ × γ."""
        n_data = len(self.seeds) if self.seeds is not None else 1
        return n_data * len(self.regularizations) * len(self.gammas)

    @property
    def has_reference(self) -> bool:
        """Whether there is an exact ground truth (a system with 1-D or 2-D states)."""
        return self._solver is not None

    def run(
        self,
        out: str | os.PathLike,
        *,
        scheduler: str | None = "serial",
        workers: int = 2,
        timeout: float = 10.0,
        force: bool = False,
        progress: Progress | None = None,
        extra_metadata: dict | None = None,
    ) -> SweepRun:
        """Compute the ground truth, run the sweep and write it into ``out``.

        Parameters
        ----------
        out : path
            Folder to write (``sweep.csv``, ``sweep.npz``, ``metadata.json``), atomically.
        scheduler : str or None
            ``"serial"`` (no dask), None (a LocalCluster of ``workers`` workers in this
            process) or the address of a dask scheduler.
        workers : int
            Workers of the LocalCluster.
        timeout : float
            Seconds to wait for a remote scheduler.
        force : bool
            Replace an existing folder.
        progress : callable, optional
            ``progress(description, done, total)``, see :data:`kdrc.experiments.tcl.Progress`.
        extra_metadata : dict, optional
            Entries of the provenance stamp (a command line, its arguments); they win
            over the stamp's own keys.

        Returns
        -------
        SweepRun
        """
        from kdrc.distributed import sweep
        from kdrc.io.folders import Staging, json_text
        from kdrc.io.tables import atomic_write_text, file_sha256, table_csv

        rep = _Steps(progress)
        P = self.points
        prob = self.problem
        where = _where(scheduler, workers)
        _, rad_words = _radii_label(self.ambiguity, self.radii)
        with contextlib.ExitStack() as stack:
            client = None
            if scheduler != "serial":  # connect first: an unreachable scheduler fails fast
                client = stack.enter_context(_connect_quietly(scheduler, workers, timeout))
            reference = None
            ref_info: dict[str, Any] = {"method": None}
            if self.system is not None:
                ref_info = {"method": self.ground_truth, "cells": self._cells}
                if self._solver is not None:
                    with rep.step(f"ground truth ({self.ground_truth})"):
                        tg = time.perf_counter()
                        reference = self._solver().value(P, 0)
                        ref_info["seconds"] = round(time.perf_counter() - tg, 3)
            ts = time.perf_counter()
            with rep.step(f"{self.configurations} configuration(s) × {rad_words} ({where})"):
                rows = sweep(
                    self.data,
                    prob,
                    scheduler=client if client is not None else "serial",
                    embedding=self.embedding,
                    ambiguity=self.ambiguity,
                    radii=self.radii,
                    regularizations=self.regularizations,
                    gammas=self.gammas,
                    seeds=self.seeds,
                    points=P,
                    reference=reference,
                )
            sweep_s = time.perf_counter() - ts

        safe_set = prob.state_sets.get("safe_set")
        inside = None if safe_set is None else np.asarray(safe_set.contains(P))
        table = []
        for row in rows:
            v = np.asarray(row["values"])
            row = {
                **row,
                "gamma": _fmt_gamma(row["gamma"]),
                "gamma_used": _fmt_gamma(row["gamma_used"]),
                "points": int(v.size),
                "mean_value_in_safe_set": (
                    float(v[inside].mean()) if inside is not None and inside.any() else None
                ),
            }
            table.append([row.get(c) for c in SWEEP_COLUMNS])
        cfg = self.config
        arrays = {
            "values": np.asarray([r["values"] for r in rows], dtype=float),
            "policy_index": np.asarray([r["policy_index"] for r in rows], dtype=np.int64),
            "points": P,
            "radius": np.asarray([r["radius"] for r in rows], dtype=float),
            "task": np.asarray([r["task"] for r in rows], dtype=np.int64),
            "actions": prob.action_array,
            "state_names": np.asarray(list(cfg.data.state)),
        }
        if reference is not None:
            arrays["reference"] = reference
        rad_list, _ = _radii_label(self.ambiguity, self.radii)
        pf = self.problem_file
        staging = Staging(out, force)
        with rep.step("writing the sweep"), staging as tmp:
            atomic_write_text(tmp / "sweep.csv", table_csv(list(SWEEP_COLUMNS), table))
            with open(tmp / "sweep.npz", "wb") as fh:
                np.savez_compressed(fh, **arrays)
            meta = {
                **run_metadata(**(extra_metadata or {})),
                "problem_file": str(pf.resolve()) if pf is not None else None,
                "problem_file_sha256": file_sha256(pf) if pf is not None else None,
                "data": self.data_info,
                "system": self.system_name,
                "noise": self.noise,
                "ground_truth": ref_info,
                "scheduler": scheduler or "LocalCluster",
                "workers": workers if scheduler is None else None,
                "ambiguity": cfg.ambiguity.type,
                "radii": rad_list,
                "regularizations": self.regularizations,
                "gammas": [_fmt_gamma(g) for g in self.gammas],
                "configurations": self.configurations,
                "rows": len(rows),
                "points": int(P.shape[0]),
                "sweep_seconds": round(sweep_s, 3),
                "run_seconds": round(time.perf_counter() - self._start, 3),
            }
            atomic_write_text(tmp / "metadata.json", json_text(meta))
        return SweepRun(
            path=staging.final,
            columns=SWEEP_COLUMNS,
            table=table,
            arrays=arrays,
            metadata=meta,
            configurations=self.configurations,
            seeded=self.seeds is not None,
            has_safe_set=inside is not None,
            has_reference=reference is not None,
            where=where,
            sweep_seconds=sweep_s,
        )


def check_sweepable(config) -> None:
    """Refuse a config a sweep cannot vary: ``embedding.noise = "additive"`` (its model has
    no λ, γ or radii; it chooses its own).

    Raises
    ------
    InputError
        Naming the file and what to do instead.
    """
    if config.embedding.additive:
        raise InputError(
            f"{config.source or 'config'}: a sweep varies the embedding's λ and γ and the "
            "ambiguity radii; embedding.noise = 'additive' has none of them (its model chooses "
            "its own): solve it with kdrc solve"
        )


def plan_sweep(
    config: Any,
    *,
    radii: Sequence[float] | None = None,
    regularizations: Sequence[float | str] | None = None,
    gammas: Sequence[float | Sequence[float] | None] | None = None,
    seeds: Sequence[int] | None = None,
    system: Any = None,
    system_name: str | None = None,
    noise: str | None = None,
    samples: int = 1000,
    lower: Sequence[float] | None = None,
    upper: Sequence[float] | None = None,
    cells: int | None = None,
    problem_file: str | os.PathLike | None = None,
) -> SweepPlan:
    """Check a sweep of a problem file and prepare it (nothing is fitted or solved).

    Parameters
    ----------
    config : Config
        The problem file (:func:`kdrc.config.load_config`).  Each configuration
        fits a clone of its embedding with the configuration's λ and γ and solves its
        ambiguity set: what ``kdrc solve`` gives for that configuration.
    radii : sequence of float, optional
        Radii replacing the ambiguity set's (for sets with radii; a nominal file sweeps
        the MMD ball of these radii).
    regularizations : sequence, optional
        λ values or ``"auto"``, in the file's convention (default: the file's λ).
    gammas : sequence, optional
        γ of a Gaussian state kernel, a number or one per state dimension (default: the
        file's kernel).
    seeds : sequence of int, optional
        Draw a fresh data set of ``system`` per seed instead of reading the file's data.
    system : a system of :mod:`kdrc.reference.systems`, optional
        The true system: the ground truth (1-D and 2-D states) and the simulator for
        ``seeds``.
    system_name, noise : str, optional
        The system's name and its noise in words (for metadata).
    samples : int
        Transitions per seeded data set.
    lower, upper : sequence of float, optional
        The box seeded states are drawn from (required with ``seeds``).
    cells : int, optional
        Cells per dimension of the ground-truth grid DP.
    problem_file : path, optional
        The problem file (its path and SHA-256 go into metadata.json).

    Returns
    -------
    SweepPlan

    Raises
    ------
    InputError
        Radii the set cannot take, seeds without a system or a box, a system whose
        dimensions are not the file's; a file with ``embedding.noise = "additive"``.
    """
    from kdrc.io.tables import file_sha256
    from kdrc.reference.systems import TransitionSampler
    from kdrc.validation import exact_solver

    start = time.perf_counter()
    check_sweepable(config)
    rad = None if radii is None else tuple(float(r) for r in radii)
    amb = _sweep_ambiguity(config, rad)
    regs = list(regularizations) if regularizations else [config.embedding.regularization]
    gams = list(gammas) if gammas else [None]
    seed_list = None if seeds is None else [int(s) for s in seeds]
    if system is not None and (
        system.state_dim != config.state_dim or system.action_dim != config.action_dim
    ):
        raise InputError(
            f"system {system_name or type(system).__name__} has {system.state_dim}-D states and "
            f"{system.action_dim}-D actions; the problem file has {config.state_dim} and "
            f"{config.action_dim} (data.state, data.action)"
        )
    prob = config.build_problem()
    data_info: dict[str, Any]
    if seed_list is not None:
        if system is None or lower is None or upper is None:
            raise InputError("seeds draw fresh data sets of a system: give a system and its box")
        data: Any = TransitionSampler(
            system,
            int(samples),
            tuple(lower),
            tuple(upper),
            actions=tuple(tuple(a) for a in prob.action_array.tolist()),
            state_names=config.data.state,
            action_names=config.data.action,
        )
        tr0 = data(seed_list[0])
        data_info = {
            "simulated": system_name,
            "noise": noise,
            "samples": int(samples),
            "seeds": seed_list,
            "lower": list(lower),
            "upper": list(upper),
        }
    else:
        tr0 = data = config.load_data()
        data_info = {"file": str(config.data.path), "sha256": file_sha256(config.data.path)}
    P = config.grid()
    if P.size == 0:  # cost without a grid: the data's range
        n = config.state_dim
        k = 35 if n == 1 else max(2, int(1000 ** (1.0 / n)))
        from kdrc.reference.groundtruth import tensor_grid

        P = tensor_grid(tr0.states.min(axis=0), tr0.states.max(axis=0), k)
    template = config.build_embedding(tr0)
    solver, desc, n_cells = None, "no system", None
    if system is not None:
        solver, desc, n_cells = exact_solver(system, prob, P, tr0.states, cells)
    return SweepPlan(
        config=config,
        problem=prob,
        ambiguity=amb,
        radii=rad,
        regularizations=regs,
        gammas=gams,
        seeds=seed_list,
        data=data,
        points=P,
        embedding=template,
        system=system,
        system_name=system_name,
        noise=noise,
        ground_truth=desc,
        data_info=data_info,
        problem_file=None if problem_file is None else Path(problem_file),
        _solver=solver,
        _cells=n_cells,
        _start=start,
    )
