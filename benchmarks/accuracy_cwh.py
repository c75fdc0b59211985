"""The 4-D row of issue 14's targets: the nominal value on the CWH system against Monte Carlo.

In four dimensions there is no exact grid DP, so the truth is the value of the policy the
solve returned, estimated by Monte Carlo rollouts on the true system
(:func:`kdrc.reference.montecarlo.monte_carlo`, Wilson intervals).  The error of the
stage-0 value at each output point is ``estimate − MC value of its own policy``: positive
means optimistic (the estimate promises more than its policy delivers).  The optimal value
V* is not known here, so this measures the estimate against its own policy (the quantity
the certificates are judged by), not against V*; since V^π ≤ V*, a positive error is at
least that optimistic about V^π, and a negative one may be partly the policy's loss.

Setting: ``kdrc.CWH()`` with its defaults (planar Clohessy–Wiltshire–Hill, dt 30 s, five
thrusts, noise sd (0.5 m, 0.5 m, 0.01 m/s, 0.01 m/s)); reach-avoid of the registry's target
(±10 m, ±0.1 m/s) inside its safe set (±50 m, ±0.5 m/s); data states uniform on the safe
box, actions uniform; library defaults (``ConditionalMeanEmbedding()``); ``--points``
output states uniform in S ∖ T (seeded), ``--rollouts`` rollouts from each.  Per data set:
the mean absolute and the mean signed error over the points, the share of points whose
estimate lies above the MC interval (significantly optimistic) and below it, the mean MC
half-width, and the fit and solve seconds (one BLAS thread).

Run:  python benchmarks/accuracy_cwh.py [--samples 20000] [--datasets 3] [--horizon 10]
      [--seed0 1] [--cache-gib 4] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc
from kdrc.reference.montecarlo import monte_carlo
from kdrc.reference.systems import SYSTEMS


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=20000)
    p.add_argument("--datasets", type=int, default=3)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--points", type=int, default=40)
    p.add_argument("--rollouts", type=int, default=2000)
    p.add_argument("--seed0", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--cache-gib",
        type=float,
        default=None,
        help="the DP's query-Gram cache in GiB (solve's max_cache_bytes; default the "
        "library's 1.5 GiB, which a 2·10⁴ × 2·10⁴ Gram exceeds: it is then rebuilt at "
        "every stage)",
    )
    args = p.parse_args(argv)
    cache = {} if args.cache_gib is None else {"max_cache_bytes": int(args.cache_gib * 2**30)}

    spec = SYSTEMS["cwh"]
    system = spec()
    problem = kdrc.ReachAvoidProblem(
        horizon=args.horizon,
        actions=system.actions,
        safe_set=spec.safe_set,
        target=spec.target,
    )
    lo, hi = np.asarray(spec.lower), np.asarray(spec.upper)
    rng = np.random.default_rng(12345)
    pts = []
    while len(pts) < args.points:  # uniform in S \ T
        x = rng.uniform(lo, hi, (4 * args.points, 4))
        pts.extend(x[~spec.target.contains(x)])
    points = np.asarray(pts[: args.points])

    runs = []
    for k in range(args.datasets):
        seed = args.seed0 + k
        data = kdrc.sample_transitions(system, args.samples, lower=lo, upper=hi, seed=seed)
        with threadpool_limits(args.threads), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", kdrc.KdrcSupportWarning)
            t0 = time.perf_counter()
            cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=problem.action_array)
            t1 = time.perf_counter()
            res = kdrc.solve(problem, cme, kdrc.Nominal(), points=points, **cache)
            t2 = time.perf_counter()
            mc = monte_carlo(
                system, problem, res.policy_fn(), points, rollouts=args.rollouts, seed=seed
            )
            t3 = time.perf_counter()
        est = res.values[0, 0]
        err = est - mc.estimate
        run = dict(
            seed=seed,
            mae=float(np.mean(np.abs(err))),
            signed=float(np.mean(err)),
            max_abs=float(np.max(np.abs(err))),
            above_interval=float(np.mean(est > mc.upper)),
            below_interval=float(np.mean(est < mc.lower)),
            mc_halfwidth=float(np.mean((mc.upper - mc.lower) / 2)),
            mean_estimate=float(est.mean()),
            mean_mc=float(mc.estimate.mean()),
            fit_s=t1 - t0,
            solve_s=t2 - t1,
            mc_s=t3 - t2,
            support_warnings=sum(issubclass(w.category, kdrc.KdrcSupportWarning) for w in caught),
            length_scales=res.metadata.get("length_scales"),
        )
        runs.append(run)
        print(
            f"data set {seed}: MAE {run['mae']:.4f}, signed {run['signed']:+.4f}, "
            f"max {run['max_abs']:.3f}, above MC interval {run['above_interval']:.2f}, "
            f"below {run['below_interval']:.2f}, MC ±{run['mc_halfwidth']:.4f}, "
            f"mean value {run['mean_estimate']:.3f} vs MC {run['mean_mc']:.3f}; "
            f"fit {run['fit_s']:.1f} s, solve {run['solve_s']:.1f} s, MC {run['mc_s']:.1f} s",
            flush=True,
        )
        if args.json:  # rewritten after every data set: a stopped run keeps what it did
            doc = dict(args={k: str(v) for k, v in vars(args).items()}, runs=runs)
            args.json.write_text(json.dumps(doc, indent=1))
    mae = np.array([r["mae"] for r in runs])
    signed = np.array([r["signed"] for r in runs])
    print(
        f"\nCWH, m = {args.samples}, {args.horizon} transitions, {args.points} points in S∖T, "
        f"{args.rollouts} rollouts each, {len(runs)} data sets: MAE {mae.mean():.4f} ± "
        f"{mae.std(ddof=1) if len(runs) > 1 else 0:.4f} (range {mae.min():.4f}–{mae.max():.4f}),"
        f" signed {signed.mean():+.4f} ± {signed.std(ddof=1) if len(runs) > 1 else 0:.4f}"
    )
    return runs


if __name__ == "__main__":
    main()
