"""Accuracy of the ε = 0 safety value against the exact ground truth, over data seeds.

TCL with N(0, sd²) noise, 18 transitions, 35 points on [18, 23], m transitions
from states uniform on [19, 22]: the library defaults (product kernel, LOO λ and
bandwidth, normalised weights) beside the paper's settings (sum kernel with k1,
λ = 200 unscaled, raw weights).  Reports the MAE over the grid points in S.

Run:  .venv/bin/python benchmarks/accuracy.py [--noise-sd 0.4] [--samples 7000] [--seeds 1 2 3 4 5]
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy import stats
from threadpoolctl import threadpool_limits

import kdrc


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--noise-sd", type=float, default=0.4)
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    system = kdrc.TCL(noise=stats.norm(0.0, args.noise_sd))
    problem = kdrc.SafetyProblem(
        horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
    )
    grid = np.linspace(18.0, 23.0, 35)[:, None]
    inside = problem.safe_set.contains(grid)
    truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=3000).value(grid)
    print(
        f"TCL, N(0, {args.noise_sd}²) noise, m = {args.samples}; true safety over S: "
        f"{truth[inside].min():.2f}–{truth[inside].max():.2f}"
    )
    print("| seed | empirical noise sd | kdrc defaults MAE | paper's settings MAE |")
    print("|---|---|---|---|")
    with threadpool_limits(args.threads):
        for seed in args.seeds:
            data = kdrc.sample_transitions(system, args.samples, lower=[19], upper=[22], seed=seed)
            w = data.next_states[:, 0] - system.mean_next(data.states, data.actions)[:, 0]
            ours = kdrc.ConditionalMeanEmbedding(
                kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Delta())
            ).fit(data)
            paper = kdrc.ConditionalMeanEmbedding(
                kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.CubicSpline(), "sum"),
                200.0,
                bandwidth=None,
                normalize=False,
            ).fit(data)
            err = [
                np.mean(np.abs(kdrc.solve(problem, c, points=grid).values[0, 0] - truth)[inside])
                for c in (ours, paper)
            ]
            print(f"| {seed} | {w.std():.4f} | {err[0]:.4f} | {err[1]:.4f} |", flush=True)


if __name__ == "__main__":
    main()
