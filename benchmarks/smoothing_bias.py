"""The embedding's smoothing bias per backup against the calibrated band's width (issue 16).

On the TCL row of ``benchmarks/coverage.py`` (N(0, 0.4²) unless ``--noise``, m = 7000,
18 transitions, 35 points on [19, 22], the same embedding: Gaussian output kernel
γ = 100, delta action kernel, bandwidth and λ by leave-one-out; data seeds
``--seed + 1000 + k`` as there), at every stage k the one-step backup of the *exact*
optimal value ``v_{k+1}`` (``kdrc.grid_dp``, 2000 cells) is formed three ways at every
point x in S and action a:

* the truth ``T v(x, a) = E[v_{k+1}(f(x, a) + w)]`` (quadrature over the noise law,
  ``--nodes`` nodes on ±8 sd);
* the embedding's estimate ``Ŝv(x, a) = Σ_i β_i(x, a) v_{k+1}(x_i⁺)``;
* the calibrated band's worst case of the same function (``kdrc.Calibrated(confidence)``,
  its per-backup level), ``Ŝv − width``.

Over the data sets: the **smoothing bias** ``mean_k(Ŝv) − Tv`` (the mean over data sets of
the estimate's error: its systematic part), the estimate's rms error (bias and
variance), the **twicing** estimate of the bias ``Ŝ(m̂) − m̂`` (``m̂ = Ŝv`` at the data's
own states and actions, smoothed once more: what a data-only bias allowance would add),
the band's **width** ``Ŝv − worst case``, and the **per-backup miss rate**: the share of
(data set, x, a) where the band's worst case lies above the truth (the band's own
coverage of one exact backup; its level is α per backup, 0.2 at confidence 0.95).

Run:  python benchmarks/smoothing_bias.py [--datasets 10] [--samples 7000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc
from coverage import noise_law
from kdrc.reference.groundtruth import grid_dp


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", type=int, default=10)
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--noise", default="normal")
    p.add_argument("--noise-sd", type=float, default=0.4)
    p.add_argument("--confidence", type=float, default=0.95)
    p.add_argument("--horizon", type=int, default=18)
    p.add_argument("--cells", type=int, default=2000)
    p.add_argument("--nodes", type=int, default=2001)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    t_all = time.perf_counter()
    law = noise_law(args.noise, args.noise_sd)
    system = kdrc.TCL(noise=law)
    problem = kdrc.SafetyProblem(
        horizon=args.horizon, actions=system.actions, safe_set=kdrc.Box((19.0,), (22.0,))
    )
    acts = problem.action_array
    xs = np.linspace(19.0, 22.0, 35)[:, None]
    N, M, G = args.horizon, acts.shape[0], xs.shape[0]
    # quadrature over the noise (midpoint rule on ±8 sd): T v(x, a) for v = exact v_{k+1}
    lim = 8.0 * float(law.std())
    w_edges = np.linspace(-lim, lim, args.nodes + 1)
    w = 0.5 * (w_edges[:-1] + w_edges[1:])
    pw = np.diff(law.cdf(w_edges))
    with threadpool_limits(1):
        g = grid_dp(system, problem, 19.0, 22.0, cells=args.cells)
        mean_next = np.stack([system.mean_next(xs, np.repeat(a[None], G, 0))[:, 0] for a in acts])
        truth = np.empty((N, G, M))
        for k in range(N):
            for j in range(M):
                y = (mean_next[j][:, None] + w[None, :]).reshape(-1, 1)
                truth[k, :, j] = g.value(y, stage=k + 1).reshape(G, -1) @ pw
        est = np.empty((args.datasets, N, G, M))
        twice = np.empty_like(est)
        worst = np.empty_like(est)
        for d in range(args.datasets):
            data = kdrc.sample_transitions(
                system, args.samples, lower=[19.0], upper=[22.0], seed=args.seed + 1000 + d
            )
            kernel = kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Delta())
            cme = kdrc.ConditionalMeanEmbedding(kernel).fit(data)
            bound = kdrc.Calibrated(confidence=args.confidence).bind(cme, acts)
            gram = cme.query_gram(xs)
            gram_data = cme.query_gram(data.states)  # the data's own states, once
            own = np.argmax(np.all(data.actions[:, None, :] == acts[None], axis=2), axis=1)
            for k in range(N):
                v = g.value(data.next_states, stage=k + 1)
                est[d, k] = cme.expect(v, gram=gram, actions=acts)
                fitted = cme.expect(v, gram=gram_data, actions=acts)[np.arange(data.m), own]
                twice[d, k] = cme.expect(fitted, gram=gram, actions=acts) - est[d, k]
                worst[d, k] = bound.worst_case(v[:, None], gram, acts, "inf").values[..., 0]
            bound.release()
            print(f"data set {d + 1}/{args.datasets} done", flush=True)
    err = est - truth[None]
    bias = err.mean(axis=0)  # (N, G, M)
    rms = np.sqrt((err**2).mean(axis=0))
    width = est - worst
    miss = worst > truth[None] + 1e-12
    live = truth.max(axis=(1, 2)) > 0  # stages where anything is left to estimate
    rows = []
    for k in range(N):
        rows.append(
            {
                "stage": k,
                "abs_bias_mean": float(np.abs(bias[k]).mean()),
                "abs_bias_max": float(np.abs(bias[k]).max()),
                "rms_error": float(np.sqrt((rms[k] ** 2).mean())),
                "twicing_abs_mean": float(np.abs(twice[:, k]).mean()),
                "twicing_mean_signed": float(twice[:, k].mean()),
                "bias_mean_signed": float(bias[k].mean()),
                "width_mean": float(width[:, k].mean()),
                "width_min": float(width[:, k].min()),
                "bias_over_width_max": float((np.abs(bias[k]) / width[:, k].mean(0)).max()),
                "miss_rate": float(miss[:, k].mean()),
            }
        )
    print()
    print(
        "| stage k (backup of v_{k+1}) | \\|bias\\| mean (max) | rms error | twicing \\|b̂\\| "
        "mean | band width mean (min) | max \\|bias\\| / width | per-backup misses |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if r["stage"] in (N - 1, N - 2, N - 3, N // 2, 2, 0):
            print(
                f"| {r['stage']} | {r['abs_bias_mean']:.4f} ({r['abs_bias_max']:.4f}) | "
                f"{r['rms_error']:.4f} | {r['twicing_abs_mean']:.4f} | {r['width_mean']:.4f} "
                f"({r['width_min']:.4f}) | {r['bias_over_width_max']:.2f} | "
                f"{r['miss_rate']:.3f} |"
            )
    allk = {
        "abs_bias_mean": float(np.abs(bias[live]).mean()),
        "rms_error": float(np.sqrt((rms[live] ** 2).mean())),
        "twicing_abs_mean": float(np.abs(twice[:, live]).mean()),
        "width_mean": float(width[:, live].mean()),
        "miss_rate": float(miss[:, live].mean()),
        "bias_twicing_corr": float(
            np.corrcoef(bias[live].ravel(), twice[:, live].mean(0).ravel())[0, 1]
        ),
    }
    print(
        f"| all {int(live.sum())} stages | {allk['abs_bias_mean']:.4f} | {allk['rms_error']:.4f}"
        f" | {allk['twicing_abs_mean']:.4f} | {allk['width_mean']:.4f} | | "
        f"{allk['miss_rate']:.3f} |"
    )
    print(
        f"\ncorrelation of the twicing estimate (mean over data sets) with the bias: "
        f"{allk['bias_twicing_corr']:.2f}; {args.datasets} data sets, m = {args.samples}, "
        f"noise {args.noise}; {time.perf_counter() - t_all:.0f} s"
    )
    if args.json is not None:
        args.json.write_text(
            json.dumps({"args": {**vars(args), "json": str(args.json)}, "rows": rows, "all": allk})
        )


if __name__ == "__main__":
    main()
