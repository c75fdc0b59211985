"""The TCL rows of issue 14: the information floor, the bandwidth/λ choice, the data size.

Three studies on the 1-D rows of ``benchmarks/accuracy.py`` (TCL, 18 transitions, the
same data sets: states uniform on [19, 22], actions uniform on {0, 1}, seeds
``--seed0, --seed0 + 1, ...``; the same exact ground truth, ``kdrc.grid_dp`` with 3000
cells; the error over the 21 output points in S of the 35 on [18, 23]):

``--oracle``
    The information floor.  Estimators that know the TCL's mean dynamics f(x, a)
    exactly and estimate only the noise law from the data set's m true residuals
    w_i = x_i⁺ − f(x_i, a_i) (pooled over the actions), solved by exact DP on the
    same grid: ``empirical`` (the residuals' empirical law, the nonparametric
    maximum-likelihood estimate), ``kde`` (that law smoothed by a Gaussian kernel of
    Silverman's bandwidth) and ``gauss`` (a normal law with the residuals' mean and
    standard deviation; the efficient estimate for the normal row).  Beside them the
    library defaults on the same data sets.

``--sweep``
    The embedding's length-scale factor f (length scale f × the states' std inside
    k_Y, Gaussian state kernel, delta action kernel, normalised weights) and λ (the
    scale-free "paper" convention, λ_eff = m λ) on a grid; MAE over S for each, beside
    what the leave-one-out selection of the library picks on the same data set.

``--size-study``
    MAE of the library defaults against m (TCL normal), a fitted power law, and the
    m for a target error; ``--plot`` draws it on log-log axes.

Run:  python benchmarks/accuracy_tcl.py --oracle [--rows tcl-normal ...] [--datasets 10]
      python benchmarks/accuracy_tcl.py --sweep --factors 0.16 0.32 0.64 --lambdas 1e-4 1e-3
      python benchmarks/accuracy_tcl.py --size-study --sizes 500 1000 2000 --plot out.png
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats
from threadpoolctl import threadpool_limits

import kdrc
from kdrc.embedding.additive import EmpiricalLaw  # the residuals' step CDF
from kdrc.embedding.selection import select_regularization

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy  # the sibling benchmark: rows, data, ground truth

TCL_ROWS = ("tcl-normal", "tcl-laplace", "tcl-t3")
CELLS = 3000


class TabulatedNoise:
    """A univariate noise law given by its CDF on a sorted table (linear in between).

    ``cdf`` and ``support`` are what ``kdrc.grid_dp`` integrates over its cells.
    """

    def __init__(self, t: np.ndarray, F: np.ndarray) -> None:
        self.t, self.F = np.asarray(t, dtype=float), np.asarray(F, dtype=float)

    def cdf(self, x):
        return np.interp(x, self.t, self.F, left=0.0, right=1.0)

    def support(self) -> tuple[float, float]:
        return float(self.t[0]), float(self.t[-1])


def kde_noise(w: np.ndarray) -> TabulatedNoise:
    """The residuals' law smoothed by a Gaussian kernel of Silverman's bandwidth."""
    w = np.asarray(w, dtype=float).ravel()
    iqr = np.subtract(*np.percentile(w, [75, 25]))
    h = 0.9 * min(w.std(ddof=1), iqr / 1.34) * w.size ** (-0.2)
    t = np.linspace(w.min() - 6 * h, w.max() + 6 * h, 8001)
    F = np.zeros_like(t)
    for chunk in np.array_split(w, max(1, w.size // 500)):
        F += stats.norm.cdf((t[:, None] - chunk[None, :]) / h).sum(axis=1)
    return TabulatedNoise(t, F / w.size)


def oracle_values(case: accuracy.Case, data: kdrc.Transitions, kind: str) -> np.ndarray:
    """Exact-DP value at the case's points for the known f and an estimated noise law."""
    w = (data.next_states - case.system.mean_next(data.states, data.actions))[:, 0]
    if kind == "empirical":
        noise = EmpiricalLaw(w)
    elif kind == "kde":
        noise = kde_noise(w)
    elif kind == "gauss":
        noise = stats.norm(w.mean(), w.std(ddof=1))
    else:
        raise ValueError(kind)
    system = kdrc.TCL(noise=noise)
    g = kdrc.grid_dp(system, case.problem, case.lower[0], case.upper[0], cells=CELLS)
    return np.asarray(g.value(case.points))


