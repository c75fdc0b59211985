"""Cross-fitted ("double") DP against the ordinary fit, on the rows of benchmarks/accuracy.py.

For each fresh data set (seeds ``--seed0, --seed0 + 1, ...``; the same data as
``benchmarks/accuracy.py``): the library defaults fitted to all the data and
``kdrc.solve`` (the ordinary nominal value), and
:func:`kdrc.control.crossfit.solve_crossfit` on the same data (two folds, split with the
data set's seed; each fold's embedding with the same defaults, selection run per fold),
and the same with ``rule="mean"`` (``crossfit-mean``: the best of the two folds' mean
Q-values, no cross: the control that tells the max's bias from the halved data).
Per method, over the output points in S: the MAE and the mean signed error against the
exact optimal value (``kdrc.grid_dp``, 3000 cells), and the policy loss: the exact optimal
value minus the exact value of the returned policy (``kdrc.grid_dp(policy=...)`` on
``--cells`` cells, the optimum on the same cells), mean over the points in S (and its
largest).  Also "not above": the share of the points in S where the estimate is not above
the exact value of its own policy (+ 1e-9).  Timings are fit + solve per data set (ratios
within the run only).

Run:  python benchmarks/crossfit.py [--rows tcl-normal tcl-laplace tcl-t3] [--datasets 10]
      [--samples 7000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc
from accuracy import ground_truth, make_case
from kdrc.control.crossfit import solve_crossfit

METHODS = ("ordinary", "crossfit", "crossfit-mean")


def one(case, seed: int, folds: int, cells: int, methods: tuple[str, ...]) -> dict:
    data = kdrc.sample_transitions(
        case.system, case.samples, lower=case.lower, upper=case.upper, seed=seed
    )
    out = {}
    t0 = time.perf_counter()
    cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=case.problem.action_array)
    res = kdrc.solve(case.problem, cme, points=case.points)
    t1 = time.perf_counter()
    cf = solve_crossfit(case.problem, data, folds=folds, seed=seed, points=case.points)
    t2 = time.perf_counter()
    runs = [("ordinary", res, t1 - t0), ("crossfit", cf, t2 - t1)]
    if "crossfit-mean" in methods:
        mean = solve_crossfit(
            case.problem, data, folds=folds, seed=seed, points=case.points, rule="mean"
        )
        runs.append(("crossfit-mean", mean, time.perf_counter() - t2))
    for name, r, secs in runs:
        ev = kdrc.grid_dp(
            case.system,
            case.problem,
            case.lower[0],
            case.upper[0],
            cells=cells,
            policy=r.policy_fn(),
        ).value(case.points)
        out[name] = {"values": r.values[0, 0], "policy_truth": ev, "seconds": secs}
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=["tcl-normal", "tcl-laplace", "tcl-t3"])
    p.add_argument("--datasets", type=int, default=10)
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--seed0", type=int, default=1)
    p.add_argument("--folds", type=int, default=2)
    p.add_argument("--cells", type=int, default=2000, help="policy-evaluation cells")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--no-mean", action="store_true", help="skip the 'mean' rule (the control)")
    args = p.parse_args(argv)
    methods = METHODS[:2] if args.no_mean else METHODS
    t_all = time.perf_counter()
    rows = []
    with threadpool_limits(1):
        for name in args.rows:
            case = make_case(name, args.samples)
            if case.system.state_dim != 1:
                raise SystemExit("only the 1-D (TCL) rows: the policy loss needs kdrc.grid_dp")
            inside = case.problem.safe_set.contains(case.points)
            truth = ground_truth(case, 0)
            opt = kdrc.grid_dp(
                case.system, case.problem, case.lower[0], case.upper[0], cells=args.cells
            ).value(case.points)
            per = {k: [] for k in methods}
            for i in range(args.datasets):
                seed = args.seed0 + i
                r = one(case, seed, args.folds, args.cells, methods)
                msg = []
                for k in methods:
                    v, ev = r[k]["values"], r[k]["policy_truth"]
                    e = (v - truth)[inside]
                    loss = (opt - ev)[inside]
                    per[k].append(
                        {
                            "seed": seed,
                            "mae": float(np.abs(e).mean()),
                            "signed": float(e.mean()),
                            "loss": float(loss.mean()),
                            "loss_max": float(loss.max()),
                            "not_above": float(np.mean(v[inside] <= ev[inside] + 1e-9)),
                            "seconds": r[k]["seconds"],
                            "values": v.tolist(),
                        }
                    )
                    q = per[k][-1]
                    msg.append(
                        f"{k} MAE {q['mae']:.4f} signed {q['signed']:+.4f} loss {q['loss']:.4f} "
                        f"not-above {q['not_above']:.2f} {q['seconds']:.1f} s"
                    )
                print(f"{name} seed {seed}: " + "; ".join(msg), flush=True)
                if args.json is not None:  # every data set so far, in case the run is stopped
                    partial = {"args": vars(args) | {"json": str(args.json)}, "rows": rows}
                    partial["partial"] = {"row": name, "per": per, "truth": truth.tolist()}
                    args.json.write_text(json.dumps(partial))
            summary = {"row": name, "label": case.label, "m": case.samples}
            for k in methods:
                a = {f: np.array([q[f] for q in per[k]]) for f in per[k][0] if f != "values"}
                summary[k] = {
                    "mae": float(a["mae"].mean()),
                    "mae_sd": float(a["mae"].std(ddof=1)),
                    "signed": float(a["signed"].mean()),
                    "signed_sd": float(a["signed"].std(ddof=1)),
                    "loss": float(a["loss"].mean()),
                    "loss_max": float(a["loss_max"].max()),
                    "not_above": float(a["not_above"].mean()),
                    "seconds": float(a["seconds"].mean()),
                    "per_dataset": per[k],
                }
            d = np.array(
                [
                    np.mean((np.array(c["values"]) - np.array(o["values"]))[inside])
                    for c, o in zip(per["crossfit"], per["ordinary"], strict=True)
                ]
            )
            summary["crossfit_minus_ordinary"] = {"mean": float(d.mean()), "sd": float(d.std())}
            rows.append(summary)
    print()
    print(
        "| case | method | data sets | MAE over S (± sd) | signed error (± sd) | policy loss "
        "(max) | not above | fit + solve s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for s in rows:
        for k in [k for k in METHODS if k in s]:
            q = s[k]
            print(
                f"| {s['label']}, m = {s['m']} | {k} | {args.datasets} | {q['mae']:.4f} ± "
                f"{q['mae_sd']:.4f} | {q['signed']:+.4f} ± {q['signed_sd']:.4f} | "
                f"{q['loss']:.4f} ({q['loss_max']:.3f}) | {q['not_above']:.2f} | "
                f"{q['seconds']:.1f} |"
            )
        c = s["crossfit_minus_ordinary"]
        print(f"|  | crossfit − ordinary, mean over S | | {c['mean']:+.4f} ± {c['sd']:.4f} |")
    print(f"\n{time.perf_counter() - t_all:.0f} s in all, 1 BLAS thread")
    if args.json is not None:
        args.json.write_text(
            json.dumps({"args": vars(args) | {"json": str(args.json)}, "rows": rows})
        )


if __name__ == "__main__":
    main()
