"""Serial vs dask.distributed (LocalCluster, 2 workers × 1 thread) on a sweep and on a
blockwise evaluation (issue: scale, part 3).

Sweep: the paper's TCL safety problem (18 transitions, radii {0, 0.01, 0.05}, 35 output
points) at m = 2000 transitions, 8 configurations (λ ∈ {0.05, 0.2, 1, 5} × γ ∈ {50, 100},
product kernel Gaussian × delta) -- each configuration one task that fits and solves.
Blockwise evaluation: values and policy of one solved 2-D double-integrator result (m =
3000) at 100 000 query states in blocks.

All timings are measured in this one run, on the same machine; the claim is the ratio.
Compared: the serial path with 1 BLAS thread per task (what the dask workers run, and the
results are checked bit-for-bit equal), the serial path with 2 BLAS threads, and dask with
2 single-threaded workers -- "warm" (cluster started and kdrc imported on the workers by a
first run) and "cold" (cluster start-up included).  Times are the best of ``--repeat``
runs; the load average is printed, since the ratio depends on the cores being free.

Run:  .venv/bin/python benchmarks/bench_scale_dask.py [--samples 2000] [--queries 100000]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _same(a: list[dict], b: list[dict]) -> bool:
    for x, y in zip(a, b, strict=True):
        for k in x:
            if k.endswith("_seconds"):
                continue
            if isinstance(x[k], np.ndarray):
                if not np.array_equal(x[k], y[k]):
                    return False
            elif x[k] != y[k]:
                return False
    return len(a) == len(b)


def _timed(fn, repeat: int = 1):
    """Result of ``fn()`` and its best wall time over ``repeat`` runs."""
    best = float("inf")
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def run(
    samples: int = 2000, queries: int = 100_000, workers: int = 2, repeat: int = 3
) -> list[dict]:
    """Measure the sweep and the blockwise evaluation; one dict per row of the table.

    Every time is the best of ``repeat`` runs (the machine is shared: the best run is
    the one least disturbed by other processes); "cold" is measured once.
    """
    import kdrc
    from kdrc import distributed as kd
    from kdrc.reference.systems import SYSTEMS

    # ---- sweep
    tr = kdrc.sample_transitions(kdrc.TCL(), samples, lower=[19], upper=[22], seed=0)
    problem = kdrc.SafetyProblem(
        horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
    )
    kw = dict(
        radii=(0.0, 0.01, 0.05),
        regularizations=(0.05, 0.2, 1.0, 5.0),
        gammas=(50.0, 100.0),
        points=np.linspace(18.0, 23.0, 35)[:, None],
        n_workers=workers,
    )
    rows = []
    serial1, t_s1 = _timed(
        lambda: kd.sweep(tr, problem, scheduler="serial", threads=1, **kw), repeat
    )
    _, t_s2 = _timed(lambda: kd.sweep(tr, problem, scheduler="serial", threads=2, **kw), repeat)

    # ---- blockwise evaluation (fitted once here, shared with the workers)
    di = SYSTEMS["double-integrator"]
    system = di()
    tr2 = kdrc.sample_transitions(system, 3000, lower=di.lower, upper=di.upper, seed=0)
    cme = kdrc.ConditionalMeanEmbedding(
        kdrc.StateActionKernel(kdrc.Gaussian(25.0), kdrc.Delta()),
        regularization=0.2,
        bandwidth=None,
    ).fit(tr2)
    res = kdrc.solve(
        kdrc.SafetyProblem(horizon=8, actions=system.actions, safe_set=di.safe_set),
        cme,
        kdrc.MMDBall((0.0, 0.02)),
    )
    Q = np.random.default_rng(0).uniform(-1.0, 1.0, (queries, 2))
    bs = 2000
    ev1, t_e1 = _timed(lambda: kd.evaluate(res, Q, block_size=bs, scheduler="serial"), repeat)
    _, t_e2 = _timed(
        lambda: kd.evaluate(res, Q, block_size=bs, scheduler="serial", threads=2), repeat
    )

    t0 = time.perf_counter()
    with kd.connect(n_workers=workers) as client:
        t_start = time.perf_counter() - t0
        cold, t_cold = _timed(lambda: kd.sweep(tr, problem, scheduler=client, **kw))
        warm, t_warm = _timed(lambda: kd.sweep(tr, problem, scheduler=client, **kw), repeat)
        evd, t_ed = _timed(lambda: kd.evaluate(res, Q, block_size=bs, scheduler=client), repeat)
    same_sweep = _same(serial1, cold) and _same(serial1, warm)
    same_eval = np.array_equal(ev1.values, evd.values) and np.array_equal(
        ev1.policy_index, evd.policy_index
    )
    n_cfg = len(serial1) // 3
    rows.append(
        {
            "job": f"sweep: {n_cfg} configs, TCL m={samples}, N=18, 3 radii",
            "serial_1thread_s": t_s1,
            "serial_2threads_s": t_s2,
            "dask_warm_s": t_warm,
            "dask_cold_s": t_start + t_cold,
            "ratio_serial1_over_dask": t_s1 / t_warm,
            "ratio_serial2_over_dask": t_s2 / t_warm,
            "ratio_serial1_over_dask_cold": t_s1 / (t_start + t_cold),
            "identical": bool(same_sweep),
        }
    )
    rows.append(
        {
            "job": f"evaluate: {queries} queries, 2-D m=3000, blocks of {bs}",
            "serial_1thread_s": t_e1,
            "serial_2threads_s": t_e2,
            "dask_warm_s": t_ed,
            "dask_cold_s": float("nan"),
            "ratio_serial1_over_dask": t_e1 / t_ed,
            "ratio_serial2_over_dask": t_e2 / t_ed,
            "ratio_serial1_over_dask_cold": float("nan"),
            "identical": bool(same_eval),
        }
    )
    return rows


def _print(rows: list[dict], workers: int, repeat: int, load: tuple[float, ...]) -> None:
    head = (
        f"{'job':<52} {'serial 1t':>9} {'serial 2t':>9} {'dask':>7} {'cold':>7} "
        f"{'s1/dask':>8} {'s2/dask':>8} {'equal':>6}"
    )
    print(
        f"serial vs dask.distributed LocalCluster ({workers} workers x 1 thread), seconds, "
        f"best of {repeat}; {os.cpu_count()} cores, load average before/after "
        f"{load[0]:.2f}/{load[1]:.2f}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['job']:<52} {r['serial_1thread_s']:9.2f} {r['serial_2threads_s']:9.2f} "
            f"{r['dask_warm_s']:7.2f} {r['dask_cold_s']:7.2f} "
            f"{r['ratio_serial1_over_dask']:8.2f} {r['ratio_serial2_over_dask']:8.2f} "
            f"{'yes' if r['identical'] else 'NO':>6}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--queries", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    args = ap.parse_args()
    before = os.getloadavg()[0]
    rows = run(args.samples, args.queries, args.workers, args.repeat)
    _print(rows, args.workers, args.repeat, (before, os.getloadavg()[0]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