def errors(values: np.ndarray, truth: np.ndarray, inside: np.ndarray) -> tuple[float, float]:
    e = (values - truth)[inside]
    return float(np.abs(e).mean()), float(e.mean())


def describe(maes: list[float], signs: list[float]) -> dict:
    a, s = np.asarray(maes), np.asarray(signs)
    return {
        "mae_mean": float(a.mean()),
        "mae_sd": float(a.std(ddof=1)) if a.size > 1 else 0.0,
        "mae_min": float(a.min()),
        "mae_max": float(a.max()),
        "signed_mean": float(s.mean()),
        "signed_sd": float(s.std(ddof=1)) if s.size > 1 else 0.0,
        "per_dataset_mae": a.tolist(),
        "per_dataset_signed": s.tolist(),
    }


def fmt(d: dict) -> str:
    return (
        f"{d['mae_mean']:.4f} ± {d['mae_sd']:.4f} ({d['mae_min']:.4f}–{d['mae_max']:.4f}) | "
        f"{d['signed_mean']:+.4f} ± {d['signed_sd']:.4f}"
    )


def defaults_fit(case: accuracy.Case, data: kdrc.Transitions) -> tuple[np.ndarray, dict]:
    t0 = time.perf_counter()
    cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=case.problem.action_array)
    t1 = time.perf_counter()
    v = kdrc.solve(case.problem, cme, points=case.points).values[0, 0]
    t2 = time.perf_counter()
    sd = float(np.std(data.states[:, 0]))
    ls = cme.length_scales()["state"]["length_scale"][0]
    return v, {
        "factor": ls / sd,
        "lambda_paper": float(cme.lambda_eff_ / data.m),
        "fit_s": t1 - t0,
        "solve_s": t2 - t1,
    }


def run_oracle(args) -> dict:
    out = {}
    kinds = ("empirical", "kde", "gauss")
    for name in args.rows:
        case = accuracy.make_case(name, args.samples)
        truth = accuracy.ground_truth(case, 0)
        inside = case.problem.safe_set.contains(case.points)
        res: dict[str, tuple[list, list]] = {k: ([], []) for k in (*kinds, "defaults")}
        wsd = []
        for i in range(args.datasets):
            seed = args.seed0 + i
            data = kdrc.sample_transitions(
                case.system, case.samples, lower=case.lower, upper=case.upper, seed=seed
            )
            w = (data.next_states - case.system.mean_next(data.states, data.actions))[:, 0]
            wsd.append(float(w.std()))
            for k in kinds:
                m, s = errors(oracle_values(case, data, k), truth, inside)
                res[k][0].append(m)
                res[k][1].append(s)
            if not args.no_defaults:
                v, _ = defaults_fit(case, data)
                m, s = errors(v, truth, inside)
                res["defaults"][0].append(m)
                res["defaults"][1].append(s)
            print(
                f"{name} seed {seed}: residual sd {wsd[-1]:.4f}, "
                + ", ".join(f"{k} {res[k][0][-1]:.4f}" for k in res if res[k][0]),
                flush=True,
            )
        out[name] = {k: describe(*v) for k, v in res.items() if v[0]}
        out[name]["residual_sd"] = wsd
        out[name]["m"] = case.samples
    print("\n| row | m | estimator | MAE over S: mean ± sd (range) | signed: mean ± sd |")
    print("|---|---|---|---|---|")
    for name, r in out.items():
        for k in (*kinds, "defaults"):
            if k in r:
                print(f"| {name} | {r['m']} | {k} | {fmt(r[k])} |")
    return out


def sweep_values(
    case: accuracy.Case, data: kdrc.Transitions, factor: float, lam: float
) -> tuple[np.ndarray, float]:
    sd = float(np.std(data.states[:, 0]))
    kernel = kdrc.StateActionKernel(kdrc.Gaussian.from_length_scale(factor * sd), kdrc.Delta())
    t0 = time.perf_counter()
    cme = kdrc.ConditionalMeanEmbedding(
        kernel, regularization=lam, convention="paper", bandwidth=None
    ).fit(data, actions=case.problem.action_array)
    t1 = time.perf_counter()
    return kdrc.solve(case.problem, cme, points=case.points).values[0, 0], t1 - t0


def loo_lambda(data: kdrc.Transitions, factor: float) -> float:
    """The λ (paper convention) the library's leave-one-out picks for this factor alone."""
    sd = float(np.std(data.states[:, 0]))
    g = kdrc.Gaussian.from_length_scale(factor * sd)
    sel = select_regularization(data, kdrc.StateActionKernel(g, kdrc.Delta()), candidates=[g])
    return sel.lambda_paper


