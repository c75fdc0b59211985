"""The ``kdrc`` command-line tool.

Commands::

    kdrc simulate tcl --samples 7000 --seed 0 --out tcl.csv
    kdrc solve problem.toml --out result/
    kdrc validate result/ --system tcl --rollouts 1000 --seed 0
    kdrc reproduce tcl --out demo-output/

Long work shows rich progress bars on stderr; ``--quiet`` prints nothing but
errors.  Every error kdrc knows about (bad data, a bad problem file, a folder
it may not write to, ...) is one line on stderr and a non-zero exit status
(1), never a traceback.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import sys
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated, Any

import click
import numpy as np
import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table

from . import __version__
from .errors import InputError, KdrcError

app = typer.Typer(
    name="kdrc",
    help="Kernel distributionally robust control: safe and optimal policies from recorded "
    "transitions.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


class System(StrEnum):
    """Built-in systems."""

    tcl = "tcl"


class Experiment(StrEnum):
    """Experiments of the paper."""

    tcl = "tcl"


# --------------------------------------------------------------------- helpers


def _one_line(msg: str) -> str:
    return " ".join(str(msg).split())


@contextlib.contextmanager
def _errors() -> Iterator[None]:
    """Turn kdrc's errors (and OS errors) into one line on stderr and exit status 1."""
    try:
        yield
    except KdrcError as exc:
        typer.echo(f"kdrc: error: {_one_line(str(exc))}", err=True)
        raise typer.Exit(1) from None
    except OSError as exc:
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        typer.echo(f"kdrc: error: {where}{_one_line(exc.strerror or str(exc))}", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        typer.echo("kdrc: interrupted", err=True)
        raise typer.Exit(130) from None


def _command_line() -> str:
    ctx = click.get_current_context(silent=True)
    if ctx is not None and sys.argv and Path(sys.argv[0]).name in ("kdrc", "cli.py"):
        return shlex.join(["kdrc", *sys.argv[1:]])
    if ctx is not None:
        return f"{ctx.command_path} {ctx.params}"
    return shlex.join(sys.argv)


def _arguments() -> dict[str, Any]:
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return {}
    return {k: (str(v) if isinstance(v, Path | Enum) else v) for k, v in ctx.params.items()}


class _Reporter:
    """Rich progress bars on stderr (disabled by ``--quiet``)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.err = Console(stderr=True)
        self.progress = Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=self.err,
            disable=quiet,
        )

    def __enter__(self) -> _Reporter:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.__exit__(*exc)

    def info(self, msg: str) -> None:
        if not self.quiet:
            self.progress.console.print(msg, highlight=False, soft_wrap=True)

    @contextlib.contextmanager
    def step(self, description: str) -> Iterator[None]:
        task = self.progress.add_task(description, total=None)
        yield
        self.progress.update(task, total=1, completed=1)

    def solver(self, prefix: str) -> tuple[Callable[[str, int, int], None], dict[str, float]]:
        """A ``progress(phase, done, total)`` callback for :func:`kdrc.config.solve_config`,
        and a dict that receives the fit and solve times."""
        tasks: dict[str, Any] = {}
        times: dict[str, float] = {}

        def cb(phase: str, done: int, total: int) -> None:
            now = time.perf_counter()
            if phase not in tasks:
                desc = f"{prefix}fitting the embedding" if phase == "fit" else f"{prefix}solving"
                tasks[phase] = self.progress.add_task(desc, total=None if phase == "fit" else total)
                times[f"{phase}_start"] = now
            self.progress.update(tasks[phase], total=total, completed=done)
            if done == total:
                times[f"{phase}_seconds"] = round(now - times[f"{phase}_start"], 3)

        return cb, times


def _tcl(noise_sd: float | None, noise_uniform: float | None):
    from scipy import stats

    from .systems import TCL

    if noise_sd is not None and noise_uniform is not None:
        raise InputError("give --noise-sd or --noise-uniform, not both")
    if noise_sd is not None:
        if not noise_sd > 0:
            raise InputError(f"--noise-sd must be > 0, got {noise_sd}")
        return TCL(noise=stats.norm(0.0, noise_sd)), f"normal(0, {noise_sd:g})"
    if noise_uniform is not None:
        if not noise_uniform > 0:
            raise InputError(f"--noise-uniform must be > 0, got {noise_uniform}")
        w = noise_uniform
        return TCL(noise=stats.uniform(-w, 2 * w)), f"uniform(-{w:g}, {w:g})"
    return TCL(), "authors' (normal sd 6.25 truncated to ±0.3608)"


NoiseSd = Annotated[
    float | None,
    typer.Option(help="Noise law: normal with this standard deviation (default: the authors')."),
]
NoiseUniform = Annotated[
    float | None, typer.Option(help="Noise law: uniform on [-W, W] (default: the authors').")
]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")]
Force = Annotated[
    bool,
    typer.Option(
        help="Write into an existing non-empty folder (or over a file); only kdrc's own "
        "files are replaced, nothing else is deleted."
    ),
]


# -------------------------------------------------------------------- simulate


@app.command()
def simulate(
    system: Annotated[System, typer.Argument(help="Built-in system.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="CSV file to write.")],
    samples: Annotated[int, typer.Option("--samples", "-n", min=1, help="Transitions.")] = 7000,
    seed: Annotated[int, typer.Option(help="Seed of every draw.")] = 0,
    lower: Annotated[float, typer.Option(help="States are uniform on [lower, upper].")] = 19.0,
    upper: Annotated[float, typer.Option(help="Upper end of the state interval.")] = 22.0,
    noise_sd: NoiseSd = None,
    noise_uniform: NoiseUniform = None,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Draw transitions of a built-in system into a CSV file (columns temp, on, temp_next).

    States are uniform on [lower, upper], actions uniform on {0, 1}.
    """
    from .io import write_transitions_csv
    from .systems import sample_transitions

    with _errors():
        sys_, noise = _tcl(noise_sd, noise_uniform)
        if lower > upper:
            raise InputError(f"--lower {lower} > --upper {upper}")
        if out.exists() and not force:
            raise KdrcError(f"{out}: exists; use --force to replace it")
        tr = sample_transitions(
            sys_,
            samples,
            lower=[lower],
            upper=[upper],
            seed=seed,
            state_names=("temp",),
            action_names=("on",),
        )
        write_transitions_csv(tr, out, force=True)
        if not quiet:
            Console(stderr=True).print(
                f"wrote {samples} transitions of {system.value} (noise {noise}, seed {seed}) "
                f"to {out}",
                highlight=False,
                soft_wrap=True,
            )


# ----------------------------------------------------------------------- solve


def _summary_table(result, title: str) -> Table:
    t = Table(title=title)
    t.add_column("ε", justify="right")
    t.add_column("min v₀", justify="right")
    t.add_column("mean v₀", justify="right")
    t.add_column("max v₀", justify="right")
    for i, r in enumerate(result.radii):
        v = result.values[i, 0]
        t.add_row(f"{r:g}", f"{v.min():.4f}", f"{v.mean():.4f}", f"{v.max():.4f}")
    return t


@app.command()
def solve(
    problem: Annotated[Path, typer.Argument(help="TOML problem file.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Result folder to write.")],
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Solve the problem a TOML file describes and write the result folder.

    The folder holds values.csv, result.npz, problem.toml (resolved),
    metadata.json, value_function.png and policy.png; kdrc.load_result(DIR)
    reads it back.
    """
    from .config import load_config, solve_config
    from .io import file_sha256
    from .results import check_output_dir, save_result

    t0 = time.perf_counter()
    with _errors():
        cfg = load_config(problem)
        check_output_dir(out, force)
        tr = cfg.load_data()  # every input is checked before any progress is shown
        with _Reporter(quiet) as rep:
            rep.info(
                f"{cfg.data.path}: {tr.m} transitions, state {list(tr.state_names)}, "
                f"action {list(tr.action_names)}"
            )
            cb, times = rep.solver("")
            result = solve_config(cfg, transitions=tr, progress=cb)
            with rep.step("writing the result"):
                meta = {
                    "command": _command_line(),
                    "arguments": _arguments(),
                    "problem_file": str(problem.resolve()),
                    "problem_file_sha256": file_sha256(problem),
                    "fit_seconds": times.get("fit_seconds"),
                    "solve_seconds": times.get("solve_seconds"),
                    "run_seconds": round(time.perf_counter() - t0, 3),
                }
                path = save_result(result, out, force=force, config=cfg, metadata=meta)
        if not quiet:
            cme = result.cme
            Console().print(_summary_table(result, f"{problem.name}: values at stage 0"))
            Console(stderr=True).print(
                f"kernel {cme.kernel_}, λ = {cme.regularization_:.6g} ({cme.convention}); "
                f"wrote {path}",
                highlight=False,
                soft_wrap=True,
            )


# -------------------------------------------------------------------- validate


@app.command()
def validate(
    directory: Annotated[Path, typer.Argument(help="Result folder (from kdrc solve).")],
    system: Annotated[System, typer.Option(help="The true system.")] = System.tcl,
    rollouts: Annotated[int, typer.Option(min=1, help="Rollouts per grid point.")] = 1000,
    seed: Annotated[int, typer.Option(help="Seed of the rollouts.")] = 0,
    cells: Annotated[int, typer.Option(min=10, help="Cells of the exact grid DP.")] = 2000,
    noise_sd: NoiseSd = None,
    noise_uniform: NoiseUniform = None,
    quiet: Quiet = False,
) -> None:
    """Check a result's policy on the true system: Monte Carlo rollouts from the grid
    points and the exact values (grid DP of the policy and of the optimum).

    Writes validation.csv, validation.json (settings) and validation.png into the result
    folder.  The table gives, per radius and averaged over the grid points: |computed −
    Monte Carlo|, how often the Monte Carlo confidence interval covers the computed value,
    |exact value of the policy − Monte Carlo|, and the policy's gap to the optimum.
    """
    from .groundtruth import grid_dp, monte_carlo
    from .io import atomic_write_text, write_table_csv
    from .plots import plot_validation, save_figure
    from .problems import CostProblem
    from .results import _dumps, load_result, read_manifest

    t0 = time.perf_counter()
    with _errors():
        sys_, noise = _tcl(noise_sd, noise_uniform)
        read_manifest(directory)
        with _Reporter(quiet) as rep:
            with rep.step(f"loading {directory}"):
                result = load_result(directory)
            tr = result.cme.transitions_
            if tr.state_dim != sys_.state_dim or tr.action_dim != sys_.action_dim:
                raise InputError(
                    f"{directory}: the result has {tr.state_dim}-D states and {tr.action_dim}-D "
                    f"actions; system {system.value} has {sys_.state_dim} and {sys_.action_dim}"
                )
            P = result.points
            if P.size == 0:
                raise InputError(f"{directory}: the result has no grid points to validate")
            prob = result.problem
            if isinstance(prob, CostProblem):
                lo = float(min(P.min(), tr.states.min()))
                hi = float(max(P.max(), tr.states.max()))
                lo, hi = lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)
            else:
                lo, hi = prob.safe_set.lower[0], prob.safe_set.upper[0]
            batch = max(1000, int(2**28 // (8 * tr.m)))
            R = len(result.radii)
            mc, evals = [], []
            task = rep.progress.add_task("Monte Carlo and policy evaluation", total=2 * R + 1)
            for r in result.radii:
                pol = result.policy_fn(r)
                mc.append(
                    monte_carlo(sys_, prob, pol, P, rollouts=rollouts, seed=seed, batch=batch)
                )
                rep.progress.advance(task)
                ev = grid_dp(sys_, prob, lo, hi, cells=cells, policy=pol)
                evals.append(ev.value(P, 0))
                rep.progress.advance(task)
            opt = grid_dp(sys_, prob, lo, hi, cells=cells)
            opt_grid = opt.value(P, 0)
            dense = np.linspace(P[:, 0].min(), P[:, 0].max(), 501)[:, None]
            opt_dense = opt.value(dense, 0)
            rep.progress.advance(task)

            name = tr.state_names[0]
            header = [
                "radius",
                name,
                "computed",
                "mc_estimate",
                "mc_lower",
                "mc_upper",
                "policy_value",
                "optimal_value",
            ]
            rows = []
            for i, r in enumerate(result.radii):
                for g in range(P.shape[0]):
                    rows.append(
                        [
                            r,
                            P[g, 0],
                            result.values[i, 0, g],
                            mc[i].estimate[g],
                            mc[i].lower[g],
                            mc[i].upper[g],
                            evals[i][g],
                            opt_grid[g],
                        ]
                    )
            write_table_csv(directory / "validation.csv", header, rows)
            atomic_write_text(
                directory / "validation.json",
                _dumps(
                    {
                        "system": system.value,
                        "noise": noise,
                        "rollouts": rollouts,
                        "seed": seed,
                        "cells": cells,
                        "kdrc_version": __version__,
                        "created": datetime.now(UTC).isoformat(timespec="seconds"),
                        "run_seconds": round(time.perf_counter() - t0, 3),
                        "command": _command_line(),
                    }
                ),
            )
            fig = plot_validation(
                P[:, 0],
                result.radii,
                result.values[:, 0],
                mc,
                np.asarray(evals),
                (dense[:, 0], opt_dense),
                prob,
                xlabel=name,
            )
            save_figure(fig, directory / "validation.png")
        if not quiet:
            t = Table(title=f"validation on {system.value}, {rollouts} rollouts per point")
            sign = -1.0 if isinstance(prob, CostProblem) else 1.0  # the gap is >= 0
            for col in ("ε", "|v − MC|", "CI covers v", "|exact − MC|", "gap to optimum"):
                t.add_column(col, justify="right")
            for i, r in enumerate(result.radii):
                c = result.values[i, 0]
                t.add_row(
                    f"{r:g}",
                    f"{np.mean(np.abs(c - mc[i].estimate)):.4f}",
                    f"{np.mean(mc[i].covers(c)):.0%}",
                    f"{np.mean(np.abs(evals[i] - mc[i].estimate)):.4f}",
                    f"{sign * np.mean(opt_grid - evals[i]):.4f}",
                )
            Console().print(t)
            Console(stderr=True).print(
                f"noise {noise}; wrote validation.csv, validation.json and validation.png "
                f"in {directory}",
                highlight=False,
                soft_wrap=True,
            )


# ------------------------------------------------------------------- reproduce

#: The paper's TCL experiment.
TCL_GRID = (18.0, 23.0, 35)
TCL_SAFE = (19.0, 22.0)
TCL_RADII = (0.0, 0.01, 0.05)
TCL_HORIZON = 18


def _tcl_methods(data_file: str) -> dict[str, tuple[str, dict]]:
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
    return {
        "paper": ("paper's settings (sum kernel, λ = 200)", paper),
        "defaults": ("library defaults", dict(base)),
    }


def reproduce_tcl(
    out: str | os.PathLike,
    *,
    samples: int = 7000,
    seed: int = 0,
    cells: int = 4000,
    force: bool = False,
    reporter: _Reporter | None = None,
    extra_metadata: dict | None = None,
) -> dict:
    """Run the paper's TCL experiment and write it to ``out``.

    Writes ``tcl.csv`` (the transitions), one problem file and one result
    folder per method (``paper.toml`` / ``paper/``, ``defaults.toml`` /
    ``defaults/``), ``groundtruth.csv``, ``values.csv`` (method, radius,
    temperature, value, ground truth), ``summary.csv`` (mean absolute error
    against the ground truth per method and radius), ``reproduce.png`` and
    ``metadata.json``, atomically.

    Returns
    -------
    dict
        ``grid``, ``truth``, ``methods`` (name -> DPResult), ``summary`` rows.
    """
    import tomli_w

    from .config import parse_config, solve_config
    from .groundtruth import grid_dp
    from .io import atomic_write_text, file_sha256, write_table_csv, write_transitions_csv
    from .plots import plot_reproduce, save_figure
    from .results import Staging, _dumps, save_result
    from .systems import TCL, sample_transitions

    rep = reporter or _Reporter(quiet=True)
    t0 = time.perf_counter()
    system = TCL()
    staging = Staging(out, force)
    with staging as tmp:
        with rep.step(f"sampling {samples} transitions"):
            tr = sample_transitions(
                system,
                samples,
                lower=[TCL_SAFE[0]],
                upper=[TCL_SAFE[1]],
                seed=seed,
                state_names=("temp",),
                action_names=("on",),
            )
            write_transitions_csv(tr, tmp / "tcl.csv")
        results: dict[str, Any] = {}
        titles: dict[str, str] = {}
        timing: dict[str, dict] = {}
        for name, (title, doc) in _tcl_methods("tcl.csv").items():
            doc = {**doc, "embedding": {**doc.get("embedding", {}), "seed": seed}}
            atomic_write_text(tmp / f"{name}.toml", tomli_w.dumps(doc))
            cfg = parse_config(doc, base_dir=tmp, source=f"{name}.toml")
            cb, times = rep.solver(f"{name}: ")
            res = solve_config(cfg, transitions=tr, progress=cb)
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
                {titles[n]: (res.radii, res.values[:, 0]) for n, res in results.items()},
                (dense[:, 0], truth_dense),
                TCL_SAFE,
                errors={titles[n]: errors[n] for n in results},
            )
            save_figure(fig, tmp / "reproduce.png")
            meta = {
                "experiment": "reproduce tcl",
                "kdrc_version": __version__,
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
                "samples": samples,
                "seed": seed,
                "cells": cells,
                "data_sha256": file_sha256(tmp / "tcl.csv"),
                "groundtruth_seconds": gt_seconds,
                "timing": timing,
                "summary": summary,
                "run_seconds": round(time.perf_counter() - t0, 3),
                **(extra_metadata or {}),
            }
            atomic_write_text(tmp / "metadata.json", _dumps(meta))
    return {"grid": grid, "truth": truth, "methods": results, "summary": summary}


@app.command()
def reproduce(
    experiment: Annotated[Experiment, typer.Argument(help="Which experiment.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write.")] = Path(
        "demo-output"
    ),
    samples: Annotated[int, typer.Option("--samples", "-n", min=2, help="Transitions m.")] = 7000,
    seed: Annotated[int, typer.Option(help="Seed of the data and the selection.")] = 0,
    cells: Annotated[int, typer.Option(min=10, help="Cells of the ground-truth grid DP.")] = 4000,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Reproduce the paper's experiment: its settings beside the library's defaults and
    the ground truth; a figure (reproduce.png) and a summary table of the errors."""
    t0 = time.perf_counter()
    with _errors():
        with _Reporter(quiet) as rep:
            run = reproduce_tcl(
                out,
                samples=samples,
                seed=seed,
                cells=cells,
                force=force,
                reporter=rep,
                extra_metadata={"command": _command_line(), "arguments": _arguments()},
            )
        if not quiet:
            t = Table(
                title=f"TCL, m = {samples}, seed {seed}: |v₀ − ground truth| on 35 points",
            )
            for col in ("method", "ε", "MAE", "MAE in S", "max |err|", "fit s", "solve s"):
                t.add_column(col, justify="right" if col != "method" else "left")
            for s in run["summary"]:
                t.add_row(
                    s["method"],
                    f"{s['radius']:g}",
                    f"{s['mae']:.4f}",
                    f"{s['mae_in_S']:.4f}",
                    f"{s['max_abs_error']:.4f}",
                    f"{s['fit_seconds']:.1f}" if s["fit_seconds"] is not None else "",
                    f"{s['solve_seconds']:.1f}" if s["solve_seconds"] is not None else "",
                )
            Console().print(t)
            Console(stderr=True).print(
                f"wrote {out} in {time.perf_counter() - t0:.1f} s (figure: "
                f"{Path(out) / 'reproduce.png'})",
                highlight=False,
                soft_wrap=True,
            )


@app.callback(invoke_without_command=True)
def _root(
    version: Annotated[bool, typer.Option("--version", help="Print the version.")] = False,
) -> None:
    if version:
        typer.echo(f"kdrc {__version__}")
        raise typer.Exit(0)


def main() -> None:
    """Entry point of the ``kdrc`` command."""
    import matplotlib

    matplotlib.use("Agg")
    app()


if __name__ == "__main__":
    main()
