"""The command ``sweep``: a parameter sweep of a problem file.

It parses its options, calls :mod:`kdrc.experiments.sweep` (which computes and writes
the sweep) and prints a summary; :mod:`kdrc.cli.app` registers it.  numpy, rich and
every kdrc module are imported inside the command, so its help starts fast.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any

import typer

from kdrc.cli.common import (
    Force,
    Lower,
    NoiseSd,
    NoiseUniform,
    Quiet,
    System,
    Upper,
    _errors,
    _floats,
    _invocation,
    _make_system,
    _print_err,
    _print_table,
    _Reporter,
    _state_box,
)

__all__ = ["sweep"]

#: A dask scheduler's address: protocol://host:port (an IPv6 host in brackets).
_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|ucx)://(\[[0-9a-fA-F:]+\]|[^\s:/\[\]]+):(\d{1,5})$")


def _scheduler(value: str | None) -> str | None:
    """``--scheduler``: None (an in-process LocalCluster), "serial", or a checked address."""
    from kdrc.core.errors import InputError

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
    """``--regularization``: numbers > 0 or 'auto' (comma lists); ``[default]`` if none."""
    from kdrc.core.errors import InputError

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
    from kdrc.core.errors import InputError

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
    """``--seeds``: distinct integers (comma lists), or None if none are given."""
    from kdrc.core.errors import InputError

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


#: Headers of the summary table's columns.
_SHORT = {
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


def _sweep_table(run, title: str, limit: int = 40) -> Any:
    """The first ``limit`` rows of a :class:`~kdrc.experiments.sweep.SweepRun`."""
    from rich.table import Table

    t = Table(title=title)
    cols = ["seed"] if run.seeded else []
    cols += ["regularization", "gamma", "radius", "lambda", "mean_value"]
    cols += ["mean_value_in_safe_set"] if run.has_safe_set else []
    cols += ["mae", "max_error"] if run.has_reference else []
    for c in cols:
        t.add_column(_SHORT[c], justify="right")
    for r in run.table[:limit]:
        cells = []
        for c in cols:
            x = r[run.columns.index(c)]
            cells.append("" if x is None else f"{x:.4g}" if isinstance(x, float) else str(x))
        t.add_row(*cells)
    return t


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
    (every \\[embedding] and \\[kernel] setting, with the configuration's λ and γ) once and
    solves the file's ambiguity set (with --radii, for sets that have radii) for all
    radii: each configuration gives what kdrc solve gives for it.  Writes into OUT:
    sweep.csv (one row per configuration and radius: the mean stage-0 value over the
    output points and over those in the safe set, and with --system mae / max_error
    against the exact ground truth), sweep.npz (the values and policy at every point, the
    points, the ground truth) and metadata.json, atomically.
    """
    from kdrc.config import load_config
    from kdrc.core.errors import InputError
    from kdrc.experiments.sweep import check_sweepable, plan_sweep
    from kdrc.io.folders import check_output_dir

    with _errors():
        sched = _scheduler(scheduler)
        cfg = load_config(problem)
        check_sweepable(cfg)  # (plan_sweep checks it too; here before the options are read)
        check_output_dir(out, force)
        rad = _floats(radii, "--radii")
        regs = _regularizations(regularization, cfg.embedding.regularization)
        gams = _gammas(gamma, cfg.state_dim)
        seed_list = _seeds(seeds)
        sys_ = spec = noise = None
        lo = hi = None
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
        if seed_list is not None:
            lo, hi = _state_box(spec, lower, upper)
        elif lower or upper:
            raise InputError("--lower and --upper are the box of simulated data: give --seeds")
        plan = plan_sweep(
            cfg,
            radii=rad,
            regularizations=regs,
            gammas=gams,
            seeds=seed_list,
            system=sys_,
            system_name=spec.name if spec is not None else None,
            noise=noise,
            samples=samples,
            lower=lo,
            upper=hi,
            cells=cells,
            problem_file=problem,
        )
        with _Reporter(quiet) as rep:
            if sys_ is not None and not plan.has_reference:
                rep.info(f"ground truth: {plan.ground_truth}; no mae / max_error")
            run = plan.run(
                out,
                scheduler=sched,
                workers=workers,
                timeout=timeout,
                force=force,
                progress=rep.tasks(),
                extra_metadata=_invocation(ctx),
            )
        if not quiet:
            _print_table(_sweep_table(run, f"{problem.name}: sweep, {run.rows} rows"))
            more = f" ({run.rows - 40} more rows in sweep.csv)" if run.rows > 40 else ""
            _print_err(
                f"{run.configurations} configuration(s) in {run.sweep_seconds:.1f} s "
                f"({run.where}); wrote {out}{more}"
            )
