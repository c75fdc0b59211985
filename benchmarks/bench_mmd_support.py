"""Benchmark of the exact MMD ball on the support (``mmd-support``) in the paper-size DP.

Workload: TCL, m = 7000 transitions (seed 0), 18 stages, 2 actions, 35 output
points, one radius (``--eps``, default 0.05), the library-default embedding,
the support = the m next states; solved through the library's normal path
(``Config.build_*`` and ``kdrc.control.dp.solve``; the embedding fit is timed apart).
The DP asks for the worst case at every next state and output point inside the
safe set, for both actions, at every stage.

Baseline, measured in the same run: the per-query exact solver
(``solver = "exact"``: column generation at every query, the previous default)
on ``--baseline-queries`` random query states inside the safe set, with the
values of a few recorded stages; its time per query, extrapolated to the DP's
number of worst cases, is compared with the path solver's time per worst case.
Accuracy: on the same queries the exact solver at a tight tolerance (1e-7) gives
reference bounds; the path solver's values must not exceed them (they are
certified lower bounds), and their distance is printed.

``--workers`` is ``MMDSupport.workers`` (default "auto": here one process per
action).  ``--compare-serial`` also runs the DP with ``workers = 1`` (every path
in this process) in the same run, after the parallel one, and prints the ratio
and the largest difference of the values.

Run:  .venv/bin/python benchmarks/bench_mmd_support.py [--samples 7000] [--eps 0.05]
      [--tol 1e-4] [--threads 2] [--baseline-queries 32] [--baseline-stages 3]
      [--report-bounds] [--workers auto] [--compare-serial]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc.ambiguity.mmd_support as amb_module
from _tcl_workload import tcl_workload  # benchmarks/, on sys.path when run as a script
from kdrc.ambiguity import MMDSupport
from kdrc.control.dp import solve
from kdrc.experiments.tcl import TCL_SAFE


def _children_cpu() -> float:
    """User + system CPU seconds of this process's finished child processes."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eps", type=float, default=0.05)
    p.add_argument("--tol", type=float, default=1e-4)
    p.add_argument("--rank-tol", type=float, default=None, help="MMDSupport.rank_tol")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--horizon", type=int, default=None, help="override the 18 stages")
    p.add_argument("--baseline-queries", type=int, default=32)
    p.add_argument("--baseline-stages", type=int, default=3)
    p.add_argument(
        "--report-bounds",
        action="store_true",
        help="also print the DP-level bracket of the value (MMDSupport.report_bounds)",
    )
    p.add_argument("--workers", default="auto", help="MMDSupport.workers ('auto' or an integer)")
    p.add_argument(
        "--compare-serial",
        action="store_true",
        help="also run the DP with workers = 1 in the same run and print the ratio",
    )
    args = p.parse_args()
    workers = args.workers if args.workers == "auto" else int(args.workers)

    # every path call (its values and solution) and the wall time of each stage's worst cases
    calls: list[dict] = []
    stage_seconds: list[float] = []
    handle = amb_module._PathHandle
    bound_cls = amb_module._BoundMMDSupport
    originals = (handle.submit, handle.result, bound_cls._path_worst_case)

    def submit(self, v, eps, **kw):
        calls.append(dict(v=np.array(v)))
        return originals[0](self, v, eps, **kw)

    def result(self):
        sol = originals[1](self)
        pending = next(c for c in calls if "sol" not in c)
        pending.update(n=sol.values.size, sol=sol)
        return sol

    def path_worst_case(self, *a, **kw):
        t0 = time.perf_counter()
        originals[2](self, *a, **kw)
        stage_seconds.append(time.perf_counter() - t0)

    def observe(on: bool) -> None:
        handle.submit, handle.result, bound_cls._path_worst_case = (
            (submit, result, path_worst_case) if on else originals
        )

    with threadpool_limits(args.threads), tempfile.TemporaryDirectory() as tmp:
        amb_doc = {
            "type": "mmd-support",
            "radii": [args.eps],
            "tol": args.tol,
            "workers": workers,
        }
        if args.report_bounds:
            amb_doc["report_bounds"] = True
        if args.rank_tol is not None:
            amb_doc["rank_tol"] = args.rank_tol
        changes = {"ambiguity": lambda _: amb_doc}
        if args.horizon is not None:
            changes["problem"] = lambda pr: {**pr, "horizon": args.horizon}
        problem, amb, points, cme, fit_s = tcl_workload(
            args.samples, args.seed, "defaults", Path(tmp), **changes
        )
        observe(True)
        try:
            t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu()
            res = solve(problem, cme, amb, points=points)
            dp_s = time.perf_counter() - t0
            # the workers are waited for when the solve ends, so their CPU time is counted
            dp_cpu, kids_cpu = time.process_time() - c0, _children_cpu() - k0
        finally:
            observe(False)
        n_q = sum(c["n"] for c in calls)
        wc_s = sum(stage_seconds)
        exact_solves = sum(c["sol"].exact_solves for c in calls)
        max_gap = max(float(c["sol"].gap.max()) for c in calls)

        # baseline and reference: the per-query solver on random query states in S
        rng = np.random.default_rng(1)
        xs = rng.uniform(TCL_SAFE[0], TCL_SAFE[1], args.baseline_queries)[:, None]
        gram = cme.query_gram(xs)
        acts = problem.action_array
        stages = np.unique(
            np.linspace(0, len(calls) // len(acts) - 1, args.baseline_stages).round().astype(int)
        )
        base_s, base_n, worst_excess, worst_below = 0.0, 0, -np.inf, 0.0
        for k in stages:
            v = calls[k * len(acts)]["v"]
            kw = {"workers": 1} | ({} if args.rank_tol is None else {"rank_tol": args.rank_tol})
            old = MMDSupport(radii=(args.eps,), tol=args.tol, solver="exact", **kw).bind(cme)
            t0 = time.perf_counter()
            old.worst_case(v[:, None], gram, acts, "inf")
            base_s += time.perf_counter() - t0
            base_n += xs.shape[0] * len(acts)
            ref = MMDSupport(radii=(args.eps,), tol=1e-7, solver="exact").bind(cme)
            ref_w = ref.worst_case(v[:, None], gram, acts, "inf")[:, :, 0]
            new = MMDSupport(radii=(args.eps,), tol=args.tol, **kw).bind(cme)
            new_w = new.worst_case(v[:, None], cme.query_gram(xs), acts, "inf")[:, :, 0]
            worst_excess = max(worst_excess, float(np.max(new_w - ref_w)))
            worst_below = max(worst_below, float(np.max(ref_w - new_w)))
        base_per_q = base_s / base_n
        if args.compare_serial:
            t0 = time.perf_counter()
            serial = solve(problem, cme, replace(amb, workers=1), points=points)
            serial_s = time.perf_counter() - t0

    print(
        f"TCL mmd-support eps = {args.eps:g}, tol = {args.tol:g}, m = {args.samples}, "
        f"{problem.horizon} stages, {len(points)} output points, BLAS threads = {args.threads}"
    )
    print(f"fit (apart)            {fit_s:8.2f} s")
    print(
        f"DP (dp.solve)          {dp_s:8.2f} s  (worst cases {wc_s:.2f} s in {len(calls)} calls, "
        f"workers = {workers})"
    )
    if kids_cpu > 0:
        print(
            f"CPU time               {kids_cpu:8.2f} s in the worker processes "
            f"({kids_cpu / 2:.2f} s each if two), {dp_cpu:.2f} s in this one "
            "(unlike the wall time, not inflated by the host's steal)"
        )
    if args.compare_serial:
        diff = float(np.abs(serial.values - res.values).max())
        print(
            f"DP with workers = 1    {serial_s:8.2f} s  (same run, after; ratio "
            f"{serial_s / dp_s:.2f} x; values differ by at most {diff:.1e})"
        )
    print(
        f"worst cases            {n_q:8d}  ({wc_s / n_q * 1e3:.3f} ms each; "
        f"{exact_solves} solved exactly as anchors, {exact_solves / n_q:.1%})"
    )
    print(f"max certified gap      {max_gap:8.1e} (relative to the range of v)")
    print(f"per-query solver       {base_n:8d} queries, {base_per_q * 1e3:.2f} ms each (same run)")
    print(f"speed ratio per query  {base_per_q / (wc_s / n_q):8.1f} x")
    print(f"per-query solver, DP   {base_per_q * n_q:8.0f} s (extrapolated)")
    print(
        f"vs reference (tol 1e-7) on {base_n} queries: path value above the reference "
        f"by at most {worst_excess:.1e} (<= 0 up to the reference's own gap), "
        f"below by at most {worst_below:.1e}"
    )
    print(f"value at x = 20.5      {float(np.interp(20.5, points[:, 0], res.values[0, 0])):.4f}")
    print(f"diagnostics            {res.diagnostics}")
    if args.report_bounds:
        vb = res.bounds
        width = vb.value[0, 0] - res.values[0, 0]
        print(
            f"value bracket, stage 0 {width.max():8.1e} at most over the points "
            f"(mean {width.mean():.1e}); carried sup gap {vb.sup_gap[0][0]:.1e}"
        )


if __name__ == "__main__":
    main()
