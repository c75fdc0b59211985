"""The paper's TCL experiment (``kdrc reproduce tcl``).

Three methods on one data set of a thermostatically controlled load: the MMD ball
with the paper's settings and with the library's defaults, and the moment set of
Yang (2018) around the known system's mean and noise covariance, each against the
exact ground truth (grid DP).  :func:`reproduce_tcl` runs it and writes every file;
:func:`tcl_transitions` and :func:`tcl_methods` are its data and problem files (the
DP benchmarks use them too).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kdrc.core.provenance import run_metadata
from kdrc.reference.systems import TCL, sample_transitions

__all__ = [
    "TCL_GRID",
    "TCL_HORIZON",
    "TCL_MOMENT",
    "TCL_RADII",
    "TCL_REFERENCE",
    "TCL_SAFE",
    "Progress",
    "TCLReproduction",
    "reproduce_tcl",
    "tcl_methods",
    "tcl_transitions",
]

#: Output grid (lower, upper, points) of the paper's TCL experiment.
TCL_GRID = (18.0, 23.0, 35)
#: Safe set of the temperature.
TCL_SAFE = (19.0, 22.0)
#: Radii of the MMD ball.
TCL_RADII = (0.0, 0.01, 0.05)
#: Number of transitions of the safety problem.
TCL_HORIZON = 18
#: (b, c) of the paper's moment-set comparison.
TCL_MOMENT = (0.1, 1.5)
#: Methods drawn as one reference curve in every panel of reproduce.png (name -> colour).
TCL_REFERENCE = {"moment": "tab:red"}

#: ``progress(description, done, total)``: a step of work and how far it is; ``total`` is
#: None while a step of unknown length runs, and ``done == total`` when a step is done.
Progress = Callable[[str, int, int | None], None]


def tcl_transitions(system, samples: int, seed: int):
    """The transitions of the experiment: states uniform on the safe set."""
    return sample_transitions(
        system,
        samples,
        lower=[TCL_SAFE[0]],
        upper=[TCL_SAFE[1]],
        seed=seed,
        state_names=("temp",),
        action_names=("on",),
    )


def tcl_methods(data_file: str) -> dict[str, tuple[str, dict]]:
    """Problem files (as dicts) of the methods compared: name -> (title, document)."""
    base = {
        "data": {
            "path": data_file,
            "state": ["temp"],
            "action": ["on"],
            "next_state": ["temp_next"],
        },
        "problem": {
            "type": "safety",
            "horizon": TCL_HORIZON,
            "safe_set": {"lower": [TCL_SAFE[0]], "upper": [TCL_SAFE[1]]},
            "actions": [[0.0], [1.0]],
        },
        "ambiguity": {"type": "mmd-ball", "radii": list(TCL_RADII)},
        "output": {
            "grid": {"lower": [TCL_GRID[0]], "upper": [TCL_GRID[1]], "points": [TCL_GRID[2]]}
        },
    }
    paper = {
        **base,
        "kernel": {
            "state": {"type": "gaussian", "gamma": 100.0},
            "action": {"type": "cubic-spline"},
            "combine": "sum",
        },
        "embedding": {
            "regularization": 200.0,
            "convention": "unscaled",
            "bandwidth": "fixed",
            "normalize": False,
        },
    }
    # Yang's (2018) moment set around the known system's mean and noise covariance, the
    # paper's red curve; the library-default embedding only breaks tied decisions.
    moment = {
        **base,
        "ambiguity": {
            "type": "moment",
            "b": TCL_MOMENT[0],
            "c": TCL_MOMENT[1],
            "source": "system",
            "system": "tcl",
        },
    }
    return {
        "paper": ("paper's settings (sum kernel, λ = 200)", paper),
        "defaults": ("library defaults", dict(base)),
        "moment": (f"moment (Yang 2018), b = {TCL_MOMENT[0]:g}, c = {TCL_MOMENT[1]:g}", moment),
    }


@dataclass(frozen=True, eq=False)
class TCLReproduction:
    """What :func:`reproduce_tcl` computed (and wrote to :attr:`path`).

    Attributes
    ----------
    path : Path
        The folder written.
    grid : (35, 1) array
        The output points.
    truth : (35,) array
        The exact optimal safety probability at the points.
    methods : dict
        Method name -> its :class:`~kdrc.control.dp.DPResult`.
    titles : dict
        Method name -> its title in the figure.
    summary : list of dict
        The rows of ``summary.csv``: ``method``, ``radius``, ``mae``, ``mae_in_S``,
        ``max_abs_error``, ``fit_seconds`` (None where the embedding was shared) and
        ``solve_seconds``.
    groundtruth_seconds : float
    run_seconds : float
    """

    path: Path
    grid: np.ndarray
    truth: np.ndarray
    methods: dict[str, Any]
    titles: dict[str, str]
    summary: list[dict[str, Any]]
    groundtruth_seconds: float
    run_seconds: float


class _Steps:
    """Reports steps to a :data:`Progress` callback (or to none)."""

    def __init__(self, progress: Progress | None):
        self.progress = progress

    def __call__(self, description: str, done: int, total: int | None) -> None:
        if self.progress is not None:
            self.progress(description, done, total)

    @contextlib.contextmanager
    def step(self, description: str) -> Iterator[None]:
        """One step of unknown length, reported when it starts and when it is done."""
        self(description, 0, None)
        yield
        self(description, 1, 1)

    def solver(self, prefix: str) -> tuple[Callable[[str, int, int], None], dict[str, float]]:
        """A ``progress(phase, done, total)`` callback for :func:`kdrc.pipeline.solve_config`
        that reports its phases as steps, and a dict that receives their times:
        ``{phase}_start`` (``time.perf_counter()`` at its first call) and ``{phase}_seconds``."""
        times: dict[str, float] = {}

        def cb(phase: str, done: int, total: int) -> None:
            now = time.perf_counter()
            if f"{phase}_start" not in times:
                times[f"{phase}_start"] = now
            desc = f"{prefix}fitting the embedding" if phase == "fit" else f"{prefix}solving"
            self(desc, done, total)
            if done == total:
                times[f"{phase}_seconds"] = round(now - times[f"{phase}_start"], 3)

        return cb, times


def reproduce_tcl(
    out: str | os.PathLike,
    *,
    samples: int = 7000,
    seed: int = 0,
    cells: int = 4000,
    force: bool = False,
    progress: Progress | None = None,
    extra_metadata: dict | None = None,
) -> TCLReproduction:
    """Run the paper's TCL experiment and write it to ``out``.

    Three methods: the MMD ball (radii 0, 0.01, 0.05) with the paper's
    settings (``paper``) and with the library's defaults (``defaults``), and
    the moment set of Yang (2018) with b = 0.1, c = 1.5 around the known
    system's mean and noise covariance (``moment``, the paper's red curve; its
    only "radius" is 0, and it uses the default embedding only to break tied
    decisions).  Methods with the same data, kernel and embedding sections
    share one fitted embedding (``moment`` reuses ``defaults``'; its result
    metadata say so and its ``fit_seconds`` is empty).

    Writes ``tcl.csv`` (the transitions), one problem file and one result
    folder per method (``paper.toml`` / ``paper/``, ``defaults.toml`` /
    ``defaults/``, ``moment.toml`` / ``moment/``), ``groundtruth.csv``,
    ``values.csv`` (method, radius, temperature, value, ground truth),
    ``summary.csv`` (mean absolute error against the ground truth per method
    and radius), ``reproduce.png`` (one panel per MMD-ball method, the moment
    set drawn in red in each) and ``metadata.json``, atomically.

    Parameters
    ----------
    out : path
        Folder to write (created; an existing non-empty one only with ``force``,
        and then only kdrc's own files are replaced).
    samples : int
        Transitions m.
    seed : int
        Seed of the data and of the embeddings' selection.
    cells : int
        Cells of the ground-truth grid DP.
    force : bool
    progress : callable, optional
        ``progress(description, done, total)``, see :data:`Progress`.
    extra_metadata : dict, optional
        Further entries of ``metadata.json`` (e.g. the command line).

    Returns
    -------
    TCLReproduction
    """
    import tomli_w

    from kdrc.config import parse_config
    from kdrc.control.store import save_result
    from kdrc.io.folders import Staging, json_text
    from kdrc.io.plots import plot_reproduce, save_figure
    from kdrc.io.tables import (
        atomic_write_text,
        file_sha256,
        write_table_csv,
        write_transitions_csv,
    )
    from kdrc.pipeline import solve_config
    from kdrc.reference.groundtruth import grid_dp

    rep = _Steps(progress)
    t0 = time.perf_counter()
    system = TCL()
    staging = Staging(out, force)
    with staging as tmp:
        with rep.step(f"sampling {samples} transitions"):
            tr = tcl_transitions(system, samples, seed)
            write_transitions_csv(tr, tmp / "tcl.csv")
        results: dict[str, Any] = {}
        titles: dict[str, str] = {}
        timing: dict[str, dict] = {}
        fitted: dict[str, tuple[str, Any]] = {}  # data, kernel and embedding -> (method, cme)
        for name, (title, doc) in tcl_methods("tcl.csv").items():
            doc = {**doc, "embedding": {**doc.get("embedding", {}), "seed": seed}}
            atomic_write_text(tmp / f"{name}.toml", tomli_w.dumps(doc))
            cfg = parse_config(doc, base_dir=tmp, source=f"{name}.toml")
            key = tomli_w.dumps({k: doc[k] for k in ("data", "kernel", "embedding") if k in doc})
            shared = fitted.get(key)
            cb, times = rep.solver(f"{name}: ")
            res = solve_config(
                cfg, transitions=tr, progress=cb, cme=None if shared is None else shared[1]
            )
            fitted.setdefault(key, (name, res.cme))
            with rep.step(f"{name}: writing the result"):
                save_result(
                    res,
                    tmp / name,
                    config=cfg,
                    metadata={
                        "experiment": "reproduce tcl",
                        "method": name,
                        "fit_seconds": times.get("fit_seconds"),
                        "solve_seconds": times.get("solve_seconds"),
                        **({} if shared is None else {"embedding_fitted_by": shared[0]}),
                    },
                )
            results[name], titles[name], timing[name] = res, title, times
        problem = next(iter(results.values())).problem
        grid = next(iter(results.values())).points
        with rep.step(f"ground truth (grid DP, {cells} cells)"):
            tg0 = time.perf_counter()
            gt = grid_dp(system, problem, TCL_SAFE[0], TCL_SAFE[1], cells=cells)
            truth = gt.value(grid, 0)
            dense = np.linspace(TCL_GRID[0], TCL_GRID[1], 501)[:, None]
            truth_dense = gt.value(dense, 0)
            gt_seconds = round(time.perf_counter() - tg0, 3)
        x = grid[:, 0]
        inside = (x >= TCL_SAFE[0]) & (x <= TCL_SAFE[1])
        summary, errors = [], {}
        for name, res in results.items():
            errors[name] = []
            for i, r in enumerate(res.radii):
                err = np.abs(res.values[i, 0] - truth)
                errors[name].append(float(err.mean()))
                summary.append(
                    {
                        "method": name,
                        "radius": r,
                        "mae": float(err.mean()),
                        "mae_in_S": float(err[inside].mean()),
                        "max_abs_error": float(err.max()),
                        "fit_seconds": timing[name].get("fit_seconds"),
                        "solve_seconds": timing[name].get("solve_seconds"),
                    }
                )
        with rep.step("writing tables and the figure"):
            cols = list(summary[0])
            write_table_csv(tmp / "summary.csv", cols, [[s[c] for c in cols] for s in summary])
            write_table_csv(
                tmp / "groundtruth.csv", ["temp", "value"], np.column_stack([dense, truth_dense])
            )
            rows = [
                [name, r, x[g], res.values[i, 0, g], truth[g]]
                for name, res in results.items()
                for i, r in enumerate(res.radii)
                for g in range(x.size)
            ]
            write_table_csv(
                tmp / "values.csv", ["method", "radius", "temp", "value", "truth"], rows
            )
            fig = plot_reproduce(
                x,
                {
                    titles[n]: (res.radii, res.values[:, 0])
                    for n, res in results.items()
                    if n not in TCL_REFERENCE
                },
                (dense[:, 0], truth_dense),
                TCL_SAFE,
                errors={titles[n]: errors[n] for n in results},
                references={
                    titles[n]: (res.values[0, 0], TCL_REFERENCE[n])
                    for n, res in results.items()
                    if n in TCL_REFERENCE
                },
            )
            save_figure(fig, tmp / "reproduce.png")
            run_seconds = round(time.perf_counter() - t0, 3)
            meta = {
                "experiment": "reproduce tcl",
                **run_metadata(),
                "samples": samples,
                "seed": seed,
                "cells": cells,
                "data_sha256": file_sha256(tmp / "tcl.csv"),
                "groundtruth_seconds": gt_seconds,
                "timing": timing,
                "summary": summary,
                "run_seconds": run_seconds,
                **(extra_metadata or {}),
            }
            atomic_write_text(tmp / "metadata.json", json_text(meta))
    return TCLReproduction(
        path=staging.final,
        grid=grid,
        truth=truth,
        methods=results,
        titles=titles,
        summary=summary,
        groundtruth_seconds=gt_seconds,
        run_seconds=run_seconds,
    )
