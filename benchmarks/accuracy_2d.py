"""Per-dimension length scales and the 2-D data-size study (issue 14), against exact truth.

Uses the rows, ground truth and summaries of ``benchmarks/accuracy.py`` (the same data
sets: seeds ``--seed0, --seed0 + 1, ...``, states uniform on the safe box) and compares
variants of the embedding on the *same* data sets in the same run:

* ``shared``: ``ConditionalMeanEmbedding(bandwidth="shared")``, one factor × the
  states' std for all dimensions (the selection before the per-dimension one);
* ``per-dimension``: ``bandwidth="per-dimension"`` (coordinate descent from the shared
  choice, jointly with λ, on the same leave-one-out error);
* ``auto``: the library default;
* ``fixed:F1,F2``: a Gaussian with length scales (F1, F2) × the states' std, λ by LOO
  (the oracle scan);
* ``…+ll``: that bandwidth with the local-linear boundary correction of
  :class:`LocalLinearCME` (a study, not a library feature).

For each row and variant: the MAE over S (mean ± sd over data sets, range), the mean
signed error, the largest error, the chosen length-scale factors and the fit + solve
seconds per data set (one BLAS thread); the ratio of a variant's fit + solve time to
the first variant's, data set by data set, in the same run.

``--sizes M1 M2 ...`` runs the data-size study instead (the DI row, every variant, each m
on ``--datasets`` data sets) and fits the rate ``MAE ∝ m^-r`` by least squares on the
log-log points; ``--plot`` draws it.  ``--profile`` draws the error profile against the
position (mean |error| over the velocities, per variant) and the mean signed-error maps.

``--truth-cache DIR`` keeps each row's ground truth (by row and cell count) in DIR.

Run:  python benchmarks/accuracy_2d.py [--rows di tcl-normal] [--variants shared per-dimension]
      [--datasets 10] [--di-cells 400] [--sizes 1000 2000 5000 10000 20000] [--plot F.png]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc
from kdrc.embedding.gram import QueryGram

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy import Case, commit, ground_truth, make_case, summarise

VARIANTS = ("shared", "per-dimension", "auto", "per-dimension+ll", "shared+ll")


@dataclass(eq=False)
class LocalLinearCME(kdrc.ConditionalMeanEmbedding):
    """The embedding with a local-linear boundary correction of its expectations.

    With the (normalised) weights β of the query (x, a), the estimate of E[f(X+) | x, a]
    becomes the intercept at x of the β-weighted least-squares fit of f(x_i⁺) on
    (1, x_i − x): ``s0 − cᵀ C⁻¹ (m1 − x)`` with ``m1 = Σ β_i x_i``, ``C = Σ β_i x_i x_iᵀ −
    m1 m1ᵀ``, ``s0 = Σ β_i f_i``, ``c = Σ β_i x_i f_i − m1 s0``.  Inside the data the
    weights are balanced about x (``m1 ≈ x``) and it changes little; where the data are
    one-sided (the edges of the data box) it removes the first-order smoothing bias.  The
    moments ``m1, C`` are computed once per query Gram; each stage costs d more value
    columns in the same product.  The result is clipped to the range of the values.
    """

    def expect(self, values, states=None, actions=None, *, gram=None):
        V = np.asarray(values, dtype=float)
        squeeze = V.ndim == 1
        V = V.reshape(V.shape[0], -1)
        if gram is None:
            gram = self.query_gram(states)
        qg = gram if isinstance(gram, QueryGram) else QueryGram(np.asarray(gram), states=states)
        acts = np.asarray(actions, dtype=float).reshape(-1, self.transitions_.action_dim)
        X = self.transitions_.states
        m, d = X.shape
        R = V.shape[1]
        key = ("local-linear", acts.tobytes())
        if key not in qg.cache:
            XX = (X[:, :, None] * X[:, None, :]).reshape(m, d * d)
            mom = super().expect(np.hstack([X, XX]), gram=qg, actions=acts)
            m1 = mom[..., :d]
            C = mom[..., d:].reshape(*m1.shape, d) - m1[..., :, None] * m1[..., None, :]
            scale = np.maximum(np.trace(C, axis1=-2, axis2=-1) / d, 1e-300)
            C = C + 1e-8 * scale[..., None, None] * np.eye(d)
            Q = np.asarray(qg.states, dtype=float)
            qg.cache[key] = (m1, np.linalg.solve(C, (m1 - Q[:, None, :])[..., None])[..., 0])
        m1, u = qg.cache[key]
        VX = (V[:, :, None] * X[:, None, :]).reshape(m, R * d)
        out = super().expect(np.hstack([V, VX]), gram=qg, actions=acts)
        s0 = out[..., :R]
        c = out[..., R:].reshape(*s0.shape, d) - m1[..., None, :] * s0[..., None]
        est = s0 - np.einsum("nmrd,nmd->nmr", c, u)
        est = np.clip(est, V.min(axis=0), V.max(axis=0))
        return est[..., 0] if squeeze else est


def cached_truth(case: Case, cells: int, cache: Path | None) -> tuple[np.ndarray, float]:
    """The row's ground truth at its output points (from ``cache`` when there); seconds."""
    path = None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        tag = f"{cells}" if case.system.state_dim > 1 else "3000"
        path = cache / f"truth_{case.name}_{tag}.npy"
        if path.exists():
            return np.load(path), 0.0
    t = time.perf_counter()
    truth = ground_truth(case, cells)
    secs = time.perf_counter() - t
    if path is not None:
        np.save(path, truth)
    return truth, secs