def run_sweep(args) -> dict:
    out = {}
    for name in args.rows:
        case = accuracy.make_case(name, args.samples)
        truth = accuracy.ground_truth(case, 0)
        inside = case.problem.safe_set.contains(case.points)
        grid = {(f, lam): ([], []) for f in args.factors for lam in (*args.lambdas, "loo")}
        loo_lams: dict[float, list[float]] = {f: [] for f in args.factors}
        loo = {"factor": [], "lambda_paper": [], "mae": [], "signed": []}
        for i in range(args.datasets):
            seed = args.seed0 + i
            data = kdrc.sample_transitions(
                case.system, case.samples, lower=case.lower, upper=case.upper, seed=seed
            )
            v, info = defaults_fit(case, data)
            m, s = errors(v, truth, inside)
            loo["factor"].append(info["factor"])
            loo["lambda_paper"].append(info["lambda_paper"])
            loo["mae"].append(m)
            loo["signed"].append(s)
            line = [f"LOO f {info['factor']:.3f} λ {info['lambda_paper']:.2e}: {m:.4f}"]
            for f, lam in grid:
                if lam == "loo":  # the LOO's λ for this factor alone
                    lam_used = loo_lambda(data, f)
                    loo_lams[f].append(lam_used)
                else:
                    lam_used = lam
                v, _ = sweep_values(case, data, f, lam_used)
                m, s = errors(v, truth, inside)
                grid[f, lam][0].append(m)
                grid[f, lam][1].append(s)
                line.append(f"({f}, {lam_used:.0e}) {m:.4f}")
            print(f"{name} seed {seed}: " + ", ".join(line), flush=True)
        out[name] = {
            "loo": loo,
            "loo_lambdas": {str(f): v for f, v in loo_lams.items()},
            "grid": [
                {"factor": f, "lambda_paper": lam, **describe(*grid[f, lam])} for f, lam in grid
            ],
        }
        print(f"\n{name}: LOO picks MAE {np.mean(loo['mae']):.4f}; factors {loo['factor']}")
        print("| f | λ (paper) | MAE over S: mean ± sd (range) | signed: mean ± sd |")
        print("|---|---|---|---|")
        for g in out[name]["grid"]:
            lam = g["lambda_paper"]
            if lam == "loo":
                lv = loo_lams[g["factor"]]
                lam = f"LOO ({min(lv):.0e}–{max(lv):.0e})"
            else:
                lam = f"{lam:.0e}"
            print(f"| {g['factor']} | {lam} | {fmt(g)} |")
    return out


def power_fit(ms: np.ndarray, maes: np.ndarray) -> tuple[float, float]:
    """Least squares of log MAE = log c + p log m: (c, p)."""
    p, logc = np.polyfit(np.log(ms), np.log(maes), 1)
    return float(np.exp(logc)), float(p)


def run_size_study(args) -> dict:
    case0 = accuracy.make_case("tcl-normal", None)
    truth = accuracy.ground_truth(case0, 0)
    inside = case0.problem.safe_set.contains(case0.points)
    rows = []
    for m in args.sizes:
        case = accuracy.make_case("tcl-normal", m)
        k = args.datasets if m < 20_000 else min(args.datasets, args.datasets_20k)
        maes, signs, oracle, secs = [], [], [], []
        for i in range(k):
            seed = args.seed0 + i
            data = kdrc.sample_transitions(
                case.system, m, lower=case.lower, upper=case.upper, seed=seed
            )
            v, info = defaults_fit(case, data)
            a, s = errors(v, truth, inside)
            maes.append(a)
            signs.append(s)
            secs.append(info["fit_s"] + info["solve_s"])
            if args.with_oracle:
                oracle.append(errors(oracle_values(case, data, "empirical"), truth, inside)[0])
            print(
                f"m {m} seed {seed}: MAE {a:.4f} signed {s:+.4f} f {info['factor']:.3f} "
                f"λ {info['lambda_paper']:.1e} ({secs[-1]:.1f} s)"
                + (f", empirical oracle {oracle[-1]:.4f}" if oracle else ""),
                flush=True,
            )
        row = {"m": m, "datasets": k, **describe(maes, signs), "seconds_mean": float(np.mean(secs))}
        if oracle:
            row["oracle_mae_mean"] = float(np.mean(oracle))
            row["oracle_per_dataset"] = oracle
        rows.append(row)
    ms = np.array([r["m"] for r in rows], dtype=float)
    maes = np.array([r["mae_mean"] for r in rows])
    c, p = power_fit(ms, maes)
    need = {str(t): float((t / c) ** (1.0 / p)) for t in (0.02, 0.01)}
    print("\n| m | data sets | MAE over S: mean ± sd (range) | signed: mean ± sd | oracle |")
    print("|---|---|---|---|---|")
    for r in rows:
        o = f"{r['oracle_mae_mean']:.4f}" if "oracle_mae_mean" in r else "—"
        print(f"| {r['m']} | {r['datasets']} | {fmt(r)} | {o} |")
    print(f"\nfit: MAE ≈ {c:.3g} · m^({p:.3f}); m needed for 0.02 / 0.01:", end=" ")
    print(f"{need['0.02']:.0f} / {need['0.01']:.0f}")
    out = {"rows": rows, "fit": {"c": c, "p": p}, "m_needed": need}
    if oracle := [r for r in rows if "oracle_mae_mean" in r]:
        co, po = power_fit(
            np.array([r["m"] for r in oracle], float),
            np.array([r["oracle_mae_mean"] for r in oracle]),
        )
        out["oracle_fit"] = {"c": co, "p": po}
        print(f"oracle fit: MAE ≈ {co:.3g} · m^({po:.3f})")
    if args.plot is not None:
        size_plot(out, args.plot)
    return out


