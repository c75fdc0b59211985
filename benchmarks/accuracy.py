"""Accuracy of the ε = 0 (nominal) value against the exact ground truth, over fresh data sets.

The Targets table of issue 14, measured with the library defaults
(``ConditionalMeanEmbedding()`` fitted with the problem's actions, ``kdrc.solve``), or with
``--estimator additive`` for the declared additive-noise model (``AdditiveNoiseModel()``
fitted with the problem's actions, ``kdrc.solve_additive``):

* ``tcl-normal``: TCL, N(0, 0.4²) noise, 18 transitions, m = 7000;
* ``tcl-laplace``, ``tcl-t3``: the same with Laplace and Student-t (ν = 3) noise of the
  same variance 0.4² (Laplace scale 0.4/√2, t scale 0.4/√3);
* ``di``: the double integrator (dt 0.25, actions {-1, 0, 1}) with noise on the
  velocity only (N(0, 0.1²); the position update is exact), safety of S = [-1, 1]²
  for 20 transitions, m = 10⁴.

Data: states uniform on the safe box, actions uniform over the finite set, seeds
``--seed0, --seed0 + 1, ...`` (one fresh data set each).  Ground truth: ``kdrc.grid_dp``
(1-D, 3000 cells) and ``kdrc.grid_dp_nd`` (2-D, ``--di-cells`` per axis; 200 and 400
cells differ by 0.0008 in mean absolute value over S), each evaluated at the output
points by one exact step.  Output points: 35 on [18, 23] (TCL), a 23 × 23 grid on
[-1.1, 1.1]² (DI); the error is over the points in S.  Per row: the mean absolute error
(mean over data sets of the per-data-set MAE, with its standard deviation and range),
the mean signed error (with its standard deviation), the largest absolute error, and the
fit + solve time per data set (one BLAS thread).  ``--plot`` draws the error profile
against the state (signed error averaged over the data sets, ± one standard deviation;
for DI a map of the mean signed error).

``--paper-comparison`` prints the older table of docs/accuracy.md instead (defaults beside
the paper's settings, TCL N(0, sd²), seeds 1-5).

Run:  python benchmarks/accuracy.py [--rows tcl-normal di] [--datasets 10] [--samples M]
      [--plot docs/accuracy_profile.png] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats
from threadpoolctl import threadpool_limits

import kdrc

ROWS = ("tcl-normal", "tcl-laplace", "tcl-t3", "di")
SD = 0.4  # TCL noise standard deviation (all three laws)


class VelocityNoise:
    """Noise of the double integrator on the velocity only: position exact, velocity N(0, sd²).

    ``marginals`` (a point mass at 0, a normal) is what ``kdrc.grid_dp_nd`` integrates;
    ``rvs`` what ``kdrc.sample_transitions`` draws.
    """

    def __init__(self, sd: float) -> None:
        self.sd = float(sd)

    @property
    def marginals(self) -> tuple[Any, Any]:
        return stats.rv_discrete(values=([0.0], [1.0])), stats.norm(0.0, self.sd)

    def rvs(self, size: tuple[int, int], random_state=None) -> np.ndarray:
        n, d = size
        rng = np.random.default_rng(random_state)
        out = np.zeros((n, d))
        out[:, 1] = self.sd * rng.standard_normal(n)
        return out


def velocity_noise_integrator(sd: float = 0.1) -> kdrc.DoubleIntegrator:
    """``kdrc.DoubleIntegrator()`` (dt 0.25, actions {-1, 0, 1}) with :class:`VelocityNoise`."""
    di = kdrc.DoubleIntegrator()
    object.__setattr__(di, "noise", VelocityNoise(sd))
    return di


@dataclass
class Case:
    name: str
    label: str
    system: Any
    problem: Any
    points: np.ndarray
    lower: list[float]
    upper: list[float]
    samples: int


def make_case(name: str, samples: int | None) -> Case:
    if name.startswith("tcl"):
        noise = {
            "tcl-normal": stats.norm(0.0, SD),
            "tcl-laplace": stats.laplace(0.0, SD / np.sqrt(2.0)),
            "tcl-t3": stats.t(3, 0.0, SD / np.sqrt(3.0)),
        }[name]
        label = {
            "tcl-normal": "TCL, N(0, 0.4²)",
            "tcl-laplace": "TCL, Laplace (sd 0.4)",
            "tcl-t3": "TCL, Student-t ν = 3 (sd 0.4)",
        }[name]
        problem = kdrc.SafetyProblem(
            horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
        )
        return Case(
            name,
            label,
            kdrc.TCL(noise=noise),
            problem,
            np.linspace(18.0, 23.0, 35)[:, None],
            [19.0],
            [22.0],
            samples or 7000,
        )
    if name == "di":
        problem = kdrc.SafetyProblem(
            horizon=20,
            actions=[[-1.0], [0.0], [1.0]],
            safe_set=kdrc.Box((-1.0, -1.0), (1.0, 1.0)),
        )
        return Case(
            name,
            "double integrator, velocity noise N(0, 0.1²), 3 actions, 20 transitions",
            velocity_noise_integrator(0.1),
            problem,
            kdrc.tensor_grid([-1.1, -1.1], [1.1, 1.1], 23),
            [-1.0, -1.0],
            [1.0, 1.0],
            samples or 10_000,
        )
    raise SystemExit(f"unknown row {name!r}; rows: {', '.join(ROWS)}")


def ground_truth(case: Case, di_cells: int) -> np.ndarray:
    """Exact optimal safety value at the case's output points."""
    if case.system.state_dim == 1:
        g = kdrc.grid_dp(case.system, case.problem, case.lower[0], case.upper[0], cells=3000)
    else:
        g = kdrc.grid_dp_nd(case.system, case.problem, case.lower, case.upper, di_cells)
    return np.asarray(g.value(case.points))


