"""Benchmark of the exact scalar moment-set solver (Yang 2018) on the paper's DP.

Workload: the ``moment`` method of ``kdrc reproduce tcl`` — TCL, m = 7000
transitions (seed 0), 18 transitions, ``Moment(b=0.1, c=1.5, source="system",
system="tcl")`` with the library-default embedding, values at the m next
states and 35 grid points: 2 × (m + 35) worst cases per stage, about 253 000
in all.  Its problem document (``kdrc.experiments.tcl.tcl_methods``) is parsed and solved
through the library's normal path (``Config.build_*`` and ``kdrc.control.dp.solve``,
as ``kdrc.pipeline.solve_config`` does; the embedding fit is timed apart).
Every call of the worst case is observed (inputs, output, seconds).

Baseline, measured in the same run: the previous solver (HiGHS, block column
generation: ``batch="block"``) on a random subset of the queries of a few of
the recorded calls.  Printed: the DP time, the time per worst case of both
solvers and their ratio, the largest |difference| of the values, and the
largest certified gap (value of the returned feasible distribution minus the
dual bound, relative to the range of v) over the recorded calls.  With
``--warm`` the recorded calls are replayed with one ``MomentWarmStart`` per
action (what the DP gains when its binding passes one from stage to stage).

Run:  .venv/bin/python benchmarks/bench_moment.py [--samples 7000] [--threads 2]
      [--baseline-calls 4] [--baseline-queries 48] [--warm]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc.ambiguity.moment as ambiguity_module
from _tcl_workload import tcl_workload  # benchmarks/, on sys.path when run as a script
from kdrc.control.dp import solve
from kdrc.solvers import _moment_1d


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--baseline-calls", type=int, default=4, help="recorded calls re-solved")
    p.add_argument("--baseline-queries", type=int, default=48, help="queries per such call")
    p.add_argument("--warm", action="store_true", help="also replay with MomentWarmStart")
    args = p.parse_args()

    calls: list[dict] = []
    original = ambiguity_module.moment_worst_case

    def observed(v, Z, mean, cov, b, c, **kw):
        t0 = time.perf_counter()
        out = original(v, Z, mean, cov, b, c, **kw)
        calls.append(
            dict(
                seconds=time.perf_counter() - t0,
                v=np.array(v),
                Z=Z,
                mean=np.array(mean),
                cov=np.array(cov),
                b=b,
                c=c,
                kw=kw,
                out=np.array(out),
            )
        )
        return out

    with threadpool_limits(args.threads), tempfile.TemporaryDirectory() as tmp:
        problem, amb, points, cme, fit_s = tcl_workload(
            args.samples,
            args.seed,
            "moment",
            Path(tmp),
            embedding=lambda e: {**e, "seed": args.seed},
        )
        ambiguity_module.moment_worst_case = observed
        try:
            t0 = time.perf_counter()
            res = solve(problem, cme, amb, points=points)
            dp_s = time.perf_counter() - t0
        finally:
            ambiguity_module.moment_worst_case = original
        n_q = sum(cl["mean"].shape[0] for cl in calls)
        wc_s = sum(cl["seconds"] for cl in calls)
        new_per_q = wc_s / n_q

        # certified gaps of every recorded call (the solver's own dual bounds)
        max_gap = 0.0
        for cl in calls:
            sense = cl["kw"].get("sense", "inf")
            vs = cl["v"] if sense == "inf" else -cl["v"]
            vals, _, _, _, _, bound = _moment_1d._lp_1d(
                vs,
                cl["Z"][:, 0],
                cl["mean"][:, 0],
                cl["cov"].reshape(-1),
                cl["b"],
                cl["c"],
                "restore",
                1e-9,
                None,
            )
            scale = max(float(np.ptp(vs)), 1e-300)
            max_gap = max(max_gap, float(np.max(np.abs(vals - bound))) / scale)

        # baseline: the previous solver on a subset of the queries of a few calls
        rng = np.random.default_rng(0)
        pick = np.unique(np.linspace(0, len(calls) - 1, args.baseline_calls).round().astype(int))
        old_s, old_n, max_diff = 0.0, 0, 0.0
        for k in pick:
            cl = calls[k]
            q = cl["mean"].shape[0]
            sub = np.sort(rng.choice(q, min(args.baseline_queries, q), replace=False))
            kw = {**cl["kw"], "batch": "block"}
            t0 = time.perf_counter()
            old = original(
                cl["v"], cl["Z"], cl["mean"][sub], cl["cov"][sub], cl["b"], cl["c"], **kw
            )
            old_s += time.perf_counter() - t0
            old_n += sub.size
            max_diff = max(max_diff, float(np.max(np.abs(old - cl["out"][sub]))))
        old_per_q = old_s / old_n

        warm_s, warm_diff = None, 0.0
        if args.warm:
            warms: dict[tuple, _moment_1d.MomentWarmStart] = {}
            n_act = len(problem.actions)
            t0 = time.perf_counter()
            outs = []
            for i, cl in enumerate(calls):
                key = (i % n_act, cl["kw"].get("sense", "inf"))
                w = warms.setdefault(key, _moment_1d.MomentWarmStart())
                kw = {**cl["kw"], "warm": w}
                outs.append(
                    original(cl["v"], cl["Z"], cl["mean"], cl["cov"], cl["b"], cl["c"], **kw)
                )
            warm_s = time.perf_counter() - t0
            warm_diff = max(
                float(np.max(np.abs(o - cl["out"]))) for o, cl in zip(outs, calls, strict=True)
            )

    print(
        f"TCL moment set b = 0.1, c = 1.5 (source = system), m = {args.samples}, "
        f"{problem.horizon} stages, {len(points)} output points, BLAS threads = {args.threads}"
    )
    print(f"fit (apart)           {fit_s:8.2f} s")
    print(f"DP (dp.solve)         {dp_s:8.2f} s  (worst cases {wc_s:.2f} s in {len(calls)} calls)")
    print(f"worst cases           {n_q:8d}  ({new_per_q * 1e6:.1f} µs each)")
    print(
        f"old solver (block)    {old_n:8d} queries of {len(pick)} calls, "
        f"{old_per_q * 1e3:.2f} ms each"
    )
    print(f"speed ratio per query {old_per_q / new_per_q:8.0f} x")
    print(f"old solver, total DP  {old_per_q * n_q:8.0f} s (extrapolated)")
    print(f"max |new − old|       {max_diff:8.1e}")
    print(f"max certified gap     {max_gap:8.1e} (relative to the range of v)")
    if warm_s is not None:
        print(
            f"replay, warm starts   {warm_s:8.2f} s for the {len(calls)} calls "
            f"(max |warm − cold| {warm_diff:.1e})"
        )
    print(f"value at x = 20.5     {float(np.interp(20.5, points[:, 0], res.values[0, 0])):.4f}")


if __name__ == "__main__":
    main()
