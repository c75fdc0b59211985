"""Measured coverage of the robust promise (issue: robustness that can be trusted).

For the TCL with a known noise law, draw K independent data sets; on each, fit
the embedding, calibrate the radius by the bootstrap (radii = "auto",
confidence 1 − δ), and solve with each ambiguity set.  For every (data set,
grid point in S) pair, compare the robust safety value with the *true* safety
probability of the policy it returned (exact grid DP of that policy).  Report
per method:

* coverage — the fraction of pairs where robust value <= true value of its policy
  (the robust promise; nominal is expected to fail it often),
* gap — the mean of (optimal true value − robust value): how conservative,
* value — the mean robust value (a method that always says 0 covers trivially),
* policy loss — mean (optimal true value − true value of the returned policy).

It also checks the radius itself: the exact distance between each data set's
embedding and the true one, ``‖ψ̂(x, a) − ψ(x, a)‖_H``
(:func:`kdrc.reference.groundtruth.embedding_error`, closed form for the Gaussian output
kernel and normal noise), at 200 states evenly spaced in S and both actions,
against that data set's bootstrap ε: how often the true law is in the ball.

The calibrated set (``calibrated``, docs/certificates.md) is measured in the same
setting: ``--methods nominal,calibrated --confidences 0.8,0.9,0.95,0.99`` adds one row
per confidence.  Coverage counts a pair as covered when robust <= true + 0.005
(the issue's tolerance; the column ``strict`` uses 1e-9), and ``robust/true`` is the
mean over data sets of mean_x robust / mean_x true.  ``--json`` writes the rows,
``--frontier`` draws the trust–tightness frontier (x: robust/true, y: coverage) from
one or more such JSON files.  ``--noise t3`` / ``laplace``: a heavy-tailed law with
the same standard deviation.  ``--methods imdp --imdp-cells 30,60,120`` measures
construction (b), the interval MDP on cells (:func:`kdrc.solve_imdp`), one row per
(confidence, cell count).

Cross-fitted certificates (issue 16, against the optimiser's curse): ``crossfit`` splits
each data set into two halves (seeded by ``--seed`` + the data set's index), chooses the
policy with the nominal DP on one half and certifies it with ``calibrated`` (each
confidence) on the other (:func:`kdrc.control.crossfit.evaluate_policy`, the policy's
robust value); ``crossfit-cal`` chooses it with ``calibrated`` on the first half.  The
truth is the exact value of that policy, as for the other methods.

Construction (c), the declared additive-noise model: ``additive`` fits
:class:`kdrc.AdditiveNoiseModel` to each data set and solves it nominally
(:func:`kdrc.solve_additive`); ``additive-cal`` certifies with ``Calibrated`` (each
confidence) on it: the mean's band by erosion, the Clopper–Pearson band on the pooled
residuals (1-D).  Both are fitted inside the timed solve.

Run:  .venv/bin/python benchmarks/coverage.py [--datasets 20] [--samples 1000]
      .venv/bin/python benchmarks/coverage.py --frontier out.png rows1.json rows2.json
      .venv/bin/python benchmarks/coverage.py --merge all.json part1.json part2.json
      .venv/bin/python benchmarks/coverage.py --combine one.json methods1.json methods2.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats
from threadpoolctl import threadpool_limits

import kdrc
from kdrc.ambiguity import AMBIGUITY_SETS
from kdrc.control.crossfit import evaluate_policy, split_folds
from kdrc.reference.groundtruth import embedding_error, grid_dp, grid_dp_nd


@dataclass(frozen=True)
class CrossFit:
    """Cross-fitted certificate: the policy chosen by ``choose`` on one half of the data
    (seeded split), its value certified by ``certify`` on the other half
    (:func:`kdrc.control.crossfit.evaluate_policy`)."""

    choose: object
    certify: object


@dataclass(frozen=True)
class Additive:
    """The declared additive-noise model (:class:`kdrc.AdditiveNoiseModel`, fitted with the
    problem's actions) solved by :func:`kdrc.solve_additive`: nominal (``spec`` None) or
    construction (c) (``spec`` a ``Calibrated``)."""

    spec: object = None


def noise_law(kind: str, sd: float):
    """The TCL's noise: normal, Student-t (ν = 3) or Laplace, all with standard deviation sd."""
    if kind == "normal":
        return stats.norm(0.0, sd)
    if kind == "t3":
        return stats.t(3, 0.0, sd / np.sqrt(3.0))
    if kind == "laplace":
        return stats.laplace(0.0, sd / np.sqrt(2.0))
    raise SystemExit(f"unknown --noise {kind!r}; expected normal, t3 or laplace")


def frontier(paths: list[str], out: str) -> None:
    """The trust–tightness frontier from the JSON rows of earlier runs: one point per
    (method, confidence), x the mean robust/true ratio, y the coverage; colour: the
    run's setting, marker: the method, the calibrated points labelled by confidence.
    The right panel zooms on coverage near 1 and tightness above 0.6, where the useful
    certificates sit (the looser ones and the MMD sets at 0 are on the left)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1, 1.3]})
    markers = {
        "nominal": "o",
        "mmd-ball": "s",
        "mmd-support": "D",
        "moment": "^",
        "calibrated": "*",
        "imdp": "P",
        "crossfit": "h",
        "crossfit-cal": "X",
        "additive": "v",
        "additive-cal": "p",
    }
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    seen: set[str] = set()
    for n, path in enumerate(paths):
        doc = json.loads(Path(path).read_text())
        colour = colours[n % len(colours)]
        for ax in axes:
            ax.plot([], [], color=colour, lw=6, label=doc["label"]) if ax is axes[0] else None
        for i, row in enumerate(doc["rows"]):
            base = row["method"].split(" ")[0].split("@")[0]
            mk = markers.get(base, "x")
            for ax in axes:
                ax.scatter(
                    row["ratio"],
                    row["coverage"],
                    marker=mk,
                    color=colour,
                    s=90 if mk == "*" else 40,
                    zorder=3,
                )
            if "@" in row["method"] and base != "imdp":  # imdp: one per cell count too
                axes[1].annotate(
                    row["method"].split("@")[1],
                    (row["ratio"], row["coverage"]),
                    fontsize=7,
                    xytext=(4, -9 if i % 2 else 4),
                    textcoords="offset points",
                    color=colour,
                )
            seen.add(base)
    for base in sorted(seen):
        axes[1].scatter([], [], marker=markers.get(base, "x"), color="k", label=base)
    for ax in axes:
        ax.axhline(0.95, color="grey", lw=0.6, ls="--")
        ax.set_xlabel("tightness: mean robust / true value of the returned policy")
    axes[0].set_xlim(-0.02, 1.08)
    axes[0].set_ylim(-0.02, 1.04)
    axes[0].set_ylabel("coverage: share of (data set, x) with robust <= true + 0.005")
    axes[0].set_title("all methods")
    axes[1].set_xlim(0.6, 1.0)  # where the useful certificates crowd (the rest: left)
    axes[1].set_ylim(0.94, 1.004)
    axes[1].set_title("zoom: coverage >= 0.94, tightness >= 0.6 (labels: confidence)")
    axes[0].legend(fontsize=7, loc="lower left", title="setting (colour)", title_fontsize=7)
    axes[1].legend(fontsize=7, loc="lower left", title="method (marker)", title_fontsize=7)
    fig.suptitle("Trust–tightness frontier, TCL, 18 stages")
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    print(f"wrote {out}")


def merge(paths: list[str], out: str, label: str) -> None:
    """One JSON from runs of the same setting on disjoint data sets (``--seed``): every
    figure is a mean over data sets (or over pairs, the same number per data set), so
    the merged row is the mean weighted by each run's data sets."""
    docs = [json.loads(Path(p).read_text()) for p in paths]
    merged = []
    for row in docs[0]["rows"]:
        parts = [r for d in docs for r in d["rows"] if r["method"] == row["method"]]
        k = np.array([r["datasets"] for r in parts], dtype=float)
        new = {"method": row["method"], "datasets": int(k.sum())}
        for key in ("coverage", "strict", "ratio", "value", "loss", "seconds", "truth_seconds"):
            if all(key in r for r in parts):
                new[key] = float(np.dot(k, [r[key] for r in parts]) / k.sum())
        if all("ratios" in r for r in parts):
            new["ratios"] = [x for r in parts for x in r["ratios"]]
        merged.append(new)
    doc = dict(label=label or docs[0]["label"], merged=paths, rows=merged)
    Path(out).write_text(json.dumps(doc, indent=1))
    for r in merged:
        print(
            f"| {r['method']} | {r['datasets']} | {r['coverage']:.3f} | {r['strict']:.3f} | "
            f"{r['ratio']:.3f} | {r['value']:.3f} | {r['loss']:.4f} | {r['seconds']:.1f} |"
        )


def combine(paths: list[str], out: str, label: str) -> None:
    """One JSON from runs of the same setting with *different* methods (on the same data
    sets): the rows of all of them, a method's first occurrence kept (the frontier then
    draws them in one colour)."""
    docs = [json.loads(Path(p).read_text()) for p in paths]
    rows, seen = [], set()
    for d in docs:
        for r in d["rows"]:
            if r["method"] not in seen:
                seen.add(r["method"])
                rows.append(r)
    doc = dict(label=label or docs[0]["label"], combined=paths, rows=rows)
    Path(out).write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}: {len(rows)} rows ({', '.join(r['method'] for r in rows)})")


