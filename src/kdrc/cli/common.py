"""What the commands share: options, their parsing, errors, progress and provenance.

Nothing here imports numpy, rich or kdrc's library at module level (only typer and
the standard library): ``kdrc --help`` and every command's ``--help`` start in a
fraction of a second.  Each function imports what it needs when it runs.
"""

from __future__ import annotations

import contextlib
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Iterator
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

#: The built-in systems (the keys of :data:`kdrc.reference.systems.SYSTEMS`, in its
#: order) and their help: description and data columns.  Written out here so that a
#: command's help imports neither numpy nor scipy; tests/test_cli.py checks it is the
#: registry's.
SYSTEM_HELP = {
    "tcl": "thermostatically controlled load of the paper (1-D, a in {0, 1}), columns temp, on",
    "tcl-power": "the TCL with a continuous cooling power (1-D, a in [0, 1]), columns temp, power",
    "double-integrator": "sampled double integrator (position, velocity), a in {-1, 0, 1}, "
    "columns pos, vel, acc",
    "cwh": "planar Clohessy-Wiltshire-Hill relative dynamics (x, y, vx, vy), 5 thrusts, "
    "columns x, y, vx, vy, ux, uy",
}

#: Built-in systems (the choices of ``simulate``, ``validate --system`` and ``sweep
#: --system``), one per entry of :data:`kdrc.reference.systems.SYSTEMS`.
System = StrEnum("System", {name: name for name in SYSTEM_HELP})  # type: ignore[misc]
System.__doc__ = "Built-in systems (kdrc.reference.systems.SYSTEMS)."


class Experiment(StrEnum):
    """Experiments of the paper."""

    tcl = "tcl"


def systems_help() -> str:
    """The built-in systems in words, for the help of ``simulate``."""
    return "; ".join(f"{name}: {text}" for name, text in SYSTEM_HELP.items())


# --------------------------------------------------------------------- helpers


def _radii_words(n: int) -> str:
    return f"{n} radius" if n == 1 else f"{n} radii"


def _one_line(msg: str) -> str:
    return " ".join(str(msg).split())


#: Set (to anything) to get Python's traceback of an internal error instead of one line.
DEBUG_ENV = "KDRC_DEBUG"
#: Exit status of an internal error (a bug), EX_SOFTWARE of sysexits.h.
INTERNAL_ERROR = 70


@contextlib.contextmanager
def _errors() -> Iterator[None]:
    """Turn kdrc's errors (and OS errors) into one line on stderr and exit status 1; any
    other exception (a bug) into one line and exit status 70 (with KDRC_DEBUG set: raised)."""
    from kdrc.core.errors import KdrcError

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
    except Exception as exc:
        if type(exc).__module__.split(".")[0] in ("typer", "click") or os.environ.get(DEBUG_ENV):
            raise  # the command line's own exits and usage errors; a traceback when asked
        typer.echo(
            f"kdrc: internal error: {type(exc).__name__}: {_one_line(str(exc))} (a bug in kdrc: "
            f"please report it with the command; {DEBUG_ENV}=1 prints the traceback)",
            err=True,
        )
        raise typer.Exit(INTERNAL_ERROR) from None


def _invocation(ctx: typer.Context) -> dict[str, Any]:
    """The command line and the parsed arguments of the running command."""
    if sys.argv and Path(sys.argv[0]).name in ("kdrc", "__main__.py"):
        command = shlex.join(["kdrc", *sys.argv[1:]])
    else:  # called in-process (typer's test runner, a notebook)
        command = f"{ctx.command_path} {ctx.params}"
    arguments = {k: (str(v) if isinstance(v, Path | Enum) else v) for k, v in ctx.params.items()}
    return {"command": command, "arguments": arguments}


def _print_err(msg: str) -> None:
    """One message on stderr, as rich prints it (no highlighting, no wrapping)."""
    from rich.console import Console

    Console(stderr=True).print(msg, highlight=False, soft_wrap=True)


def _print_table(table: Any) -> None:
    from rich.console import Console

    Console().print(table)


class _Reporter:
    """Rich progress bars on stderr (disabled by ``--quiet``).

    Inside it, kdrc's own warnings (:class:`kdrc.core.errors.KdrcWarning`, e.g. a long
    solve) are printed as one line ``kdrc: warning: ...`` on stderr, or not at all under
    ``--quiet``; other warnings are shown as Python shows them.
    """

    def __init__(self, quiet: bool):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
        )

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
        import warnings

        from kdrc.core.errors import KdrcWarning

        self._warnings = warnings.catch_warnings()
        self._warnings.__enter__()
        warnings.simplefilter("ignore" if self.quiet else "always", KdrcWarning)
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None) -> None:
            if issubclass(category, KdrcWarning):
                self.progress.console.print(
                    f"kdrc: warning: {_one_line(str(message))}",
                    highlight=False,
                    soft_wrap=True,
                    markup=False,
                )
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.progress.__exit__(*exc)
        finally:
            self._warnings.__exit__(*exc)

    def info(self, msg: str) -> None:
        if not self.quiet:
            self.progress.console.print(msg, highlight=False, soft_wrap=True)

    @contextlib.contextmanager
    def step(self, description: str) -> Iterator[None]:
        task = self.progress.add_task(description, total=None)
        yield
        self.progress.update(task, total=1, completed=1)

    def tasks(self) -> Callable[[str, int, int | None], None]:
        """A ``progress(description, done, total)`` callback: one bar per description
        (``total`` None: a spinner until it is known)."""
        ids: dict[str, Any] = {}

        def cb(description: str, done: int, total: int | None) -> None:
            if description not in ids:
                ids[description] = self.progress.add_task(description, total=total)
            self.progress.update(ids[description], total=total, completed=done)

        return cb

    def solver(self, prefix: str) -> tuple[Callable[[str, int, int], None], dict[str, float]]:
        """A ``progress(phase, done, total)`` callback for :func:`kdrc.pipeline.solve_config`,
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


# ------------------------------------------------------------ option values


def _floats(values: list[str] | None, option: str) -> tuple[float, ...] | None:
    """Numbers of a repeatable option whose values may also be comma lists."""
    from kdrc.core.errors import InputError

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
    from kdrc.core.errors import InputError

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
    from kdrc.core.errors import InputError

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
    from kdrc.core.errors import InputError, KdrcError

    spec = _spec(system)
    params: dict[str, Any] = {}
    if noise_uniform is not None:
        if "noise_uniform" not in spec.parameters:
            raise InputError(
                f"--noise-uniform: system {spec.name} has Gaussian noise (only tcl and "
                "tcl-power take a uniform noise law); use --noise-sd"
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
    if spec.name in ("tcl", "tcl-power"):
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
    from kdrc.core.errors import InputError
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


# ------------------------------------------------------------------- options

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
