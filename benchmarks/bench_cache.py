"""The query-Gram cache of the DP: kept across the stages against rebuilt at every stage.

Workload: ``kdrc.CWH()`` (4-D) reach-avoid, 10 transitions, ``--samples`` transitions
(default 1.5·10⁴, whose 8 n m-byte query Gram, 1.8 GB, exceeds the 1.5 GiB floor),
the library-default embedding fitted once; the nominal DP solved with the default
cache (:func:`kdrc.core.resources.cache_budget`: up to 40 % of the available memory)
and with ``max_cache_bytes`` = the 1.5 GiB floor (the Gram rebuilt by blocks at every
stage), alternating, ``--repeats`` times each; medians and their ratio, in the same
run.  The values are checked equal.

Run:  .venv/bin/python benchmarks/bench_cache.py [--samples 15000] [--repeats 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc
from kdrc.control.dp import DEFAULT_CACHE_BYTES
from kdrc.core import resources
from kdrc.reference.systems import SYSTEMS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=15000)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    spec = SYSTEMS["cwh"]
    system = spec()
    problem = kdrc.ReachAvoidProblem(
        horizon=10, actions=system.actions, safe_set=spec.safe_set, target=spec.target
    )
    lo, hi = np.asarray(spec.lower), np.asarray(spec.upper)
    data = kdrc.sample_transitions(system, args.samples, lower=lo, upper=hi, seed=1)
    points = np.random.default_rng(0).uniform(lo, hi, (20, 4))
    with threadpool_limits(args.threads):
        t0 = time.perf_counter()
        cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=problem.action_array)
        fit = time.perf_counter() - t0
        budget = resources.cache_budget()
        gram = cme.query_bytes(args.samples + points.shape[0])
        times: dict[str, list[float]] = {"kept": [], "rebuilt": []}
        values = {}
        for _ in range(args.repeats):
            for name, cache in (("kept", None), ("rebuilt", DEFAULT_CACHE_BYTES)):
                t = time.perf_counter()
                res = kdrc.solve(problem, cme, points=points, max_cache_bytes=cache)
                times[name].append(time.perf_counter() - t)
                values[name] = res.values
    assert gram <= budget, "the Gram does not fit the budget here: nothing to compare"
    np.testing.assert_allclose(values["kept"], values["rebuilt"], atol=1e-10)
    kept, rebuilt = (statistics.median(times[k]) for k in ("kept", "rebuilt"))
    print(
        f"CWH m = {args.samples}, 10 stages, {args.threads} thread(s); fit {fit:.1f} s; "
        f"query Gram {gram / 1e9:.2f} GB, budget {budget / 1e9:.2f} GB\n"
        f"  kept across stages: {kept:.1f} s {times['kept']}\n"
        f"  rebuilt every stage (1.5 GiB floor): {rebuilt:.1f} s {times['rebuilt']}\n"
        f"ratio rebuilt / kept: {rebuilt / kept:.1f}"
    )


if __name__ == "__main__":
    main()
