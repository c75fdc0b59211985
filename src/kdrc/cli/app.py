"""The ``kdrc`` command-line tool.

Commands::

    kdrc simulate tcl --samples 7000 --seed 0 --out tcl.csv
    kdrc solve problem.toml --out result/
    kdrc simulate double-integrator --samples 2000 --out di.csv --noise-sd 0.02,0.1
    kdrc validate result/ --system tcl --rollouts 1000 --seed 0
    kdrc sweep problem.toml --out sweep/ --radii 0,0.01 --regularization auto,0.1
    kdrc reproduce tcl --out demo-output/

Long work shows rich progress bars on stderr; ``--quiet`` prints nothing but
errors.  Every error kdrc knows about (bad data, a bad problem file, a folder
it may not write to, ...) is one line on stderr and a non-zero exit status
(1), never a traceback.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import re
import shlex
import sys
import time
from collections.abc import Callable, Iterator
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated, Any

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

from kdrc._version import __version__
from kdrc.core.errors import InputError, KdrcError
from kdrc.core.provenance import run_metadata
from kdrc.reference.systems import SYSTEMS

app = typer.Typer(
    name="kdrc",
    help="Kernel distributionally robust control: safe and optimal policies from recorded "
    "transitions.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


#: Built-in systems (the choices of ``simulate``, ``validate --system`` and ``sweep
#: --system``), one per entry of :data:`kdrc.reference.systems.SYSTEMS`.
System = StrEnum("System", {name: name for name in SYSTEMS})  # type: ignore[misc]
System.__doc__ = "Built-in systems (kdrc.reference.systems.SYSTEMS)."


class Experiment(StrEnum):
    """Experiments of the paper."""

    tcl = "tcl"


# --------------------------------------------------------------------- helpers


def _radii_words(n: int) -> str:
    return f"{n} radius" if n == 1 else f"{n} radii"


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


def _invocation(ctx: typer.Context) -> dict[str, Any]:
    """The command line and the parsed arguments of the running command."""
    if sys.argv and Path(sys.argv[0]).name in ("kdrc", "__main__.py"):
        command = shlex.join(["kdrc", *sys.argv[1:]])
    else:  # called in-process (typer's test runner, a notebook)
        command = f"{ctx.command_path} {ctx.params}"
    arguments = {k: (str(v) if isinstance(v, Path | Enum) else v) for k, v in ctx.params.items()}
    return {"command": command, "arguments": arguments}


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
        """A ``progress(phase, done, total)`` callback for :func:`kdrc.config.schema.solve_config`,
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


def _floats(values: list[str] | None, option: str) -> tuple[float, ...] | None:
    """Numbers of a repeatable option whose values may also be comma lists."""
    if not values:
        return None
    out: list[float] = []
    for v in values:
        for part in str(v).split(","):
            part = part.strip()
            try:
                x = float(part)
            except ValueError:
                what = "an empty value" if not part else f"not a number: {part!r}"
                raise InputError(f"{option}: {what} (in {v!r})") from None
            if not math.isfinite(x):
                raise InputError(f"{option}: expected finite numbers, got {part!r}")
            out.append(x)
    return tuple(out)


def _spec(system: str) -> Any:
    from kdrc.reference.systems import SYSTEMS

    return SYSTEMS[str(system)]


def _dims(spec: Any) -> str:
    n = len(spec.state_names)
    return f"{n} state dimension{'s' if n != 1 else ''} ({', '.join(spec.state_names)})"


def _per_dimension(
    values: list[str] | None, option: str, spec, *, allow_one: bool = False
) -> tuple[float, ...] | None:
    """One value per state dimension of ``spec`` (or one for all when ``allow_one``)."""
    vals = _floats(values, option)
    if vals is None:
        return None
    n = len(spec.state_names)
    if len(vals) != n and not (allow_one and len(vals) == 1):
        expect = f"one value or {n}" if allow_one and n > 1 else f"{n} value(s)"
        raise InputError(
            f"{option}: system {spec.name} has {_dims(spec)}; expected {expect} "
            f"(repeat the option or give a comma list), got {len(vals)}"
        )
    return vals