def one_dataset(case: Case, seed: int, estimator: str = "cme") -> dict:
    """Fit the estimator to one fresh data set and solve: values at the points, timings.

    ``cme``: the library defaults (``ConditionalMeanEmbedding()``, ``kdrc.solve``);
    ``additive``: the declared additive-noise model (``AdditiveNoiseModel()``,
    ``kdrc.solve_additive``).
    """
    t0 = time.perf_counter()
    data = kdrc.sample_transitions(
        case.system, case.samples, lower=case.lower, upper=case.upper, seed=seed
    )
    actions = case.problem.action_array
    if estimator == "additive":
        model = kdrc.AdditiveNoiseModel().fit(data, actions=actions)
        t1 = time.perf_counter()
        res = kdrc.solve_additive(case.problem, model, points=case.points)
        chosen = [(s["length_scale_factor"], s["regularization"]) for s in model.selection_]
        lam, kernel = (
            [c[1] for c in chosen],
            f"additive: (factor, λ) per action and coordinate {chosen}",
        )
    else:
        cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=actions)
        t1 = time.perf_counter()
        res = kdrc.solve(case.problem, cme, points=case.points)
        lam, kernel = float(cme.regularization_), repr(cme.kernel_.state)
    t2 = time.perf_counter()
    return {
        "seed": seed,
        "values": res.values[0, 0],
        "fit_s": t1 - t0,
        "solve_s": t2 - t1,
        "lambda": lam,
        "state_kernel": kernel,
    }