#: The DP's query-Gram cache (``kdrc.solve(max_cache_bytes=...)``); ``--max-cache-gb``.
SOLVE_OPTIONS: dict = {}


def one_dataset(case: Case, seed: int, variant: str) -> dict:
    """Fit one variant to one fresh data set and solve: values, timings, chosen scales."""
    data = kdrc.sample_transitions(
        case.system, case.samples, lower=case.lower, upper=case.upper, seed=seed
    )
    t0 = time.perf_counter()
    bandwidth, _, corr = variant.partition("+")
    cls = LocalLinearCME if corr == "ll" else kdrc.ConditionalMeanEmbedding
    if bandwidth.startswith("fixed:"):
        sd = np.std(data.states, axis=0)
        f = np.asarray([float(x) for x in bandwidth[6:].split(",")])
        state = kdrc.Gaussian.from_length_scale(tuple((f * sd).tolist()))
        kernel = kdrc.StateActionKernel(state, kdrc.AutoAction())
        cme = cls(kernel, bandwidth="fixed")
    else:
        cme = cls(bandwidth=bandwidth)
    cme.fit(data, actions=case.problem.action_array)
    t1 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kdrc.KdrcSupportWarning)  # small m: counted below
        res = kdrc.solve(case.problem, cme, points=case.points, **SOLVE_OPTIONS)
    t2 = time.perf_counter()
    ls = res.metadata["length_scales"]["state"]
    return {
        "seed": seed,
        "values": res.values[0, 0],
        "fit_s": t1 - t0,
        "solve_s": t2 - t1,
        "lambda": float(cme.regularization_),
        "state_kernel": repr(cme.kernel_.state),
        "factors": ls.get("factors"),
        "length_scale": ls["length_scale"],
        "evaluations": cme.selection_.dimension_evaluations if cme.selection_ else 0,
        "rank": cme.rank_,
    }