def _state_box(
    spec, lower: list[str] | None, upper: list[str] | None
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The box states are drawn from: ``--lower/--upper`` or the system's default."""
    lo = _per_dimension(lower, "--lower", spec) or tuple(spec.lower)
    hi = _per_dimension(upper, "--upper", spec) or tuple(spec.upper)
    for i, name in enumerate(spec.state_names):
        if lo[i] > hi[i]:
            raise InputError(f"--lower {lo[i]:g} > --upper {hi[i]:g} for {name} (dimension {i})")
    return lo, hi


def _make_system(
    system: str, noise_sd: list[str] | None, noise_uniform: float | None
) -> tuple[Any, Any, str]:
    """A built-in system with the noise options applied; and its noise in words."""
    spec = _spec(system)
    params: dict[str, Any] = {}
    if noise_uniform is not None:
        if "noise_uniform" not in spec.parameters:
            raise InputError(
                f"--noise-uniform: system {spec.name} has Gaussian noise (only tcl takes a "
                "uniform noise law); use --noise-sd"
            )
        if noise_sd:
            raise InputError("give --noise-sd or --noise-uniform, not both")
        if not noise_uniform > 0:
            raise InputError(f"--noise-uniform must be > 0, got {noise_uniform}")
        params["noise_uniform"] = float(noise_uniform)
    sd = _per_dimension(noise_sd, "--noise-sd", spec, allow_one=True)
    if sd is not None:
        bad = [x for x in sd if not x > 0]
        if bad:
            raise InputError(f"--noise-sd must be > 0, got {bad[0]:g}")
        params["noise_sd"] = sd[0] if len(sd) == 1 else sd
    try:
        sys_ = spec(**params)
    except KdrcError as exc:
        raise InputError(f"system {spec.name}: {exc}") from None
    if spec.name == "tcl":
        if sd is not None:
            noise = f"normal(0, {sd[0]:g})"
        elif noise_uniform is not None:
            noise = f"uniform(-{noise_uniform:g}, {noise_uniform:g})"
        else:
            noise = "authors' (normal sd 6.25 truncated to ±0.3608)"
    else:
        sds = getattr(sys_, "noise_sd", None)
        noise = "the system's default"
        if sds is not None:
            noise = "normal(0, diag(sd²)), sd = (" + ", ".join(f"{x:g}" for x in sds) + ")"
            noise += "" if sd is not None else " (default)"
    return sys_, spec, noise


def _system_of_result(system: str | None, tr) -> str:
    """``--system``, or the built-in system whose column names the result's data has."""
    from kdrc.reference.systems import SYSTEMS

    if system is not None:
        return str(system)
    for name, spec in SYSTEMS.items():
        if tuple(spec.state_names) == tuple(tr.state_names) and tuple(spec.action_names) == tuple(
            tr.action_names
        ):
            return name
    raise InputError(
        f"the result's columns (state {list(tr.state_names)}, action {list(tr.action_names)}) "
        f"match no built-in system; give --system ({', '.join(SYSTEMS)})"
    )


NoiseSd = Annotated[
    list[str] | None,
    typer.Option(
        metavar="SD[,SD...]",
        help="Noise law: normal with this standard deviation, one value or one per state "
        "dimension (repeat the option or give a comma list); default: the system's.",
    ),
]
NoiseUniform = Annotated[
    float | None,
    typer.Option(help="tcl only: noise uniform on [-W, W] (default: the authors')."),
]
Lower = Annotated[
    list[str] | None,
    typer.Option(
        metavar="X[,X...]",
        help="Lower corner of the box states are drawn from, one value per state dimension "
        "(repeat the option or give a comma list); default: the system's box.",
    ),
]
Upper = Annotated[
    list[str] | None,
    typer.Option(metavar="X[,X...]", help="Upper corner of that box (as --lower)."),
]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")]
Force = Annotated[
    bool,
    typer.Option(
        help="Write into an existing non-empty folder (or over a file); only kdrc's own "
        "files are replaced, nothing else is deleted."
    ),
]


def _systems_help() -> str:
    from kdrc.reference.systems import SYSTEMS

    return "; ".join(
        f"{s.name}: {s.description}, columns {', '.join((*s.state_names, *s.action_names))}"
        for s in SYSTEMS.values()
    )


# -------------------------------------------------------------------- simulate


@app.command()
def simulate(
    system: Annotated[System, typer.Argument(help="Built-in system: " + _systems_help())],
    out: Annotated[Path, typer.Option("--out", "-o", help="CSV file to write.")],
    samples: Annotated[int, typer.Option("--samples", "-n", min=1, help="Transitions.")] = 7000,
    seed: Annotated[int, typer.Option(help="Seed of every draw.")] = 0,
    lower: Lower = None,
    upper: Upper = None,
    noise_sd: NoiseSd = None,
    noise_uniform: NoiseUniform = None,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """Draw transitions of a built-in system into a CSV file.

    States are uniform in the box from --lower to --upper (default: the system's), actions
    uniform over the system's finite action set; the columns are the system's state
    names, action names and the state names with "_next" (e.g. temp, on, temp_next
    for tcl; pos, vel, acc, pos_next, vel_next for double-integrator).
    """
    from kdrc.io.tables import write_transitions_csv
    from kdrc.reference.systems import sample_transitions

    with _errors():
        sys_, spec, noise = _make_system(system, noise_sd, noise_uniform)
        lo, hi = _state_box(spec, lower, upper)
        if out.exists() and not force:
            raise KdrcError(f"{out}: exists; use --force to replace it")
        tr = sample_transitions(
            sys_,
            samples,
            lower=lo,
            upper=hi,
            seed=seed,
            state_names=spec.state_names,
            action_names=spec.action_names,
        )
        write_transitions_csv(tr, out, force=True)
        if not quiet:
            names = [
                *spec.state_names,
                *spec.action_names,
                *(f"{s}_next" for s in spec.state_names),
            ]
            Console(stderr=True).print(
                f"wrote {samples} transitions of {spec.name} (noise {noise}, seed {seed}, states "
                f"in {list(lo)}..{list(hi)}) to {out}; columns {', '.join(names)}",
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
    ctx: typer.Context,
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
    from kdrc.config.schema import load_config
    from kdrc.control.store import check_output_dir, save_result
    from kdrc.io.tables import file_sha256
    from kdrc.pipeline import solve_config

    t0 = time.perf_counter()
    with _errors():
        cfg = load_config(problem)
        check_output_dir(out, force)
        tr = cfg.load_data()  # every input is checked before any progress is shown
        cfg.grid()  # the output points (a points file is read and checked here)
        with _Reporter(quiet) as rep:
            rep.info(
                f"{cfg.data.path}: {tr.m} transitions, state {list(tr.state_names)}, "
                f"action {list(tr.action_names)}"
            )
            cb, times = rep.solver("")
            result = solve_config(cfg, transitions=tr, progress=cb)
            with rep.step("writing the result"):
                meta = {
                    **_invocation(ctx),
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

#: Query-Gram bytes of one block of states whose policy is evaluated at once.
POLICY_BLOCK_BYTES = 32 * 2**20
#: Target seconds of the Monte Carlo policy evaluations when --rollouts is not given.
MC_BUDGET_SECONDS = 30.0
#: Measured cost of one policy evaluation per state and data point (2-core machine, one
#: BLAS thread, MMD ball): about 32 ns × m per state.
POLICY_SECONDS_PER_STATE_WIDTH = 3.2e-8


def auto_rollouts(points: int, horizon: int, width: int, radii: int) -> int:
    """Default number of rollouts per point: what fits :data:`MC_BUDGET_SECONDS` of policy
    evaluations if every trajectory stayed alive, between 50 and 1000.

    A policy evaluation costs about ``POLICY_SECONDS_PER_STATE_WIDTH × width`` per state
    (``width`` = m on the exact path, the number of features on the low-rank path), and
    every rollout of every point evaluates it once per stage and radius.
    """
    per_rollout = points * horizon * width * radii * POLICY_SECONDS_PER_STATE_WIDTH
    return int(np.clip(MC_BUDGET_SECONDS / max(per_rollout, 1e-12), 50, 1000))


def _block_rows(result) -> int:
    return max(64, POLICY_BLOCK_BYTES // max(1, result.cme.query_bytes(1)))


def _blocked_policy(result, radius_index: int, rows: int) -> Callable[[int, np.ndarray], Any]:
    """The policy of one radius as ``(stage, states) -> actions``, evaluated ``rows`` states
    at a time (bounded memory whatever the number of live states)."""
    from kdrc.distributed import evaluate

    def policy(stage: int, states: np.ndarray) -> np.ndarray:
        ev = evaluate(result, states, stage=stage, block_size=rows, scheduler="serial")
        return ev.policy(radius_index)

    return policy


class _PolicyTable:
    """The policies of every radius at repeated (stage, states) calls, computed once.

    The exact ground truth evaluates a policy at the same cell centres for every stage
    and radius; one blockwise evaluation gives all radii at once, so each (stage, set of
    states) costs one pass instead of one per radius.
    """

    def __init__(self, result, rows: int):
        self.result = result
        self.rows = rows
        self._cache: dict[tuple, np.ndarray] = {}

    def indices(self, stage: int, states: np.ndarray) -> np.ndarray:
        from kdrc.distributed import evaluate

        X = np.ascontiguousarray(states, dtype=float)
        key = (int(stage), X.shape, hashlib.sha1(X.tobytes()).hexdigest())
        if key not in self._cache:
            ev = evaluate(self.result, X, stage=stage, block_size=self.rows, scheduler="serial")
            self._cache[key] = ev.policy_index
        return self._cache[key]

    def policy(self, radius_index: int) -> Callable[[int, np.ndarray], np.ndarray]:
        acts = self.result.problem.action_array
        return lambda stage, states: acts[self.indices(stage, states)[:, radius_index]]


def _exact_box(problem, points: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box of the exact grid DP: the safe set, or (cost) the points' and data's range
    widened by half its width on each side."""
    from kdrc.core.problems import Box, CostProblem

    if isinstance(problem, CostProblem):
        lo = np.minimum(points.min(axis=0), states.min(axis=0))
        hi = np.maximum(points.max(axis=0), states.max(axis=0))
        w = np.where(hi > lo, hi - lo, 1.0)
        return lo - 0.5 * w, hi + 0.5 * w
    s = problem.safe_set
    if not isinstance(s, Box):
        raise InputError("the exact ground truth needs a box safe set")
    return np.asarray(s.lower, dtype=float), np.asarray(s.upper, dtype=float)


#: Default cells of the exact grid DP per state dimension.
DEFAULT_CELLS = {1: 2000, 2: 150}


def _exact_solver(
    system: Any, problem: Any, points: np.ndarray, states: np.ndarray, cells: int | None
) -> tuple[Callable[..., Any] | None, str, int | None]:
    """``(solve(policy=None), description, cells)`` of the exact ground truth, or
    ``(None, reason, None)`` where there is none (3-D and more)."""
    from kdrc.reference.groundtruth import grid_dp, grid_dp_nd

    d = int(system.state_dim)
    if d not in DEFAULT_CELLS:
        return None, f"none for {d}-D states (Monte Carlo only)", None
    c = int(cells) if cells is not None else DEFAULT_CELLS[d]
    lo, hi = _exact_box(problem, points, states)
    if d == 1:
        return (
            lambda policy=None: grid_dp(system, problem, lo[0], hi[0], cells=c, policy=policy),
            f"grid_dp, {c} cells",
            c,
        )
    return (
        lambda policy=None: grid_dp_nd(system, problem, lo, hi, c, policy=policy),
        f"grid_dp_nd, {c}×{c} cells",
        c,
    )


@app.command()
def validate(
    ctx: typer.Context,
    directory: Annotated[Path, typer.Argument(help="Result folder (from kdrc solve).")],
    system: Annotated[
        System | None,
        typer.Option(help="The true system (default: the one whose column names the data has)."),
    ] = None,
    rollouts: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Rollouts per point (default: what fits about 30 s of policy evaluations, "
            "50 to 1000).",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the rollouts.")] = 0,
    cells: Annotated[
        int | None,
        typer.Option(
            min=2,
            help="Cells (per dimension) of the exact grid DP (default 2000 in 1-D, 150 in 2-D).",
        ),
    ] = None,
    noise_sd: NoiseSd = None,
    noise_uniform: NoiseUniform = None,
    quiet: Quiet = False,
) -> None:
    """Check a result's policy on the true system: Monte Carlo rollouts from the output
    points and, for 1-D and 2-D states, the exact values (grid DP of the policy and of the
    optimum; 2-D with the system's independent noise coordinates).

    Writes validation.csv, validation.json (settings, timings) and validation.png into the
    result folder.  The table gives, per radius and averaged over the points: |computed −
    Monte Carlo|, how often the Monte Carlo confidence interval covers the computed value,
    |exact value of the policy − Monte Carlo|, and the policy's gap to the optimum.
    """
    from kdrc.control.result import load_result
    from kdrc.control.store import _dumps, read_manifest
    from kdrc.core.problems import CostProblem
    from kdrc.io.plots import plot_validation, plot_validation_scatter, save_figure
    from kdrc.io.tables import atomic_write_text, write_table_csv
    from kdrc.reference.groundtruth import monte_carlo

    t0 = time.perf_counter()
    with _errors():
        if noise_uniform is not None and system is not None:
            _make_system(system, noise_sd, noise_uniform)  # an impossible option: say so first
        read_manifest(directory)
        result = load_result(directory)  # no progress yet: an error below is one line
        tr = result.cme.transitions_
        name = _system_of_result(system, tr)
        sys_, _, noise = _make_system(name, noise_sd, noise_uniform)
        if tr.state_dim != sys_.state_dim or tr.action_dim != sys_.action_dim:
            raise InputError(
                f"{directory}: the result has {tr.state_dim}-D states and {tr.action_dim}-D "
                f"actions; system {name} has {sys_.state_dim} and {sys_.action_dim}"
            )
        P = result.points
        if P.size == 0:
            raise InputError(f"{directory}: the result has no output points to validate")
        prob = result.problem
        R, G, N = len(result.radii), P.shape[0], result.horizon
        width = result.cme.query_bytes(1) // 8
        auto = rollouts is None
        n_roll = auto_rollouts(G, N, width, R) if auto else int(rollouts)
        rows = _block_rows(result)
        solver, exact_desc, n_cells = _exact_solver(sys_, prob, P, tr.states, cells)
        with _Reporter(quiet) as rep:
            rep.info(
                f"{name}: {G} points, {_radii_words(R)}, {n_roll} rollouts per point"
                f"{' (automatic)' if auto else ''}; exact ground truth: {exact_desc}"
            )
            table = _PolicyTable(result, rows)
            steps = R * (2 if solver else 1) + (1 if solver else 0)
            task = rep.progress.add_task("Monte Carlo and policy evaluation", total=steps)
            mc, evals = [], []
            mc_s = exact_s = 0.0
            for i in range(R):
                t = time.perf_counter()
                pol = _blocked_policy(result, i, rows)
                mc.append(monte_carlo(sys_, prob, pol, P, rollouts=n_roll, seed=seed))
                mc_s += time.perf_counter() - t
                rep.progress.advance(task)
                if solver is not None:
                    t = time.perf_counter()
                    evals.append(solver(table.policy(i)).value(P, 0))
                    exact_s += time.perf_counter() - t
                    rep.progress.advance(task)
            opt_grid = dense = opt_dense = None
            if solver is not None:
                t = time.perf_counter()
                opt = solver()
                opt_grid = opt.value(P, 0)
                if P.shape[1] == 1:
                    dense = np.linspace(P[:, 0].min(), P[:, 0].max(), 501)[:, None]
                    opt_dense = opt.value(dense, 0)
                exact_s += time.perf_counter() - t
                rep.progress.advance(task)

            names = list(tr.state_names)
            header = [
                "radius",
                *names,
                "computed",
                "mc_estimate",
                "mc_lower",
                "mc_upper",
                "policy_value",
                "optimal_value",
            ]
            out_rows = []
            for i, r in enumerate(result.radii):
                for g in range(G):
                    out_rows.append(
                        [
                            r,
                            *P[g].tolist(),
                            result.values[i, 0, g],
                            mc[i].estimate[g],
                            mc[i].lower[g],
                            mc[i].upper[g],
                            evals[i][g] if evals else None,
                            opt_grid[g] if opt_grid is not None else None,
                        ]
                    )
            write_table_csv(directory / "validation.csv", header, out_rows)
            atomic_write_text(
                directory / "validation.json",
                _dumps(
                    {
                        "system": name,
                        "noise": noise,
                        "rollouts": n_roll,
                        "rollouts_automatic": auto,
                        "seed": seed,
                        "exact": exact_desc,
                        "cells": n_cells,
                        "points": G,
                        "policy_block_rows": rows,
                        "monte_carlo_seconds": round(mc_s, 3),
                        "exact_seconds": round(exact_s, 3),
                        "run_seconds": round(time.perf_counter() - t0, 3),
                        **run_metadata(**_invocation(ctx)),
                    }
                ),
            )
            if P.shape[1] == 1:
                fig = plot_validation(
                    P[:, 0],
                    result.radii,
                    result.values[:, 0],
                    mc,
                    np.asarray(evals) if evals else None,
                    (dense[:, 0], opt_dense) if dense is not None else None,
                    prob,
                    xlabel=names[0],
                )
            else:
                fig = plot_validation_scatter(
                    result.radii,
                    result.values[:, 0],
                    mc,
                    np.asarray(evals) if evals else None,
                    prob,
                )
            save_figure(fig, directory / "validation.png")
        if not quiet:
            t = Table(title=f"validation on {name}, {n_roll} rollouts per point")
            sign = -1.0 if isinstance(prob, CostProblem) else 1.0  # the gap is >= 0
            for col in ("ε", "|v − MC|", "CI covers v", "|exact − MC|", "gap to optimum"):
                t.add_column(col, justify="right")
            for i, r in enumerate(result.radii):
                c = result.values[i, 0]
                t.add_row(
                    f"{r:g}",
                    f"{np.mean(np.abs(c - mc[i].estimate)):.4f}",
                    f"{np.mean(mc[i].covers(c)):.0%}",
                    f"{np.mean(np.abs(evals[i] - mc[i].estimate)):.4f}" if evals else "",
                    f"{sign * np.mean(opt_grid - evals[i]):.4f}" if evals else "",
                )
            Console().print(t)
            Console(stderr=True).print(
                f"noise {noise}; Monte Carlo {mc_s:.1f} s, exact {exact_s:.1f} s; wrote "
                f"validation.csv, validation.json and validation.png in {directory}",
                highlight=False,
                soft_wrap=True,
            )


# ----------------------------------------------------------------------- sweep

#: Files ``kdrc sweep`` writes into its folder.
SWEEP_FILES = ("sweep.csv", "sweep.npz", "metadata.json")
_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|ucx)://(\[[0-9a-fA-F:]+\]|[^\s:/\[\]]+):(\d{1,5})$")


def _scheduler(value: str | None) -> str | None:
    """``--scheduler``: None (an in-process LocalCluster), "serial", or a checked address."""
    if value is None:
        return None
    v = value.strip()
    if v == "serial":
        return v
    m = _ADDRESS.match(v)
    if m is None or not 0 < int(m.group(3)) < 65536:
        raise InputError(
            f"--scheduler: expected 'serial' or the address of a dask scheduler such as "
            f"tcp://HOST:PORT, got {value!r}"
        )
    return v


def _regularizations(values: list[str] | None, default: float | str) -> list[float | str]:
    if not values:
        return [default]
    out: list[float | str] = []
    for v in values:
        for part in str(v).split(","):
            part = part.strip()
            if part == "auto":
                out.append("auto")
                continue
            try:
                x = float(part)
            except ValueError:
                raise InputError(
                    f"--regularization: expected numbers > 0 or 'auto', got {part!r}"
                ) from None
            if not (math.isfinite(x) and x > 0):
                raise InputError(f"--regularization: expected numbers > 0 or 'auto', got {part!r}")
            out.append(x)
    return out


def _gammas(values: list[str] | None, n: int) -> list[float | tuple[float, ...] | None]:
    """``--gamma``: numbers (comma lists), or one per state dimension joined by ':'."""
    if not values:
        return [None]
    out: list[float | tuple[float, ...] | None] = []
    for v in values:
        for part in str(v).split(","):
            comps = part.split(":")
            try:
                g = tuple(float(c) for c in comps)
            except ValueError:
                raise InputError(
                    f"--gamma: expected numbers > 0 (or one per dimension joined by ':', e.g. "
                    f"50:10), got {part.strip()!r}"
                ) from None
            if any(not (math.isfinite(x) and x > 0) for x in g):
                raise InputError(f"--gamma: expected numbers > 0, got {part.strip()!r}")
            if len(g) not in (1, n):
                raise InputError(
                    f"--gamma: {part.strip()!r} has {len(g)} values; give one or {n} (one per "
                    "state dimension)"
                )
            out.append(g[0] if len(g) == 1 else g)
    return out


def _seeds(values: list[str] | None) -> list[int] | None:
    if not values:
        return None
    out: list[int] = []
    for v in values:
        for part in str(v).split(","):
            part = part.strip()
            try:
                out.append(int(part))
            except ValueError:
                raise InputError(f"--seeds: expected integers, got {part!r}") from None
    if len(set(out)) != len(out):
        raise InputError(f"--seeds: seeds repeat: {out}")
    return out


def _sweep_ambiguity(cfg, radii: list[str] | None) -> tuple[Any, tuple[float, ...] | None]:
    """The sweep's ambiguity set and ``--radii``: the problem file's own set (None for
    nominal, so that ``--radii`` > 0 sweeps the MMD ball, as before), and the radii that
    replace the set's, or None to keep them."""
    import dataclasses

    given = _floats(radii, "--radii")
    if given is not None:
        bad = [r for r in given if r < 0]
        if bad:
            raise InputError(f"--radii: a radius must be >= 0, got {bad[0]:g}")
    if cfg.ambiguity.type == "nominal":
        return None, given
    amb = cfg.build_ambiguity()
    has_radii = "radii" in {f.name for f in dataclasses.fields(amb) if f.init}
    if given is not None and not has_radii and given != tuple(amb.radii):
        # a real limit: this set's radius is fixed at 0, there is nothing to sweep
        raise InputError(
            f"{cfg.source or 'config'}: ambiguity.type = {cfg.ambiguity.type!r} has no radii; "
            "--radii needs a set with radii (mmd-ball, mmd-support)"
        )
    return amb, given


def _radii_label(amb: Any, given: tuple[float, ...] | None) -> tuple[Any, str]:
    """The radii of every sweep task (for metadata) and how many, in words."""
    if given is not None:
        return list(given), _radii_words(len(given))
    r = (0.0,) if amb is None else amb.radii
    if r == "auto":
        return "auto", "the calibrated radius"
    return list(r), _radii_words(len(r))


def _fmt_gamma(g: Any) -> Any:
    if isinstance(g, list | tuple):
        return ":".join(f"{x:.10g}" for x in g)
    return g


def _connect_quietly(
    scheduler: str | None, workers: int, timeout: float
) -> contextlib.AbstractContextManager[Any]:
    """:func:`kdrc.distributed.connect` with dask's own log lines held back (the one-line
    error is ours)."""
    import logging

    from kdrc.distributed import connect

    @contextlib.contextmanager
    def quiet_connect() -> Iterator[Any]:
        loggers = [logging.getLogger(n) for n in ("distributed", "tornado", "asyncio")]
        levels = [lg.level for lg in loggers]
        for lg in loggers:
            lg.setLevel(logging.CRITICAL)
        try:
            with contextlib.ExitStack() as inner:
                try:
                    client = inner.enter_context(
                        connect(scheduler, n_workers=workers, timeout=timeout)
                    )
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

    return quiet_connect()


@app.command()
def sweep(
    ctx: typer.Context,
    problem: Annotated[Path, typer.Argument(help="TOML problem file.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write.")],
    radii: Annotated[
        list[str] | None,
        typer.Option(
            metavar="EPS[,EPS...]",
            help="Radii ε (repeat or comma list; default: the problem file's).",
        ),
    ] = None,
    regularization: Annotated[
        list[str] | None,
        typer.Option(
            metavar="LAMBDA[,...]",
            help="λ values or 'auto' (repeat or comma list; default: the problem file's), "
            "in the file's convention.",
        ),
    ] = None,
    gamma: Annotated[
        list[str] | None,
        typer.Option(
            metavar="GAMMA[,...]",
            help="γ of a Gaussian state kernel (repeat or comma list; one per dimension "
            "joined by ':', e.g. 50:10); default: the file's kernel (with its bandwidth "
            "setting).",
        ),
    ] = None,
    seeds: Annotated[
        list[str] | None,
        typer.Option(
            metavar="SEED[,...]",
            help="Draw a fresh data set of --system per seed (repeat or comma list) instead "
            "of reading the file's data.",
        ),
    ] = None,
    system: Annotated[
        System | None,
        typer.Option(
            help="The true system: the ground truth for mae / max_error (1-D and 2-D), and "
            "the simulator for --seeds."
        ),
    ] = None,
    samples: Annotated[
        int, typer.Option("--samples", "-n", min=2, help="Transitions per data set (--seeds).")
    ] = 1000,
    lower: Lower = None,
    upper: Upper = None,
    noise_sd: NoiseSd = None,
    noise_uniform: NoiseUniform = None,
    cells: Annotated[
        int | None,
        typer.Option(min=2, help="Cells per dimension of the ground-truth grid DP."),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            metavar="ADDRESS",
            help="'serial' (no dask), or the address of a running dask scheduler "
            "(tcp://HOST:PORT); default: a LocalCluster in this process.",
        ),
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Workers of the LocalCluster.")] = 2,
    timeout: Annotated[
        float, typer.Option(min=0.1, help="Seconds to wait for a remote scheduler.")
    ] = 10.0,
    force: Force = False,
    quiet: Quiet = False,
) -> None:
    """A parameter sweep of a problem file: data sets (--seeds) × λ × γ, every radius.

    Each configuration is one task (kdrc.distributed.sweep) that fits the file's embedding
    (every [embedding] and [kernel] setting, with the configuration's λ and γ) once and
    solves the file's ambiguity set (with --radii, for sets that have radii) for all
    radii: each configuration gives what kdrc solve gives for it.  Writes into OUT:
    sweep.csv (one row per configuration and radius: the mean stage-0 value over the
    output points and over those in the safe set, and with --system mae / max_error
    against the exact ground truth), sweep.npz (the values and policy at every point, the
    points, the ground truth) and metadata.json, atomically.
    """
    from kdrc.config.schema import load_config
    from kdrc.control.store import Staging, _dumps, check_output_dir
    from kdrc.core.problems import CostProblem
    from kdrc.distributed import sweep as run_sweep
    from kdrc.io.tables import atomic_write_text, file_sha256, table_csv
    from kdrc.reference.systems import TransitionSampler

    t0 = time.perf_counter()
    with _errors():
        sched = _scheduler(scheduler)
        cfg = load_config(problem)
        check_output_dir(out, force)
        # every problem file kdrc solve takes sweeps: each point fits a clone of the file's
        # embedding with its λ and γ, and solves the file's ambiguity set (with --radii)
        amb, rad = _sweep_ambiguity(cfg, radii)
        rad_list, rad_words = _radii_label(amb, rad)
        regs = _regularizations(regularization, cfg.embedding.regularization)
        gams = _gammas(gamma, cfg.state_dim)
        seed_list = _seeds(seeds)
        sys_ = spec = None
        noise = None
        if system is not None:
            sys_, spec, noise = _make_system(system, noise_sd, noise_uniform)
            if sys_.state_dim != cfg.state_dim or sys_.action_dim != cfg.action_dim:
                raise InputError(
                    f"--system {spec.name} has {sys_.state_dim}-D states and {sys_.action_dim}-D "
                    f"actions; {problem} has {cfg.state_dim} and {cfg.action_dim} (data.state, "
                    "data.action)"
                )
        elif seed_list is not None:
            raise InputError("--seeds draws fresh data sets of a system: give --system too")
        elif noise_sd or noise_uniform is not None or lower or upper:
            raise InputError("--noise-sd, --noise-uniform, --lower and --upper need --system")
        prob = cfg.build_problem()
        data_info: dict[str, Any]
        if seed_list is not None:
            lo, hi = _state_box(spec, lower, upper)
            data: Any = TransitionSampler(
                sys_,
                int(samples),
                tuple(lo),
                tuple(hi),
                actions=tuple(tuple(a) for a in prob.action_array.tolist()),
                state_names=cfg.data.state,
                action_names=cfg.data.action,
            )
            tr0 = data(seed_list[0])
            data_info = {
                "simulated": spec.name,
                "noise": noise,
                "samples": int(samples),
                "seeds": seed_list,
                "lower": list(lo),
                "upper": list(hi),
            }
        else:
            if lower or upper:
                raise InputError("--lower and --upper are the box of simulated data: give --seeds")
            tr0 = data = cfg.load_data()
            data_info = {"file": str(cfg.data.path), "sha256": file_sha256(cfg.data.path)}
        P = cfg.grid()
        if P.size == 0:  # cost without a grid: the data's range
            n = cfg.state_dim
            k = 35 if n == 1 else max(2, int(1000 ** (1.0 / n)))
            from kdrc.reference.groundtruth import tensor_grid

            P = tensor_grid(tr0.states.min(axis=0), tr0.states.max(axis=0), k)
        template = cfg.build_embedding(tr0)
        stack = contextlib.ExitStack()
        with stack:
            client = None
            if sched != "serial":  # connect first: an unreachable scheduler fails fast
                client = stack.enter_context(_connect_quietly(sched, workers, timeout))
            rep = stack.enter_context(_Reporter(quiet))
            reference = None
            ref_info: dict[str, Any] = {"method": None}
            if sys_ is not None:
                solver, desc, n_cells = _exact_solver(sys_, prob, P, tr0.states, cells)
                ref_info = {"method": desc, "cells": n_cells}
                if solver is not None:
                    with rep.step(f"ground truth ({desc})"):
                        tg = time.perf_counter()
                        reference = solver().value(P, 0)
                        ref_info["seconds"] = round(time.perf_counter() - tg, 3)
                else:
                    rep.info(f"ground truth: {desc}; no mae / max_error")
            n_data = len(seed_list) if seed_list is not None else 1
            n_cfg = n_data * len(regs) * len(gams)
            where = {None: f"a LocalCluster of {workers} workers", "serial": "serial"}.get(
                sched, sched
            )
            kwargs = dict(
                embedding=template,
                ambiguity=amb,
                radii=rad,
                regularizations=regs,
                gammas=gams,
                seeds=seed_list,
                points=P,
                reference=reference,
            )
            ts = time.perf_counter()
            with rep.step(f"{n_cfg} configuration(s) × {rad_words} ({where})"):
                rows = run_sweep(
                    data, prob, scheduler=client if client is not None else "serial", **kwargs
                )
            sweep_s = time.perf_counter() - ts

            inside = (
                None if isinstance(prob, CostProblem) else np.asarray(prob.safe_set.contains(P))
            )
            columns = [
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
            ]
            table_rows = []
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
                table_rows.append([row.get(c) for c in columns])
            with rep.step("writing the sweep"), Staging(out, force) as tmp:
                atomic_write_text(tmp / "sweep.csv", table_csv(columns, table_rows))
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
                with open(tmp / "sweep.npz", "wb") as fh:
                    np.savez_compressed(fh, **arrays)
                meta = {
                    **run_metadata(**_invocation(ctx)),
                    "problem_file": str(problem.resolve()),
                    "problem_file_sha256": file_sha256(problem),
                    "data": data_info,
                    "system": spec.name if spec is not None else None,
                    "noise": noise,
                    "ground_truth": ref_info,
                    "scheduler": sched or "LocalCluster",
                    "workers": workers if sched is None else None,
                    "ambiguity": cfg.ambiguity.type,
                    "radii": rad_list,
                    "regularizations": regs,
                    "gammas": [_fmt_gamma(g) for g in gams],
                    "configurations": n_cfg,
                    "rows": len(rows),
                    "points": int(P.shape[0]),
                    "sweep_seconds": round(sweep_s, 3),
                    "run_seconds": round(time.perf_counter() - t0, 3),
                }
                atomic_write_text(tmp / "metadata.json", _dumps(meta))
        if not quiet:
            t = Table(title=f"{problem.name}: sweep, {len(rows)} rows")
            short = {
                "seed": "seed",
                "regularization": "λ given",
                "gamma": "γ",
                "radius": "ε",
                "lambda": "λ",
                "mean_value": "mean v₀",
                "mean_value_in_safe_set": "mean v₀ in S",
                "mae": "MAE",
                "max_error": "max |err|",
            }
            cols = ["seed"] if seed_list is not None else []
            cols += ["regularization", "gamma", "radius", "lambda", "mean_value"]
            cols += ["mean_value_in_safe_set"] if inside is not None else []
            cols += ["mae", "max_error"] if reference is not None else []
            for c in cols:
                t.add_column(short[c], justify="right")
            shown = table_rows[:40]
            for r in shown:
                cells_ = []
                for c in cols:
                    x = r[columns.index(c)]
                    cells_.append(
                        "" if x is None else f"{x:.4g}" if isinstance(x, float) else str(x)
                    )
                t.add_row(*cells_)
            Console().print(t)
            more = f" ({len(rows) - len(shown)} more rows in sweep.csv)" if len(rows) > 40 else ""
            Console(stderr=True).print(
                f"{n_cfg} configuration(s) in {sweep_s:.1f} s ({where}); wrote {out}{more}",
                highlight=False,
                soft_wrap=True,
            )


# ------------------------------------------------------------------- reproduce

#: The paper's TCL experiment.
TCL_GRID = (18.0, 23.0, 35)
TCL_SAFE = (19.0, 22.0)
TCL_RADII = (0.0, 0.01, 0.05)
TCL_HORIZON = 18
TCL_MOMENT = (0.1, 1.5)  # (b, c) of the paper's moment-set comparison
#: Methods drawn as one reference curve in every panel of reproduce.png (name -> colour).
TCL_REFERENCE = {"moment": "tab:red"}


def _tcl_transitions(system, samples: int, seed: int):
    """The transitions of ``kdrc reproduce tcl``: states uniform on the safe set."""
    from kdrc.reference.systems import sample_transitions

    return sample_transitions(
        system,
        samples,
        lower=[TCL_SAFE[0]],
        upper=[TCL_SAFE[1]],
        seed=seed,
        state_names=("temp",),
        action_names=("on",),
    )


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

    Returns
    -------
    dict
        ``grid``, ``truth``, ``methods`` (name -> DPResult), ``summary`` rows.
    """
    import tomli_w

    from kdrc.config.schema import parse_config
    from kdrc.control.store import Staging, _dumps, save_result
    from kdrc.io.plots import plot_reproduce, save_figure
    from kdrc.io.tables import (
        atomic_write_text,
        file_sha256,
        write_table_csv,
        write_transitions_csv,
    )
    from kdrc.pipeline import solve_config
    from kdrc.reference.groundtruth import grid_dp
    from kdrc.reference.systems import TCL

    rep = reporter or _Reporter(quiet=True)
    t0 = time.perf_counter()
    system = TCL()
    staging = Staging(out, force)
    with staging as tmp:
        with rep.step(f"sampling {samples} transitions"):
            tr = _tcl_transitions(system, samples, seed)
            write_transitions_csv(tr, tmp / "tcl.csv")
        results: dict[str, Any] = {}
        titles: dict[str, str] = {}
        timing: dict[str, dict] = {}
        fitted: dict[str, tuple[str, Any]] = {}  # data, kernel and embedding -> (method, cme)
        for name, (title, doc) in _tcl_methods("tcl.csv").items():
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
                "run_seconds": round(time.perf_counter() - t0, 3),
                **(extra_metadata or {}),
            }
            atomic_write_text(tmp / "metadata.json", _dumps(meta))
    return {"grid": grid, "truth": truth, "methods": results, "summary": summary}


@app.command()
def reproduce(
    ctx: typer.Context,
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
                extra_metadata=_invocation(ctx),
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