def summarise(case: Case, truth: np.ndarray, runs: list[dict]) -> dict:
    inside = case.problem.safe_set.contains(case.points)
    err = np.stack([r["values"] - truth for r in runs])  # (datasets, points)
    mae = np.abs(err[:, inside]).mean(axis=1)
    signed = err[:, inside].mean(axis=1)
    secs = np.array([r["fit_s"] + r["solve_s"] for r in runs])
    return {
        "row": case.name,
        "label": case.label,
        "m": case.samples,
        "datasets": len(runs),
        "seeds": [r["seed"] for r in runs],
        "mae_mean": float(mae.mean()),
        "mae_sd": float(mae.std(ddof=1)) if len(runs) > 1 else 0.0,
        "mae_min": float(mae.min()),
        "mae_max": float(mae.max()),
        "signed_mean": float(signed.mean()),
        "signed_sd": float(signed.std(ddof=1)) if len(runs) > 1 else 0.0,
        "max_abs": float(np.abs(err[:, inside]).max()),
        "seconds_mean": float(secs.mean()),
        "fit_s_mean": float(np.mean([r["fit_s"] for r in runs])),
        "solve_s_mean": float(np.mean([r["solve_s"] for r in runs])),
        "truth_range_in_S": [float(truth[inside].min()), float(truth[inside].max())],
        "per_dataset_mae": mae.tolist(),
        "per_dataset_signed": signed.tolist(),
        "lambdas": [r["lambda"] for r in runs],
        "state_kernels": [r["state_kernel"] for r in runs],
        "points": case.points.tolist(),
        "inside": inside.tolist(),
        "truth": truth.tolist(),
        "error_mean": err.mean(axis=0).tolist(),
        "error_sd": (err.std(axis=0, ddof=1) if len(runs) > 1 else 0 * err[0]).tolist(),
        "abs_error_mean": np.abs(err).mean(axis=0).tolist(),
    }


TARGETS = {
    "tcl-normal": (0.012, 0.005),
    "tcl-laplace": (0.015, 0.005),
    "tcl-t3": (0.015, 0.005),
    "di": (0.02, 0.005),
}