def methods(
    confidence: float,
    replicates: int,
    seed: int,
    support_grid: int = 0,
    system=None,
    confidences: tuple[float, ...] = (),
    imdp_cells: tuple[int, ...] = (30,),
) -> dict[str, object]:
    """The ambiguity sets compared; each MMD one at the bootstrap radius.

    ``support_grid > 0`` puts the mmd-support distributions on that many evenly
    spaced temperatures in [18, 23] instead of the data's next states.  The
    moment set is built from the data (CME-weighted moments) and, as
    ``moment-system``, from the known ``system`` (the paper's comparison: it
    is told the true noise law, which a data-driven method is not).
    """
    out: dict[str, object] = {"nominal": kdrc.Nominal()}
    for c in confidences or (confidence,):
        out[f"calibrated@{c}"] = kdrc.Calibrated(confidence=c)
    for c in confidences or (confidence,):
        out[f"crossfit@{c}"] = CrossFit(kdrc.Nominal(), kdrc.Calibrated(confidence=c))
        out[f"crossfit-cal@{c}"] = CrossFit(
            kdrc.Calibrated(confidence=c), kdrc.Calibrated(confidence=c)
        )
    out["additive"] = Additive()
    for c in confidences or (confidence,):
        out[f"additive-cal@{c}"] = Additive(kdrc.Calibrated(confidence=c))
    for c in confidences or (confidence,):
        for cells in imdp_cells:
            out[f"imdp@{c} ({cells} cells)"] = kdrc.IntervalMDP(confidence=c, cells=cells)
    # the MMD sets at the bootstrap radius of each confidence (the frontier's points);
    # a single confidence keeps the plain names of earlier runs
    levels = confidences or (confidence,)
    for c in levels:
        tag = f"@{c}" if confidences else ""
        common = dict(radii="auto", confidence=c, replicates=replicates, seed=seed)
        out[f"mmd-ball{tag}"] = kdrc.MMDBall(**common)
        if "mmd-support" in AMBIGUITY_SETS:
            support = None
            if support_grid > 0:
                support = np.linspace(18.0, 23.0, support_grid)[:, None]
            out[f"mmd-support{tag}"] = AMBIGUITY_SETS["mmd-support"](support=support, **common)
    if "moment" in AMBIGUITY_SETS:
        out["moment (b=0.1, c=1.5)"] = AMBIGUITY_SETS["moment"](b=0.1, c=1.5)
        if system is not None:
            out["moment-system (b=0.1, c=1.5, true noise law)"] = AMBIGUITY_SETS["moment"](
                b=0.1, c=1.5, source="system", system=system
            )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", type=int, default=20, help="K independent data sets")
    p.add_argument("--samples", type=int, default=1000, help="m transitions per data set")
    p.add_argument("--noise-sd", type=float, default=0.4)
    p.add_argument("--noise", default="normal", help="normal, t3 or laplace")
    p.add_argument(
        "--system",
        default="tcl",
        help="tcl, or double-integrator (2-D, S = [-1, 1]², 35 points in S, exact grid DP "
        "on min(cells, 150)² cells; the TCL-only options are ignored)",
    )
    p.add_argument(
        "--confidences", default="", help="comma list: one calibrated row per confidence"
    )
    p.add_argument("--json", default="", help="write the rows to this JSON file")
    p.add_argument("--label", default="", help="the rows' label in the frontier plot")
    p.add_argument("--frontier", default="", help="PNG: draw the frontier from JSON files")
    p.add_argument("--merge", default="", help="JSON: merge the input runs (disjoint seeds)")
    p.add_argument(
        "--combine",
        default="",
        help="JSON: the rows of input runs of one setting with different methods",
    )
    p.add_argument(
        "inputs",
        nargs="*",
        help="JSON files of earlier runs (with --frontier, --merge or --combine)",
    )
    p.add_argument("--horizon", type=int, default=18)
    p.add_argument("--confidence", type=float, default=0.95)
    p.add_argument("--replicates", type=int, default=50)
    p.add_argument("--cells", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--output-gamma",
        type=float,
        default=100.0,
        help="γ of the Gaussian output kernel (the RKHS that defines the MMD)",
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--support-grid",
        type=int,
        default=0,
        help="mmd-support on this many grid points in [18, 23] (0: the data's next states)",
    )
    p.add_argument(
        "--methods",
        default="nominal,mmd-ball,mmd-support,moment",
        help="comma list of: nominal, calibrated, imdp, mmd-ball, mmd-support, moment, "
        "moment-system, crossfit (policy by nominal on one half, certified by calibrated on "
        "the other), crossfit-cal (policy by calibrated on one half), additive (the "
        "additive-noise model, nominal), additive-cal (its construction (c))",
    )
    p.add_argument(
        "--imdp-cells",
        default="30",
        help="comma list: cells per axis of the interval MDP (imdp), one row per count",
    )
    args = p.parse_args()
    if args.frontier:
        frontier(args.inputs, args.frontier)
        return
    if args.merge:
        merge(args.inputs, args.merge, args.label)
        return
    if args.combine:
        combine(args.inputs, args.combine, args.label)
        return
    confidences = tuple(float(c) for c in args.confidences.split(",") if c)

    if args.system == "tcl":
        system = kdrc.TCL(noise=noise_law(args.noise, args.noise_sd))
        lo, hi = np.array([19.0]), np.array([22.0])
        grid = np.linspace(19.0, 22.0, 35)[:, None]  # every output point in S

        def exact(policy=None):
            return grid_dp(system, problem, 19.0, 22.0, cells=args.cells, policy=policy)

        def embedding(data):
            kernel = kdrc.StateActionKernel(kdrc.Gaussian(args.output_gamma), kdrc.Delta())
            return kdrc.ConditionalMeanEmbedding(kernel).fit(data)

    elif args.system == "double-integrator":
        system = kdrc.DoubleIntegrator()
        lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
        g = np.meshgrid(np.linspace(-0.9, 0.9, 7), np.linspace(-0.9, 0.9, 5), indexing="ij")
        grid = np.column_stack([c.ravel() for c in g])  # 35 points in S
        cells = min(args.cells, 150)

        def exact(policy=None):
            return grid_dp_nd(system, problem, lo, hi, cells=(cells, cells), policy=policy)

        def embedding(data):
            return kdrc.ConditionalMeanEmbedding().fit(data)

    else:
        raise SystemExit(f"unknown --system {args.system!r}")
    problem = kdrc.SafetyProblem(
        horizon=args.horizon, actions=system.actions, safe_set=kdrc.Box(tuple(lo), tuple(hi))
    )
    inside = problem.safe_set.contains(grid)
    xs = grid[inside]
    t0 = time.perf_counter()
    with threadpool_limits(args.threads):
        best = exact()
        optimum = best.value(xs)
        # the states the exact DP asks the policy about at every stage: its cell centres
        cells_x = best.points if args.system == "double-integrator" else best.centres[:, None]
        rows: dict[str, list] = {}
        seconds: dict[str, float] = {}
        truth_s: dict[str, float] = {}
        radii = []
        true_err = []  # per data set: (200, 2) exact embedding errors in S
        probe = np.linspace(19.0, 22.0, 200)[:, None]
        for k in range(args.datasets):
            data = kdrc.sample_transitions(
                system, args.samples, lower=lo, upper=hi, seed=args.seed + 1000 + k
            )
            cme = embedding(data)
            if args.noise == "normal" and args.system == "tcl":  # the closed form: normal noise
                true_err.append(embedding_error(cme, system, probe, problem.action_array))
            chosen = methods(
                args.confidence,
                args.replicates,
                args.seed + k,
                args.support_grid,
                system,
                confidences,
                tuple(int(c) for c in args.imdp_cells.split(",") if c),
            )
            wanted = args.methods.split(",")
            chosen = {n: a for n, a in chosen.items() if n.split(" ")[0].split("@")[0] in wanted}
            halves = None  # one split per data set, shared by the cross-fitted methods
            if any(isinstance(a, CrossFit) for a in chosen.values()):
                split = split_folds(data.m, 2, seed=args.seed + k)
                halves = [embedding(data.subset(i)) for i in split]  # fitted untimed, as cme
            for name, amb in chosen.items():
                tm = time.perf_counter()
                if isinstance(amb, CrossFit):
                    res = kdrc.solve(problem, halves[0], amb.choose, points=grid)
                    cert = evaluate_policy(
                        problem, halves[1], res.policy_fn(), amb.certify, points=grid
                    )
                    robust = cert.values[0, 0][inside]
                elif isinstance(amb, kdrc.IntervalMDP):
                    res = kdrc.solve_imdp(problem, cme, amb, points=grid)
                    robust = res.values[0, 0][inside]
                elif isinstance(amb, Additive):
                    model = kdrc.AdditiveNoiseModel().fit(data, actions=problem.action_array)
                    res = kdrc.solve_additive(problem, model, amb.spec, points=grid)
                    robust = res.values[0, 0][inside]
                else:
                    res = kdrc.solve(problem, cme, amb, points=grid)
                    robust = res.values[0, 0][inside]
                seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - tm
                # the returned policy at the cell centres for every stage in one pass (one
                # query Gram and one set of weights, not one per stage): the same actions
                te = time.perf_counter()
                # (an interval MDP's or a grid's policy is a lookup on its cells already)
                lookup = isinstance(amb, kdrc.IntervalMDP | Additive)
                fn = res.policy_fn() if lookup else None
                truth = exact(fn or res.policy_fn(states=cells_x)).value(xs)
                truth_s[name] = truth_s.get(name, 0.0) + time.perf_counter() - te
                rows.setdefault(name, []).append((robust, truth))
                if getattr(res, "calibration", None) is not None and not radii[k:]:
                    radii.append(res.radii[0])
            done = summarise(rows, seconds, optimum, args, truth_s)
            print(
                f"data set {k + 1}/{args.datasets}: "
                + "; ".join(
                    f"{r['method']} cov {r['coverage']:.3f} ratio {r['ratio']:.3f}" for r in done
                ),
                flush=True,
            )
    elapsed = time.perf_counter() - t0

    print(
        f"{args.system}, noise "
        + (
            f"{args.noise} (sd {args.noise_sd})"
            if args.system == "tcl"
            else f"normal (sd {system.noise_sd})"
        )
        + f", horizon {args.horizon}, "
        f"m = {args.samples}, "
        f"K = {args.datasets} data sets, {int(inside.sum())} grid points in S, "
        f"confidence {args.confidence} ({args.replicates} bootstrap replicates); "
        + (f"mmd-support on {args.support_grid} grid points; " if args.support_grid else "")
        + (
            f"bootstrap radius ε: median {np.median(radii):.3f} (range {min(radii):.3f}–"
            f"{max(radii):.3f}); "
            if radii
            else ""
        )
        + f"{elapsed:.0f} s"
    )
    if radii and true_err:
        eps = np.asarray(radii)[:, None, None]
        err = np.stack(true_err)  # (K, 200, 2)
        print(
            f"true embedding error ‖ψ̂ − ψ‖ in S: median {np.median(err):.3f}, "
            f"max {err.max():.3f}; within the data set's ε at {np.mean(err <= eps):.3f} "
            f"of (data set, state, action) pairs; everywhere in S in "
            f"{int(np.sum(np.all(err <= eps, axis=(1, 2))))} of {len(radii)} data sets"
        )
    print()
    print(
        "| method | coverage | strict | mean robust / true | mean robust value "
        "| mean policy loss | solve s / data set |"
    )
    print("|---|---|---|---|---|---|---|")
    for row in summarise(rows, seconds, optimum, args, truth_s):
        print(
            f"| {row['method']} | {row['coverage']:.3f} | {row['strict']:.3f} | "
            f"{row['ratio']:.3f} | {row['value']:.3f} | {row['loss']:.4f} | "
            f"{row['seconds']:.1f} |"
        )


