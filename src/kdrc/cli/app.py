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

Each command parses its options, calls the library and prints: ``simulate``,
``solve``, ``validate`` and ``reproduce`` live in :mod:`kdrc.cli.commands`, what
they share in :mod:`kdrc.cli.common`.  At module level the command line imports
typer and the standard library only (numpy, rich and kdrc's library are imported
when a command runs), so ``kdrc --help`` and every command's ``--help`` start fast.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from kdrc._version import __version__
from kdrc.cli import commands
from kdrc.cli.common import (
    Force,
    Lower,
    NoiseSd,
    NoiseUniform,
    Quiet,
    System,
    Upper,
    _floats,
    _invocation,
    _make_system,
    _radii_words,
    _Reporter,
    _state_box,
)
from kdrc.cli.common import _errors as _command_errors
from kdrc.cli.helptext import ReflowingTyper

app = ReflowingTyper(
    name="kdrc",
    help="Kernel distributionally robust control: safe and optimal policies from recorded "
    "transitions.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)

app.command()(commands.simulate)
app.command()(commands.solve)
app.command()(commands.validate)


# ------------------------------------------------ names the sweep command uses

# The sweep command below uses numpy, rich's Table and Console, kdrc's errors, the
# provenance stamp and the exact ground-truth solver as module-level names.  Importing
# them at module level would load numpy, scipy and rich at every start of the command
# line, --help included; so they are bound when sweep starts: the first thing it does
# is enter ``_errors()``, which binds them (``_bind_sweep_names``).
np: Any = None
Table: Any = None
Console: Any = None
InputError: Any = None
KdrcError: Any = None
run_metadata: Any = None
_exact_solver: Any = None


def _bind_sweep_names() -> None:
    """Bind the module-level names the sweep command uses (see above)."""
    global np, Table, Console, InputError, KdrcError, run_metadata, _exact_solver
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from kdrc.core.errors import InputError, KdrcError
    from kdrc.core.provenance import run_metadata
    from kdrc.validation import exact_solver as _exact_solver


@contextlib.contextmanager
def _errors() -> Iterator[None]:
    """:func:`kdrc.cli.common._errors`, with the sweep command's names bound first."""
    _bind_sweep_names()
    with _command_errors():
        yield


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
    from kdrc.config import load_config
    from kdrc.core.problems import CostProblem
    from kdrc.distributed import sweep as run_sweep
    from kdrc.io.folders import Staging, check_output_dir
    from kdrc.io.folders import json_text as _dumps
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


app.command()(commands.reproduce)


@app.callback(invoke_without_command=True)
def _root(
    version: Annotated[bool, typer.Option("--version", help="Print the version.")] = False,
) -> None:
    if version:
        typer.echo(f"kdrc {__version__}")
        raise typer.Exit(0)


def main() -> None:
    """Entry point of the ``kdrc`` command."""
    os.environ["MPLBACKEND"] = "Agg"  # no display: matplotlib reads it when first imported
    app()


if __name__ == "__main__":
    main()