def size_plot(out: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    rows = out["rows"]
    ms = np.array([r["m"] for r in rows], dtype=float)
    for r in rows:
        ax.scatter(
            [r["m"]] * len(r["per_dataset_mae"]), r["per_dataset_mae"], s=8, color="0.6", zorder=1
        )
    ax.errorbar(
        ms,
        [r["mae_mean"] for r in rows],
        yerr=[r["mae_sd"] for r in rows],
        marker="o",
        color="C0",
        capsize=3,
        label="library defaults (mean ± sd)",
        zorder=3,
    )
    mm = np.geomspace(ms.min(), ms.max(), 50)
    c, p = out["fit"]["c"], out["fit"]["p"]
    ax.plot(mm, c * mm**p, "--", color="C0", label=f"fit {c:.2g}·m^{p:.2f}")
    if "oracle_fit" in out:
        o = [r for r in rows if "oracle_mae_mean" in r]
        ax.plot(
            [r["m"] for r in o],
            [r["oracle_mae_mean"] for r in o],
            marker="s",
            color="C2",
            label="oracle: known f, empirical residuals",
        )
    for t in (0.02, 0.01):
        ax.axhline(t, color="k", lw=0.6, ls=":")
    ax.axhline(0.012, color="C3", lw=0.8, ls="-.", label="issue 14 target (0.012 at m = 7000)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("transitions m")
    ax.set_ylabel("MAE of the stage-0 safety value over S")
    ax.set_title("TCL, N(0, 0.4²), 18 transitions")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--oracle", action="store_true")
    mode.add_argument("--sweep", action="store_true")
    mode.add_argument("--size-study", action="store_true")
    p.add_argument("--rows", nargs="+", default=["tcl-normal"], choices=TCL_ROWS)
    p.add_argument("--datasets", type=int, default=10)
    p.add_argument("--datasets-20k", type=int, default=3, help="size study: data sets at 2·10⁴")
    p.add_argument("--samples", type=int, default=None, help="m (default 7000)")
    p.add_argument("--seed0", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-defaults", action="store_true", help="--oracle: skip the defaults")
    p.add_argument("--factors", type=float, nargs="+", default=[0.16, 0.32, 0.64, 1.28])
    p.add_argument("--lambdas", type=float, nargs="+", default=[1e-5, 1e-4, 1e-3, 1e-2])
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 5000, 10_000, 20_000])
    p.add_argument("--with-oracle", action="store_true", help="--size-study: add the oracle")
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    with threadpool_limits(args.threads):
        if args.oracle:
            out = run_oracle(args)
        elif args.sweep:
            out = run_sweep(args)
        else:
            out = run_size_study(args)
    total = time.perf_counter() - t0
    print(f"\ncommit {accuracy.commit()}, {args.threads} BLAS thread(s), {total:.0f} s in all")
    if args.json is not None:
        args.json.write_text(json.dumps({"commit": accuracy.commit(), "seconds": total, **out}))
    return out


if __name__ == "__main__":
    main()
