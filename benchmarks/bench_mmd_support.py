"""Time the exact MMD-ball solver on a TCL-like dynamic-programming workload.

The workload is one safety dynamic programme on the support of ``m`` recorded
next states (TCL: 1-D states, Gaussian state kernel ``γ = 100``): the CME
weights of every query ``(x_j⁺, a)`` for ``a ∈ {0, 1}`` come from a product
kernel ``Gaussian × delta`` with ``(K_Y + λ I)⁻¹ k_Y``, the values start as the
indicator of the safe set ``[19, 22]``, and each stage solves ``2 m`` worst-case
problems (the infimum over the MMD ball) and takes ``v ← 1_S · max_a``.  The
previous stage's solution warm-starts the next.

Usage::

    python benchmarks/bench_mmd_support.py [--m 7000] [--stages 3] [--eps 0.05]
        [--threads 2] [--tol 1e-4] [--rank-tol 1e-8] [--anchors 0]

``--anchors N`` certifies all but ``N`` anchor queries per action from the
anchors (``SupportProblem.solve(anchors=N)``); 0 solves every query by column
generation.  It prints the one-off costs (factor, CME weights, projections),
the time per stage and the extrapolated time of the paper's 18-stage horizon.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.linalg as sla
from threadpoolctl import threadpool_limits

from kdrc._mmd_support import SupportProblem, pivoted_cholesky
from kdrc.kernels import Gaussian

ALPHA = float(np.exp(-(5.0 / 60.0) / (2.0 * 2.0)))  # exp(-h / (C R))


def tcl_data(m: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``m`` TCL transitions from states uniform on [19, 22], actions in {0, 1}."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(19.0, 22.0, m)
    a = rng.integers(0, 2, m)
    w = rng.uniform(-0.3608, 0.3608, m)
    xp = ALPHA * x + (1.0 - ALPHA) * (32.0 - 0.7 * 2.0 * 14.0 * a) + w
    return x, a, xp


def cme_weights(x, a, xq, act: int, lam: float, gamma: float) -> np.ndarray:
    """``β(x_q, act) = (K_Y + λ I)⁻¹ k_Y(·, (x_q, act))`` for a Gaussian × delta kernel."""
    m = len(x)
    idx = np.nonzero(a == act)[0]
    K = np.exp(-gamma * (x[idx, None] - x[None, idx]) ** 2)
    cf = sla.cho_factor(K + lam * np.eye(len(idx)))
    B = np.zeros((len(xq), m))
    for sl in range(0, len(xq), 2048):
        k = np.exp(-gamma * (x[idx, None] - xq[None, sl : sl + 2048]) ** 2)
        B[sl : sl + 2048, idx] = sla.cho_solve(cf, k).T
    return B


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--m", type=int, default=7000)
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--eps", type=float, default=0.05)
    ap.add_argument("--lam", type=float, default=1.0)
    ap.add_argument("--gamma", type=float, default=100.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--anchors", type=int, default=0)
    ap.add_argument("--rank-tol", type=float, default=1e-8)
    ap.add_argument("--pool", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    with threadpool_limits(args.threads):
        x, a, xp = tcl_data(args.m, args.seed)
        safe = ((xp >= 19.0) & (xp <= 22.0)).astype(float)
        t0 = time.perf_counter()
        F, _ = pivoted_cholesky(Gaussian(args.gamma), xp, tol=args.rank_tol)
        t_f = time.perf_counter() - t0
        t0 = time.perf_counter()
        betas = [cme_weights(x, a, xp, act, args.lam, args.gamma) for act in (0, 1)]
        t_b = time.perf_counter() - t0
        t0 = time.perf_counter()
        probs = [SupportProblem(B, factor=F, pool_size=args.pool) for B in betas]
        for p in probs:
            p._projection()
        t_p = time.perf_counter() - t0
        print(
            f"m={args.m}  rank={F.shape[1]}  threads={args.threads}  eps={args.eps}  "
            f"tol={args.tol}  anchors={args.anchors or 'none'}"
        )
        print(f"factor {t_f:.2f}s  CME weights {t_b:.2f}s  embeddings+projections {t_p:.2f}s")
        sums = betas[0].sum(axis=1)
        print(
            f"CME weight sums: min {sums.min():.3g} median {np.median(sums):.3g} "
            f"max {sums.max():.3g}"
        )
        v = safe.copy()
        warm = [None, None]
        times = []
        for stage in range(args.stages):
            t0 = time.perf_counter()
            vals = []
            for k, p in enumerate(probs):
                sol = p.solve(
                    v,
                    args.eps,
                    sense="inf",
                    tol=args.tol,
                    warm=warm[k],
                    anchors=args.anchors or None,
                )
                warm[k] = sol
                vals.append(sol.values)
                gap = sol.gap.max()
                rest = sol.restored.mean()
            v = safe * np.maximum(vals[0], vals[1])
            dt = time.perf_counter() - t0
            times.append(dt)
            print(
                f"stage {stage + 1}: {dt:.2f}s  max gap {gap:.2e}  restored {rest:.1%}  "
                f"v(in S) median {np.median(v[safe > 0]):.4f}"
            )
        per = float(np.mean(times[1:])) if len(times) > 1 else times[0]
        total = times[0] + 17 * per + t_p
        print(
            f"mean stage time {per:.2f}s -> 18 stages ~ {total:.1f}s "
            "(incl. projections, excl. factor and CME weights)"
        )


if __name__ == "__main__":
    main()
