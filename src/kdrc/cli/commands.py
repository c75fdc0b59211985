"""The commands ``simulate``, ``solve``, ``validate`` and ``reproduce``.

Each parses its options, calls the library and prints; :mod:`kdrc.cli.app` registers
them.  numpy, rich and every kdrc module are imported inside the commands, so their
help starts fast.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer

from kdrc.cli.common import (
    SYSTEM_HELP,
    Experiment,
    Force,
    Lower,
    NoiseSd,
    NoiseUniform,
    Quiet,
    System,
    Upper,
    _errors,
    _invocation,
    _make_system,
    _print_err,
    _print_table,
    _radii_words,
    _Reporter,
    _state_box,
    _system_of_result,
    systems_help,
)

__all__ = ["reproduce", "simulate", "solve", "validate"]


# -------------------------------------------------------------------- simulate


def simulate(
    system: Annotated[System, typer.Argument(help="Built-in system: " + systems_help())],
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
    uniform over the system's finite action set (tcl-power: uniform on [0, 1]); the
    columns are the system's state names, action names and the state names with
    "_next" (e.g. temp, on, temp_next for tcl; temp, power, temp_next for tcl-power;
    pos, vel, acc, pos_next, vel_next for double-integrator).
    """
    from kdrc.core.errors import KdrcError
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
            _print_err(
                f"wrote {samples} transitions of {spec.name} (noise {noise}, seed {seed}, states "
                f"in {list(lo)}..{list(hi)}) to {out}; columns {', '.join(names)}"
            )


# ----------------------------------------------------------------------- solve


def _summary_table(result, title: str) -> Any:
    from rich.table import Table

    from kdrc.io.plots import set_label

    t = Table(title=title)
    t.add_column("set")
    t.add_column("min v₀", justify="right")
    t.add_column("mean v₀", justify="right")
    t.add_column("max v₀", justify="right")
    for i, r in enumerate(result.radii):
        v = result.values[i, 0]
        t.add_row(set_label(result, r), f"{v.min():.4f}", f"{v.mean():.4f}", f"{v.max():.4f}")
    return t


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
    from kdrc.config import load_config
    from kdrc.io.folders import check_output_dir
    from kdrc.io.tables import file_sha256
    from kdrc.pipeline import fit_additive, solve_config

    t0 = time.perf_counter()
    with _errors():
        cfg = load_config(problem)
        check_output_dir(out, force)
        tr = cfg.load_data()  # every input is checked before any progress is shown
        cfg.grid()  # the output points (a points file is read and checked here)
        # the additive model's fit is quick and holds its residual checks: before any output
        t_fit = time.perf_counter()
        model = fit_additive(cfg, tr) if cfg.embedding.additive else None
        t_fit = time.perf_counter() - t_fit
        with _Reporter(quiet) as rep:
            rep.info(
                f"{cfg.data.path}: {tr.m} transitions, state {list(tr.state_names)}, "
                f"action {list(tr.action_names)}"
            )
            cb, times = rep.solver("")
            result = solve_config(cfg, transitions=tr, progress=cb, writes=True, model=model)
            with rep.step("writing the result"):
                meta = {
                    **_invocation(ctx),
                    "problem_file": str(problem.resolve()),
                    "problem_file_sha256": file_sha256(problem),
                    "fit_seconds": round(t_fit, 3)
                    if model is not None
                    else times.get("fit_seconds"),
                    "solve_seconds": times.get("solve_seconds"),
                    "run_seconds": round(time.perf_counter() - t0, 3),
                }
                path = result.save(out, force=force, config=cfg, metadata=meta)
        if not quiet:
            _print_table(_summary_table(result, f"{problem.name}: values at stage 0"))
            _print_err(f"{_model_words(result)}; wrote {path}")


def _model_words(result) -> str:
    """The fitted transition model in words, for the line under the summary table."""
    model = getattr(result, "model", None)
    if model is None:
        cme = result.cme
        return f"kernel {cme.kernel_}, λ = {cme.regularization_:.6g} ({cme.convention})"
    cells = "×".join(str(c) for c in result.metadata["grid"]["cells"])
    sd = ", ".join(f"{x:.4g}" for x in model.residuals_.std(axis=0))
    cert = result.metadata.get("certificate")
    how = "nominal" if cert is None else f"calibrated (construction (c), {cert['confidence']:g})"
    return (
        f"additive-noise model: {model.residuals_.shape[0]} pooled residuals (sd {sd}), "
        f"grid of {cells} cells, {how}"
    )


# -------------------------------------------------------------------- validate


def _validation_table(report, title: str, result=None) -> Any:
    from rich.table import Table

    from kdrc.io.plots import set_label

    t = Table(title=title)
    side = "≥" if not report.problem.maximize else "≤"
    t.add_column("set")
    for col in (
        "|v − MC|",
        "CI covers v",
        "|exact − MC|",
        "gap to optimum",
        f"v {side} truth",
    ):
        t.add_column(col, justify="right")
    for s in report.summary():
        exact = s["exact_mc_error"] is not None
        t.add_row(
            set_label(result, s["radius"]),
            f"{s['mc_error']:.4f}",
            f"{s['coverage']:.0%}",
            f"{s['exact_mc_error']:.4f}" if exact else "",
            f"{s['gap']:.4f}" if exact else "",
            f"{s['certified']:.0%}" + ("" if exact else " (MC)"),
        )
    return t


