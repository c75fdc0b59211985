"""The command ``export`` and the parts of ``validate`` that reach outside kdrc.

``kdrc export DIR --out policy.npz`` writes a result's policy as a standalone policy
file (:mod:`kdrc.io.policy`); ``kdrc validate DIR --env ENV_ID`` rolls the policy out
in a gymnasium environment (:func:`kdrc.gym.rollout`), and ``kdrc validate DIR --system
package.module:name`` validates on the user's own simulator
(:mod:`kdrc.core.simulators`).  As in :mod:`kdrc.cli.commands`, numpy and kdrc's
library are imported inside the functions.
"""

from __future__ import annotations

import sys
import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from kdrc.cli.common import (
    SYSTEM_HELP,
    Quiet,
    _errors,
    _invocation,
    _print_err,
    _print_table,
    _radii_words,
    _Reporter,
)

__all__ = ["ENV_RESULT", "builtin_system", "export", "user_system", "validate_env"]

#: What ``validate --env`` writes into the result folder.
ENV_RESULT = "validation-env.json"


class Rule(StrEnum):
    """Lookup rules of a policy file."""

    nearest = "nearest"
    multilinear = "multilinear"


def builtin_system(system: str | None) -> str | None:
    """A built-in system's name (or None); anything else but a ``module:name`` is an error."""
    from kdrc.core.errors import InputError

    if system is None or system in SYSTEM_HELP:
        return system
    raise InputError(
        f"--system {system!r}: not a built-in system ({', '.join(SYSTEM_HELP)}) nor a "
        "simulator package.module:name"
    )


def user_system(spec: str, transitions) -> Any:
    """The user's simulator ``package.module:name``, with the current folder importable."""
    from kdrc.core.simulators import load_simulator

    if "" not in sys.path and "." not in sys.path:
        sys.path.insert(0, "")  # as `python -m` does: modules of the current folder import
    return load_simulator(spec, transitions.state_dim, transitions.action_dim)


# ----------------------------------------------------------------- validate --env


def _env_table(rows: list[dict], title: str, result=None) -> Any:
    from rich.table import Table

    from kdrc.io.plots import set_label

    t = Table(title=title)
    t.add_column("set")
    for col in ("mean return", "outcome", "95% CI", "mean v₀", "CI covers v₀"):
        t.add_column(col, justify="right")
    for s in rows:
        has = s["estimate"] is not None
        t.add_row(
            set_label(result, s["radius"]),
            f"{s['mean_return']:.4g}",
            f"{s['estimate']:.4f}" if has else "",
            f"[{s['lower']:.4f}, {s['upper']:.4f}]" if has else "",
            f"{s['computed']:.4f}",
            ("yes" if s["covers"] else "no") if has else "",
        )
    return t


def validate_env(
    ctx: typer.Context,
    directory: Path,
    env_id: str,
    episodes: int | None,
    seed: int,
    quiet: bool,
) -> None:
    """``kdrc validate DIR --env ENV_ID``: every radius's policy rolled out in the env.

    Per radius: the mean return, the problem's outcome (safety or reach-avoid
    probability, or total cost) over the episodes with its confidence interval, and the
    result's own stage-0 value averaged over the episodes' initial states.
    """
    import numpy as np

    from kdrc.control.result import load_result
    from kdrc.control.store import read_manifest
    from kdrc.core.errors import InputError
    from kdrc.core.provenance import run_metadata
    from kdrc.gym import make_env, rollout
    from kdrc.io.folders import json_text
    from kdrc.io.tables import atomic_write_text

    t0 = time.perf_counter()
    n_ep = 100 if episodes is None else int(episodes)
    with _errors():
        read_manifest(directory)
        result = load_result(directory)
        env = make_env(env_id)
        tr = result.transitions
        d = int(np.prod(env.observation_space.shape or (0,)))
        if d != tr.state_dim:
            raise InputError(
                f"environment {env_id!r} has {d}-D observations; the result in {directory} "
                f"has {tr.state_dim}-D states {list(tr.state_names)}"
            )
        rows = []
        with _Reporter(quiet) as rep:
            rep.info(
                f"{env_id}: {_radii_words(len(result.radii))}, {n_ep} episodes of up to "
                f"{result.horizon} steps (seed {seed})"
            )
            task = rep.progress.add_task("rollouts in the environment", total=len(result.radii))
            for i, r in enumerate(result.radii):
                ro = rollout(
                    env,
                    result.policy_fn(r),
                    n_ep,
                    seed,
                    horizon=result.horizon,
                    problem=result.problem,
                )
                # (n, R) for a DPResult, (n,) for an AdditiveResult (its one "radius")
                v0 = np.asarray(result.value(ro.initial_states, 0))
                v0 = v0.reshape(ro.initial_states.shape[0], -1)
                computed = float(v0[:, i].mean())
                s = ro.summary()
                s.update(radius=r, computed=computed)
                s["covers"] = (
                    None if ro.estimate is None else bool(ro.lower <= computed <= ro.upper)
                )
                rows.append(s)
                rep.progress.update(task, completed=i + 1)
            meta = {
                "env": env_id,
                "episodes": n_ep,
                "seed": seed,
                "radii": rows,
                "run_seconds": round(time.perf_counter() - t0, 3),
                **run_metadata(**_invocation(ctx)),
            }
            atomic_write_text(directory / ENV_RESULT, json_text(meta))
        if not quiet:
            _print_table(_env_table(rows, f"validation in {env_id}, {n_ep} episodes", result))
            _print_err(f"wrote {ENV_RESULT} in {directory}")