def table(rows: list[dict]) -> str:
    lines = [
        "| case | m | data sets | MAE over S: mean ± sd (range) | target | "
        "signed error: mean ± sd | target | max \\|err\\| | s per data set |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        te, ts = TARGETS[r["row"]]
        lines.append(
            f"| {r['label']} | {r['m']} | {r['datasets']} | {r['mae_mean']:.4f} ± "
            f"{r['mae_sd']:.4f} ({r['mae_min']:.4f}–{r['mae_max']:.4f}) | ≤ {te} | "
            f"{r['signed_mean']:+.4f} ± {r['signed_sd']:.4f} | ±{ts} | {r['max_abs']:.3f} | "
            f"{r['seconds_mean']:.1f} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    one_d = [r for r in rows if len(r["points"][0]) == 1]
    two_d = [r for r in rows if len(r["points"][0]) == 2]
    ncols = (1 if one_d else 0) + len(two_d)
    fig = Figure(figsize=(6.0 * ncols, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    col = 0
    if one_d:
        ax = axes[0]
        for r in one_d:
            x = np.asarray(r["points"])[:, 0]
            inside = np.asarray(r["inside"])
            e, s = np.asarray(r["error_mean"]), np.asarray(r["error_sd"])
            (line,) = ax.plot(x[inside], e[inside], marker=".", label=r["label"])
            ax.fill_between(
                x[inside], (e - s)[inside], (e + s)[inside], color=line.get_color(), alpha=0.15
            )
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("temperature x (°C), output points in S")
        ax.set_ylabel("kdrc − truth (stage-0 safety value)")
        ax.set_title(f"TCL: signed error, mean ± sd over {one_d[0]['datasets']} data sets")
        ax.legend(fontsize=8)
        col = 1
    for r in two_d:
        ax = axes[col]
        col += 1
        P = np.asarray(r["points"])
        n = math.isqrt(P.shape[0])
        e = np.asarray(r["error_mean"]).reshape(n, n)
        e = np.where(np.asarray(r["inside"]).reshape(n, n), e, np.nan)
        lim = float(np.nanmax(np.abs(e)))
        im = ax.pcolormesh(
            P[:, 0].reshape(n, n),
            P[:, 1].reshape(n, n),
            e,
            cmap="RdBu_r",
            vmin=-lim,
            vmax=lim,
            shading="nearest",
        )
        fig.colorbar(im, ax=ax, label="kdrc − truth, mean over data sets")
        ax.set_xlabel("position")
        ax.set_ylabel("velocity")
        ax.set_title(f"double integrator: signed error ({r['datasets']} data sets)")
    fig.savefig(path, dpi=110)


def commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def paper_comparison(noise_sd: float, samples: int, seeds: list[int]) -> None:
    """The older table: kdrc defaults beside the paper's settings, TCL N(0, sd²)."""
    system = kdrc.TCL(noise=stats.norm(0.0, noise_sd))
    problem = kdrc.SafetyProblem(
        horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
    )
    grid = np.linspace(18.0, 23.0, 35)[:, None]
    inside = problem.safe_set.contains(grid)
    truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=3000).value(grid)
    print("| seed | empirical noise sd | kdrc defaults MAE | paper's settings MAE |")
    print("|---|---|---|---|")
    for seed in seeds:
        data = kdrc.sample_transitions(system, samples, lower=[19], upper=[22], seed=seed)
        w = data.next_states[:, 0] - system.mean_next(data.states, data.actions)[:, 0]
        ours = kdrc.ConditionalMeanEmbedding(
            kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Delta())
        ).fit(data)
        paper = kdrc.ConditionalMeanEmbedding(
            kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.CubicSpline(), "sum"),
            200.0,
            bandwidth=None,
            normalize=False,
        ).fit(data)
        err = [
            np.mean(np.abs(kdrc.solve(problem, c, points=grid).values[0, 0] - truth)[inside])
            for c in (ours, paper)
        ]
        print(f"| {seed} | {w.std():.4f} | {err[0]:.4f} | {err[1]:.4f} |", flush=True)


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    p.add_argument("--datasets", type=int, default=10, help="fresh data sets per row")
    p.add_argument("--di-datasets", type=int, default=None, help="data sets of the DI row")
    p.add_argument("--samples", type=int, default=None, help="m (default: 7000 TCL, 10⁴ DI)")
    p.add_argument("--seed0", type=int, default=1)
    p.add_argument("--di-cells", type=int, default=400, help="ground-truth cells per axis")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--plot", type=Path, default=None, help="write the error profile (PNG)")
    p.add_argument("--json", type=Path, default=None, help="write every number (JSON)")
    p.add_argument(
        "--estimator",
        choices=("cme", "additive"),
        default="cme",
        help="cme: the library defaults; additive: AdditiveNoiseModel + solve_additive",
    )
    p.add_argument("--paper-comparison", action="store_true")
    p.add_argument("--noise-sd", type=float, default=0.4, help="--paper-comparison only")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    args = p.parse_args(argv)
    with threadpool_limits(args.threads):
        if args.paper_comparison:
            paper_comparison(args.noise_sd, args.samples or 7000, args.seeds)
            return []
        t_all = time.perf_counter()
        rows = []
        for name in args.rows:
            case = make_case(name, args.samples)
            t = time.perf_counter()
            truth = ground_truth(case, args.di_cells)
            t_truth = time.perf_counter() - t
            k = args.di_datasets if (name == "di" and args.di_datasets) else args.datasets
            runs = [one_dataset(case, args.seed0 + i, args.estimator) for i in range(k)]
            row = summarise(case, truth, runs)
            row["estimator"] = args.estimator
            row["truth_s"] = t_truth
            rows.append(row)
            print(
                f"{name}: MAE {row['mae_mean']:.4f} ± {row['mae_sd']:.4f}, signed "
                f"{row['signed_mean']:+.4f}, {row['seconds_mean']:.1f} s per data set, "
                f"truth {t_truth:.1f} s",
                flush=True,
            )
        total = time.perf_counter() - t_all
    print()
    print(table(rows))
    print(f"\ncommit {commit()}, {args.threads} BLAS thread(s), {total:.0f} s in all")
    if args.plot is not None:
        plot(rows, args.plot)
    if args.json is not None:
        args.json.write_text(json.dumps({"commit": commit(), "seconds": total, "rows": rows}))
    return rows


if __name__ == "__main__":
    main()
