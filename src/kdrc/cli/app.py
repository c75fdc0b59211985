"""The ``kdrc`` command-line tool.

Commands::

    kdrc simulate tcl --samples 7000 --seed 0 --out tcl.csv
    kdrc solve problem.toml --out result/
    kdrc simulate double-integrator --samples 2000 --out di.csv --noise-sd 0.02,0.1
    kdrc validate result/ --system tcl --rollouts 1000 --seed 0
    kdrc sweep problem.toml --out sweep/ --radii 0,0.01 --regularization auto,0.1
    kdrc reproduce tcl --out demo-output/
    kdrc export result/ --out policy.npz
    kdrc validate result/ --env Pendulum-v1

Long work shows rich progress bars on stderr; ``--quiet`` prints nothing but
errors.  Every error kdrc knows about (bad data, a bad problem file, a folder
it may not write to, ...) is one line on stderr and a non-zero exit status
(1), never a traceback.

Each command parses its options, calls the library and prints: ``simulate``,
``solve``, ``validate`` and ``reproduce`` live in :mod:`kdrc.cli.commands`,
``sweep`` in :mod:`kdrc.cli.sweep`, what they share in :mod:`kdrc.cli.common`; this
module only assembles the app.  At module level the command line imports
typer and the standard library only (numpy, rich and kdrc's library are imported
when a command runs), so ``kdrc --help`` and every command's ``--help`` start fast.
"""

from __future__ import annotations

import os
from typing import Annotated

import typer

from kdrc._version import __version__
from kdrc.cli import bridges, commands
from kdrc.cli.helptext import ReflowingTyper
from kdrc.cli.sweep import sweep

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
app.command()(sweep)
app.command()(commands.reproduce)
app.command()(bridges.export)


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