# ------------------------------------------------------------------------- export


def _export_grid(result, points, lower, upper) -> Any:
    """The axes of ``--points`` (None: the output grid)."""
    import numpy as np

    from kdrc.cli.common import _floats
    from kdrc.core.errors import InputError

    if points is None:
        if lower or upper:
            raise InputError("--lower and --upper go with --points")
        return None
    d = result.transitions.state_dim

    def per_dim(values, option):
        v = _floats(values, option)
        if v is None:
            return None
        if len(v) not in (1, d):
            raise InputError(f"{option}: the result has {d} state dimension(s); got {len(v)}")
        return np.broadcast_to(np.asarray(v, dtype=float), (d,))

    n = per_dim(points, "--points")
    if np.any(n != np.round(n)) or np.any(n < 1):
        raise InputError(f"--points: expected whole numbers >= 1, got {list(n)}")
    safe = result.problem.state_sets.get("safe_set")
    box = None
    if result.points.size:
        box = result.points.min(axis=0), result.points.max(axis=0)
    elif safe is not None and hasattr(safe, "lower"):
        box = np.asarray(safe.lower, dtype=float), np.asarray(safe.upper, dtype=float)
    lo, hi = per_dim(lower, "--lower"), per_dim(upper, "--upper")
    if (lo is None or hi is None) and box is None:
        raise InputError("--points: give --lower and --upper (no output points, no box safe set)")
    lo = box[0] if lo is None else lo
    hi = box[1] if hi is None else hi
    for j in range(d):
        if not lo[j] < hi[j] and n[j] > 1:
            raise InputError(f"--lower {lo[j]:g} must be below --upper {hi[j]:g} (dimension {j})")
    return [np.linspace(lo[j], hi[j], int(n[j])) for j in range(d)]


def export(
    directory: Annotated[Path, typer.Argument(help="Result folder (from kdrc solve).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Policy file to write (.npz).")],
    radius: Annotated[
        float | None, typer.Option(help="Which solved radius (default: the first).")
    ] = None,
    rule: Annotated[
        Rule | None,
        typer.Option(
            help="Lookup between grid points (default: nearest for discrete actions, "
            "multilinear for a smooth action kernel)."
        ),
    ] = None,
    points: Annotated[
        list[str] | None,
        typer.Option(
            metavar="N[,N...]",
            help="Export on a grid of N points per state dimension (one value for all, or "
            "one per dimension) from --lower to --upper, instead of the output grid.",
        ),
    ] = None,
    lower: Annotated[
        list[str] | None,
        typer.Option(
            metavar="X[,X...]",
            help="Lower corner of the --points grid (default: the output points' smallest "
            "coordinates, else the safe set's corner).",
        ),
    ] = None,
    upper: Annotated[
        list[str] | None,
        typer.Option(metavar="X[,X...]", help="Upper corner of the --points grid (as --lower)."),
    ] = None,
    force: Annotated[bool, typer.Option(help="Replace an existing policy file.")] = False,
    quiet: Quiet = False,
) -> None:
    """Write a result's policy as a standalone policy file that numpy alone can load.

    The file holds the per-stage action table on the result's output grid (or on the
    --points grid), the grid,
    the lookup rule, the action values, the format and kdrc versions and a checksum
    (docs/policy-format.md); kdrc.load_policy(FILE) returns policy(stage, states).
    """
    from kdrc.control.result import load_result
    from kdrc.control.store import read_manifest
    from kdrc.io.policy import load_policy

    with _errors():
        read_manifest(directory)
        result = load_result(directory)
        grid = _export_grid(result, points, lower, upper)
        path = result.export_policy(
            out, grid, rule=None if rule is None else str(rule), radius=radius, force=force
        )
        if not quiet:
            _print_err(f"wrote {path}: {load_policy(path)!r}")
