"""Paper-size benchmark of the core solver (issue: core).

Solves the paper's TCL problem — m = 7000 transitions, radii {0, 0.01, 0.05}
(mmd-ball), 18 transitions, values on 35 points of [18, 23] — and reports the
time of fit + solve as a ratio to one ``scipy.linalg.cho_factor`` of an m × m
SPD matrix measured in the same process, plus peak memory.  Each configuration
runs in a fresh child process so peak memory is its own.

Run:  .venv/bin/python benchmarks/bench_core.py [--samples 7000] [--threads 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import time
import tracemalloc

import numpy as np


def _child(config: str, m: int, threads: int, out) -> None:
    import scipy.linalg as sla
    from threadpoolctl import threadpool_limits

    import kdrc

    with threadpool_limits(threads):
        system = kdrc.TCL()
        tr = kdrc.sample_transitions(system, m, lower=[19], upper=[22], seed=0)
        problem = kdrc.SafetyProblem(
            horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
        )
        grid = np.linspace(18, 23, 35)[:, None]
        if config == "defaults":
            cme = kdrc.ConditionalMeanEmbedding(
                kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Delta())
            )
        else:
            cme = kdrc.ConditionalMeanEmbedding(
                kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.CubicSpline(), "sum"),
                regularization=200.0,
                bandwidth=None,
                normalize=False,
            )
        tracemalloc.start()
        t0 = time.perf_counter()
        cme.fit(tr)
        t1 = time.perf_counter()
        kdrc.solve(problem, cme, kdrc.MMDBall((0.0, 0.01, 0.05)), points=grid)
        t2 = time.perf_counter()
        _, traced_peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        # baseline: one Cholesky of an m x m SPD matrix, after the solve (so it does not
        # inflate the solve's peak memory); best of 2
        rng = np.random.default_rng(0)
        x = rng.uniform(19, 22, m)
        spd = np.exp(-100.0 * (x[:, None] - x[None, :]) ** 2) + 1.0 * np.eye(m)
        base = []
        for _ in range(2):
            a = spd.copy()
            s = time.perf_counter()
            sla.cho_factor(a, lower=True, overwrite_a=True, check_finite=False)
            base.append(time.perf_counter() - s)
    out.put(
        dict(
            config=config,
            fit=t1 - t0,
            solve=t2 - t1,
            total=t2 - t0,
            baseline=min(base),
            traced_peak=traced_peak,
            rss_peak=rss_peak,
        )
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    ctx = mp.get_context("spawn")
    rows = []
    for config in ("defaults", "paper"):
        q = ctx.Queue()
        proc = ctx.Process(target=_child, args=(config, args.samples, args.threads, q))
        proc.start()
        rows.append(q.get())
        proc.join()
    print(
        f"m = {args.samples}, 18 transitions, radii (0, 0.01, 0.05), 35 output points, "
        f"BLAS threads = {args.threads}"
    )
    hdr = (
        f"{'config':<10} {'fit s':>7} {'solve s':>8} {'total s':>8} {'chol s':>7} "
        f"{'ratio':>6} {'traced MB':>10} {'RSS MB':>8}"
    )
    print(hdr)
    for r in rows:
        print(
            f"{r['config']:<10} {r['fit']:7.2f} {r['solve']:8.2f} {r['total']:8.2f} "
            f"{r['baseline']:7.2f} {r['total'] / r['baseline']:6.2f} "
            f"{r['traced_peak'] / 2**20:10.0f} {r['rss_peak'] / 2**20:8.0f}"
        )
    print(
        "ratio = (fit + solve) / one cho_factor of an m x m SPD matrix (same process); "
        "targets: ratio <= 3, peak <= 2048 MB"
    )


if __name__ == "__main__":
    main()