def run_row(case: Case, truth: np.ndarray, variants: list[str], seeds: list[int]) -> list[dict]:
    """Every variant on every data set (data set by data set, so timings are paired)."""
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    for seed in seeds:
        for v in variants:
            runs[v].append(one_dataset(case, seed, v))
    out = []
    base = np.array([r["fit_s"] + r["solve_s"] for r in runs[variants[0]]])
    for v in variants:
        row = summarise(case, truth, runs[v])
        secs = np.array([r["fit_s"] + r["solve_s"] for r in runs[v]])
        row.update(
            variant=v,
            factors=[r["factors"] for r in runs[v]],
            length_scales=[r["length_scale"] for r in runs[v]],
            evaluations=[r["evaluations"] for r in runs[v]],
            ranks=[r["rank"] for r in runs[v]],
            time_ratio=float(np.mean(secs / base)),
            time_ratio_range=[float(np.min(secs / base)), float(np.max(secs / base))],
            values=[np.asarray(r["values"]).tolist() for r in runs[v]],
            per_point_abs=np.abs(
                np.stack([r["values"] for r in runs[v]]) - truth[None, :]
            ).tolist(),
        )
        out.append(row)
    return out


def table(rows: list[dict]) -> str:
    lines = [
        "| case | variant | m | data sets | MAE over S (range) | signed error | max \\|err\\| "
        "| factors (first data set) | fit + solve s | time / first variant |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = r["factors"][0]
        fs = "—" if f is None else "(" + ", ".join(f"{x:.3g}" for x in f) + ")"
        lo, hi = r["time_ratio_range"]
        lines.append(
            f"| {r['row']} | {r['variant']} | {r['m']} | {r['datasets']} | "
            f"{r['mae_mean']:.4f} ± {r['mae_sd']:.4f} ({r['mae_min']:.4f}–{r['mae_max']:.4f}) | "
            f"{r['signed_mean']:+.4f} ± {r['signed_sd']:.4f} | {r['max_abs']:.3f} | {fs} | "
            f"{r['fit_s_mean']:.1f} + {r['solve_s_mean']:.1f} | {r['time_ratio']:.2f} "
            f"({lo:.2f}–{hi:.2f}) |"
        )
    return "\n".join(lines)


def rate(ms: np.ndarray, maes: np.ndarray) -> tuple[float, float]:
    """Least-squares fit of ``log MAE = c - r log m``: (r, c)."""
    A = np.stack([np.ones_like(ms), -np.log(ms)], axis=1)
    c, r = np.linalg.lstsq(A, np.log(maes), rcond=None)[0]
    return float(r), float(c)


def plot_sizes(study: list[dict], path: Path, target: float) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for v in dict.fromkeys(r["variant"] for r in study):
        rs = sorted((r for r in study if r["variant"] == v), key=lambda r: r["m"])
        ms = np.array([r["m"] for r in rs], dtype=float)
        per = [np.asarray(r["per_dataset_mae"]) for r in rs]
        mean = np.array([p.mean() for p in per])
        label = {"shared": "shared (the default: LOO)"}.get(v, v)
        if v.startswith("fixed:"):
            label = f"fixed factors ({v[6:]}) × std, λ by LOO"
        (line,) = ax.plot(ms, mean, marker="o", label=label)
        for m, p in zip(ms, per, strict=True):
            ax.scatter(np.full(p.size, m), p, s=8, color=line.get_color(), alpha=0.4)
        r, c = rate(ms, mean)
        grid = np.geomspace(ms.min(), ms.max() * 4, 50)
        ax.plot(grid, np.exp(c) * grid**-r, ls=":", color=line.get_color(), label=f"∝ m^-{r:.2f}")
    ax.axhline(target, color="k", lw=0.8, ls="--", label=f"target {target}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("transitions m")
    ax.set_ylabel("MAE over S of the stage-0 safety value")
    ax.set_title("double integrator, 20 transitions: error against m")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def plot_profile(rows: list[dict], path: Path) -> None:
    """Mean |error| against the position (over the velocities in S), and signed maps."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    two_d = [r for r in rows if len(r["points"][0]) == 2]
    fig = Figure(figsize=(5.0 * (1 + len(two_d)), 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 1 + len(two_d), squeeze=False)[0]
    for i, r in enumerate(two_d):
        P = np.asarray(r["points"])
        n = math.isqrt(P.shape[0])
        inside = np.asarray(r["inside"]).reshape(n, n)
        a = np.where(inside, np.asarray(r["abs_error_mean"]).reshape(n, n), np.nan)
        x = P[:, 0].reshape(n, n)[:, 0]
        keep = inside.any(axis=1)
        axes[0].plot(x[keep], np.nanmean(a[keep], axis=1), marker=".", label=r["variant"])
        e = np.where(inside, np.asarray(r["error_mean"]).reshape(n, n), np.nan)
        lim = float(np.nanmax(np.abs(e)))
        im = axes[1 + i].pcolormesh(
            P[:, 0].reshape(n, n),
            P[:, 1].reshape(n, n),
            e,
            cmap="RdBu_r",
            vmin=-lim,
            vmax=lim,
            shading="nearest",
        )
        fig.colorbar(im, ax=axes[1 + i], label="kdrc − truth, mean over data sets")
        axes[1 + i].set_xlabel("position")
        axes[1 + i].set_ylabel("velocity")
        axes[1 + i].set_title(f"{r['variant']}: signed error (MAE {r['mae_mean']:.4f})")
    axes[0].set_xlabel("position")
    axes[0].set_ylabel("mean |error| over the velocities in S")
    axes[0].set_title("double integrator: error against the position")
    axes[0].legend(fontsize=8)
    fig.savefig(path, dpi=110)


def selection_cost(samples: int, repeats: int) -> list[dict]:
    """Seconds and kernels scored by the shared and the per-dimension selection, in 1-D
    (TCL), 2-D (the DI) and 4-D (CWH), on the same data, alternating, best of ``repeats``."""
    from scipy import stats

    from kdrc.embedding.selection import (
        bandwidth_candidates,
        default_state_kernel,
        select_per_dimension,
        select_regularization,
    )

    cases = [
        ("TCL (1-D)", kdrc.TCL(noise=stats.norm(0.0, 0.4)), [19.0], [22.0]),
        ("double integrator (2-D)", make_case("di", None).system, [-1.0, -1.0], [1.0, 1.0]),
        ("CWH (4-D)", kdrc.CWH(), [-20.0, -20.0, -0.2, -0.2], [20.0, 20.0, 0.2, 0.2]),
    ]
    out = []
    for label, system, lo, hi in cases:
        data = kdrc.sample_transitions(system, samples, lower=lo, upper=hi, seed=1)
        k = kdrc.StateActionKernel(default_state_kernel(data.next_states), kdrc.Delta())
        cands = bandwidth_candidates(k.state, data.states)
        t_sh, t_pd = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            sel = select_regularization(data, k, candidates=cands)
            t1 = time.perf_counter()
            per = select_per_dimension(data, k, sel)
            t2 = time.perf_counter()
            t_sh.append(t1 - t0)
            t_pd.append(t2 - t1)
        out.append(
            {
                "case": label,
                "dim": data.state_dim,
                "shared_s": min(t_sh),
                "refine_s": min(t_pd),
                "evaluations": per.dimension_evaluations,
                "shared_factor": float(
                    np.sqrt(1 / (2 * np.atleast_1d(sel.state_kernel.gamma)[0]))
                    / np.std(data.states[:, 0])
                ),
                "factors": list(per.dimension_factors),
            }
        )
        r = out[-1]
        print(
            f"{label}: shared {r['shared_s']:.2f} s (6 kernels), per-dimension refinement "
            f"+{r['refine_s']:.2f} s ({r['evaluations']} kernels), ratio "
            f"{(r['shared_s'] + r['refine_s']) / r['shared_s']:.2f}, factors "
            f"{[round(f, 3) for f in r['factors']]}",
            flush=True,
        )
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=["di"])
    p.add_argument(
        "--variants",
        nargs="+",
        default=["shared", "per-dimension"],
        help=f"{', '.join(VARIANTS)}, or fixed:F1,F2 (factors × the states' std, λ by LOO)",
    )
    p.add_argument("--datasets", type=int, default=10)
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--seed0", type=int, default=1)
    p.add_argument("--di-cells", type=int, default=400)
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="data-size study (DI)")
    p.add_argument("--truth-cache", type=Path, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--plot", type=Path, default=None, help="data-size plot (with --sizes)")
    p.add_argument("--profile", type=Path, default=None, help="error profile plot")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--selection-cost", action="store_true", help="time the selections in 1, 2 and 4-D"
    )
    p.add_argument("--repeats", type=int, default=3, help="--selection-cost only")
    p.add_argument(
        "--max-cache-gb",
        type=float,
        default=None,
        help="kdrc.solve's max_cache_bytes (GiB): at m = 2·10⁴ the query Gram (3.3 GB) "
        "exceeds the default 1.5 GiB and is rebuilt at every stage",
    )
    args = p.parse_args(argv)
    if args.max_cache_gb is not None:
        SOLVE_OPTIONS["max_cache_bytes"] = int(args.max_cache_gb * 2**30)
    if args.selection_cost:
        with threadpool_limits(args.threads):
            return selection_cost(args.samples or 5000, args.repeats)
    seeds = [args.seed0 + i for i in range(args.datasets)]
    rows: list[dict] = []
    t_all = time.perf_counter()
    with threadpool_limits(args.threads):
        if args.sizes:
            case0 = make_case("di", None)
            truth, t_truth = cached_truth(case0, args.di_cells, args.truth_cache)
            print(f"truth ({args.di_cells} cells) {t_truth:.1f} s", flush=True)
            for m in args.sizes:
                case = make_case("di", m)
                for r in run_row(case, truth, args.variants, seeds):
                    rows.append(r)
                    print(
                        f"m {m} {r['variant']}: MAE {r['mae_mean']:.4f} ± {r['mae_sd']:.4f} "
                        f"{[round(x, 4) for x in r['per_dataset_mae']]}, "
                        f"{r['seconds_mean']:.1f} s",
                        flush=True,
                    )
        else:
            for name in args.rows:
                case = make_case(name, args.samples)
                truth, t_truth = cached_truth(case, args.di_cells, args.truth_cache)
                for r in run_row(case, truth, args.variants, seeds):
                    r["truth_s"] = t_truth
                    rows.append(r)
                    print(
                        f"{name} {r['variant']}: MAE {r['mae_mean']:.4f} ± {r['mae_sd']:.4f}, "
                        f"signed {r['signed_mean']:+.4f}, {r['seconds_mean']:.1f} s, "
                        f"time ratio {r['time_ratio']:.2f}",
                        flush=True,
                    )
    total = time.perf_counter() - t_all
    print()
    print(table(rows))
    if args.sizes:
        print("\n| variant | rate r (MAE ∝ m^-r) | m for MAE 0.02 (extrapolated) |")
        print("|---|---|---|")
        for v in args.variants:
            rs = sorted((r for r in rows if r["variant"] == v), key=lambda r: r["m"])
            ms = np.array([r["m"] for r in rs], dtype=float)
            r_, c = rate(ms, np.array([r["mae_mean"] for r in rs]))
            need = math.exp((c - math.log(0.02)) / r_) if r_ > 0 else math.inf
            print(f"| {v} | {r_:.2f} | {need:.0f} |")
        if args.plot is not None:
            plot_sizes(rows, args.plot, 0.02)
    elif args.profile is not None:
        plot_profile(rows, args.profile)
    print(f"\ncommit {commit()}, {args.threads} BLAS thread(s), {total:.0f} s in all")
    if args.json is not None:
        args.json.write_text(json.dumps({"commit": commit(), "seconds": total, "rows": rows}))
    return rows


if __name__ == "__main__":
    main()