def validate(
    ctx: typer.Context,
    directory: Annotated[Path, typer.Argument(help="Result folder (from kdrc solve).")],
    system: Annotated[
        str | None,
        typer.Option(
            metavar="NAME|MODULE:OBJECT",
            help="The true system: a built-in one (" + ", ".join(SYSTEM_HELP) + "), or your "
            "own simulator as package.module:name, an object with step(states, actions, rng) "
            "or a class or function that makes one (docs/data-bridges.md); default: the "
            "built-in system whose column names the data has.",
        ),
    ] = None,
    env: Annotated[
        str | None,
        typer.Option(
            "--env",
            metavar="ENV_ID",
            help="Roll the policy out in this gymnasium environment instead (needs "
            "kdrc[gym]); writes validation-env.json.  --rollouts is then the number of "
            "episodes (default 100).",
        ),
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
    from kdrc.cli.bridges import builtin_system, user_system, validate_env
    from kdrc.control.result import load_result
    from kdrc.control.store import read_manifest
    from kdrc.core.provenance import run_metadata
    from kdrc.io.folders import json_text
    from kdrc.io.plots import save_figure
    from kdrc.io.tables import atomic_write_text, write_table_csv
    from kdrc.validation import plan_validation

    if env is not None:  # rollouts in a gymnasium environment: their own code path
        with _errors():
            if system is not None or cells is not None or noise_sd or noise_uniform is not None:
                from kdrc.core.errors import InputError

                raise InputError("--env: give no --system, --cells or noise option with it")
        validate_env(ctx, directory, env, rollouts, seed, quiet)
        return
    t0 = time.perf_counter()
    with _errors():
        simulator = system is not None and ":" in system
        if simulator and (noise_sd or noise_uniform is not None):
            from kdrc.core.errors import InputError

            raise InputError("--noise-sd and --noise-uniform apply to built-in systems only")
        builtin = None if simulator else builtin_system(system)
        if noise_uniform is not None and builtin is not None:
            _make_system(builtin, noise_sd, noise_uniform)  # an impossible option: say so first
        read_manifest(directory)
        result = load_result(directory)  # no progress yet: an error below is one line
        tr = result.transitions
        if simulator:
            sys_, name = user_system(system, tr), system
            noise = "the simulator's own"
        else:
            name = _system_of_result(builtin, tr)
            sys_, _, noise = _make_system(name, noise_sd, noise_uniform)
        plan = plan_validation(
            result,
            sys_,
            rollouts=rollouts,
            cells=cells,
            source=str(directory),
            system_name=f"system {name}",
        )
        with _Reporter(quiet) as rep:
            rep.info(
                f"{name}: {result.points.shape[0]} points, {_radii_words(len(result.radii))}, "
                f"{plan.rollouts} rollouts per point"
                f"{' (automatic)' if plan.rollouts_automatic else ''}; "
                f"exact ground truth: {plan.exact}"
            )
            task = rep.progress.add_task("Monte Carlo and policy evaluation", total=plan.steps)
            report = plan.run(
                seed=seed, progress=lambda done, _: rep.progress.update(task, completed=done)
            )
            write_table_csv(directory / "validation.csv", *report.table())
            meta = {
                "system": name,
                "noise": noise,
                **report.settings(),
                "run_seconds": round(time.perf_counter() - t0, 3),
                **run_metadata(**_invocation(ctx)),
            }
            atomic_write_text(directory / "validation.json", json_text(meta))
            save_figure(report.figure(), directory / "validation.png")
        if not quiet:
            title = f"validation on {name}, {report.rollouts} rollouts per point"
            _print_table(_validation_table(report, title, result))
            _print_err(
                f"noise {noise}; Monte Carlo {report.monte_carlo_seconds:.1f} s, exact "
                f"{report.exact_seconds:.1f} s; wrote validation.csv, validation.json and "
                f"validation.png in {directory}"
            )


# ------------------------------------------------------------------- reproduce


def _reproduce_table(run, title: str) -> Any:
    from rich.table import Table

    t = Table(title=title)
    for col in ("method", "ε", "MAE", "MAE in S", "max |err|", "fit s", "solve s"):
        t.add_column(col, justify="right" if col != "method" else "left")
    for s in run.summary:
        t.add_row(
            s["method"],
            f"{s['radius']:g}",
            f"{s['mae']:.4f}",
            f"{s['mae_in_S']:.4f}",
            f"{s['max_abs_error']:.4f}",
            f"{s['fit_seconds']:.1f}" if s["fit_seconds"] is not None else "",
            f"{s['solve_seconds']:.1f}" if s["solve_seconds"] is not None else "",
        )
    return t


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
    from kdrc.experiments.tcl import reproduce_tcl

    t0 = time.perf_counter()
    with _errors():
        with _Reporter(quiet) as rep:
            run = reproduce_tcl(
                out,
                samples=samples,
                seed=seed,
                cells=cells,
                force=force,
                progress=rep.tasks(),
                extra_metadata=_invocation(ctx),
            )
        if not quiet:
            title = f"TCL, m = {samples}, seed {seed}: |v₀ − ground truth| on 35 points"
            _print_table(_reproduce_table(run, title))
            _print_err(
                f"wrote {out} in {time.perf_counter() - t0:.1f} s (figure: "
                f"{Path(out) / 'reproduce.png'})"
            )
