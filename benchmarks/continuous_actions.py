"""Continuous actions: accuracy of the defaults against the exact ground truth, and speed.

Accuracy.  The TCL with a continuous cooling power (``kdrc.SYSTEMS["tcl-power"]``): m
transitions with states uniform on [19, 22] and the power u uniform on [0, 1], the
safety problem of the paper (S = [19, 22], 18 transitions) with the 5 power levels
{0, 0.25, 0.5, 0.75, 1}, values on 35 points of [18, 23].  For each data seed the
library's defaults (``ConditionalMeanEmbedding()``: the automatic action kernel, which
picks a Gaussian on these data, λ and both length scales by leave-one-out) are fitted
with the problem's actions, as ``kdrc solve`` does, and the ε = 0 safety value is
compared with ``kdrc.grid_dp`` on the exact model (3000 cells): the mean absolute
error over the output points in S.  Beside it, the same number of transitions logged
at the 5 levels only (a delta kernel), and the explicit delta kernel on the continuous
data (refused by the support check: no transition took exactly 0.25).  Writes the
figure ``docs/continuous_actions.png`` (value against truth).

Speed.  At the paper's size (m = 7000, actions {0, 1}, 18 transitions, 35 points) the
default kernel must pick the delta and cost what the explicit delta costs: fit + solve
of each, interleaved ``--repeats`` times in this process (ABBA order), the ratios of
the medians and of the minima, in wall-clock and in process CPU time (the steadier
on a shared machine).

Run:  .venv/bin/python benchmarks/continuous_actions.py [--samples 7000] [--seeds 1 2 3 4 5]
      [--noise-sd SD] [--repeats 3] [--threads 1] [--figure docs/continuous_actions.png]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc

LEVELS = [[0.0], [0.25], [0.5], [0.75], [1.0]]


def accuracy(args) -> None:
    params = {} if args.noise_sd is None else {"noise_sd": args.noise_sd}
    system = kdrc.SYSTEMS["tcl-power"](**params)
    problem = kdrc.SafetyProblem(horizon=18, actions=LEVELS, safe_set=kdrc.Box((19.0,), (22.0,)))
    grid = np.linspace(18.0, 23.0, 35)[:, None]
    inside = problem.safe_set.contains(grid)
    truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=3000).value(grid)
    noise = "authors'" if args.noise_sd is None else f"N(0, {args.noise_sd}²)"
    print(
        f"tcl-power, {noise} noise, m = {args.samples}, 18 transitions, 5 levels; true safety "
        f"over S: {truth[inside].min():.3f}–{truth[inside].max():.3f}"
    )
    print(
        "| seed | action kernel (length scale) | MAE in S, continuous data | max abs err in S "
        "| MAE in S, data at the 5 levels (delta) | explicit delta on continuous data |"
    )
    print("|---|---|---|---|---|---|")
    curves = []
    errs = []
    for seed in args.seeds:
        data = kdrc.sample_transitions(system, args.samples, lower=[19], upper=[22], seed=seed)
        cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=problem.action_array)
        v = kdrc.solve(problem, cme, points=grid).values[0, 0]
        err = np.abs(v - truth)[inside]
        errs.append(err.mean())
        curves.append(v)
        levels = kdrc.sample_transitions(
            system, args.samples, lower=[19], upper=[22], actions=LEVELS, seed=seed
        )
        vd = kdrc.solve(problem, kdrc.ConditionalMeanEmbedding().fit(levels), points=grid)
        err_d = np.abs(vd.values[0, 0] - truth)[inside].mean()
        delta = kdrc.ConditionalMeanEmbedding(
            kdrc.StateActionKernel(cme.kernel_.state, kdrc.Delta())
        ).fit(data)
        try:
            kdrc.solve(problem, delta, points=grid)
            refused = "solved (!)"
        except kdrc.InputError as exc:
            refused = "refused: " + str(exc).split(":")[1].strip().split(" (")[0]
        s = cme.action_summary()
        print(
            f"| {seed} | {s['kernel']} ({s['length_scale']:.3f}) | {err.mean():.4f} | "
            f"{err.max():.4f} | {err_d:.4f} | {refused} |",
            flush=True,
        )
    print(f"mean over seeds: {np.mean(errs):.4f}, worst seed: {np.max(errs):.4f}")
    if args.figure:
        _figure(Path(args.figure), grid[:, 0], truth, curves, args, noise)


def _figure(path: Path, x, truth, curves, args, noise: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.axvspan(19.0, 22.0, color="0.93", label="S")
    for seed, v in zip(args.seeds, curves, strict=True):
        ax.plot(x, v, "o-", ms=3, lw=1, alpha=0.8, label=f"kdrc defaults, data seed {seed}")
    ax.plot(x, truth, "k-", lw=2, label="exact (grid DP)")
    ax.set_xlabel("temperature x₀ (°C)")
    ax.set_ylabel("P(x₀ … x₁₈ in S)")
    ax.set_title(
        f"tcl-power, u ~ U[0, 1], m = {args.samples}, 5 levels, {noise} noise", fontsize=10
    )
    ax.legend(fontsize=7, loc="lower center")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    print(f"wrote {path}")


def speed(args) -> None:
    system = kdrc.TCL()
    data = kdrc.sample_transitions(system, args.speed_samples, lower=[19], upper=[22], seed=0)
    problem = kdrc.SafetyProblem(
        horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
    )
    grid = np.linspace(18.0, 23.0, 35)[:, None]
    state = kdrc.ConditionalMeanEmbedding().fit(data).kernel_.state  # (warm up)
    del state
    names = ("default (auto)", "explicit delta")
    times: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}
    values = {}
    for i in range(args.repeats):
        for name in names if i % 2 == 0 else names[::-1]:  # ABBA: no order advantage
            t0, c0 = time.perf_counter(), time.process_time()
            if name == "explicit delta":
                from kdrc.embedding.selection import default_state_kernel

                k = kdrc.StateActionKernel(default_state_kernel(data.next_states), kdrc.Delta())
                cme = kdrc.ConditionalMeanEmbedding(k).fit(data, actions=problem.action_array)
            else:
                cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=problem.action_array)
            r = kdrc.solve(problem, cme, points=grid)
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
            values[name] = (r.values, cme.action_summary()["kernel"])
    same = np.array_equal(values[names[0]][0], values[names[1]][0])
    print(
        f"speed at m = {args.speed_samples}, actions {{0, 1}}: default picks "
        f"{values[names[0]][1]!r}; identical values: {same}; {args.repeats} rounds, "
        f"{args.threads} thread(s)"
    )
    for label, rec in (("wall", times), ("cpu", cpu)):
        med = {k: float(np.median(v)) for k, v in rec.items()}
        for k, v in rec.items():
            print(f"  {label} {k}: {', '.join(f'{t:.2f}' for t in v)} s (median {med[k]:.2f})")
        ratio = med[names[0]] / med[names[1]]
        best = min(rec[names[0]]) / min(rec[names[1]])
        print(f"  {label} ratio default / explicit delta: {ratio:.3f} (medians), {best:.3f} (min)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    p.add_argument("--noise-sd", type=float, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--figure", default="docs/continuous_actions.png")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--speed-samples", type=int, default=7000)
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--skip-speed", action="store_true")
    args = p.parse_args()
    with threadpool_limits(args.threads):
        if not args.skip_accuracy:
            accuracy(args)
        if not args.skip_speed:
            speed(args)


if __name__ == "__main__":
    main()