def summarise(rows, seconds, optimum, args, truth_s=None) -> list[dict]:
    """The table's rows (and, with ``--json``, the file: rewritten after every data set)."""
    out_rows = []
    for name, pairs in rows.items():
        robust = np.concatenate([r for r, _ in pairs])
        truth = np.concatenate([t for _, t in pairs])
        opt = np.tile(optimum, len(pairs))
        out_rows.append(
            dict(
                method=name,
                datasets=len(pairs),
                coverage=float(np.mean(robust <= truth + 0.005)),
                strict=float(np.mean(robust <= truth + 1e-9)),
                ratio=float(np.mean([r.mean() / t.mean() for r, t in pairs])),
                value=float(robust.mean()),
                loss=float(np.mean(opt - truth)),
                seconds=seconds[name] / len(pairs),
            )
        )
        out_rows[-1]["ratios"] = [float(r.mean() / t.mean()) for r, t in pairs]  # per data set
        if truth_s:  # the exact evaluation of the returned policy, per data set
            out_rows[-1]["truth_seconds"] = truth_s.get(name, 0.0) / len(pairs)
    if args.json:
        label = args.label or f"{args.noise}, m={args.samples}"
        doc = dict(label=label, args=vars(args), rows=out_rows)
        Path(args.json).write_text(json.dumps(doc, indent=1))
    return out_rows


if __name__ == "__main__":
    main()
