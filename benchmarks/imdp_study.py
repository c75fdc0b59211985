"""Where construction (b), the interval MDP on cells, loses its value (one data set).

The TCL with N(0, 0.4²) noise, m transitions uniform on S = [19, 22], both actions,
18 stages, 35 output points in S.  On one data set (``benchmarks/coverage.py``'s data
set ``--index``) it reports, per cell count, the mean over the points of

* the optimal value of three *nominal* cell models (no intervals), over the optimal
  true value: the true cell masses at the cell centres (the abstraction alone), the
  CME's masses with negative weights clipped (``weights = "clip"``) and with signed
  weights summed per cell (``"signed"``);
* the robust value of :func:`kdrc.solve_imdp` over the true value of its policy (exact
  grid DP, 2000 cells), for both weight rules, both hulls (``box``, ``points``) and the
  per-interval levels 0.2 (the rule's at confidence 0.95) and 0.999 (intervals of
  almost zero width: what the hull and the discretisation cost by themselves), with
  ``free``: the mean mass 1 − Σ l the adversary may move per backup.

Run:  .venv/bin/python benchmarks/imdp_study.py [--samples 7000] [--cells 30,60]
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy import sparse, stats
from threadpoolctl import threadpool_limits

import kdrc
from kdrc.control.imdp import _cell_index
from kdrc.reference.groundtruth import grid_dp


def cell_model_value(P: np.ndarray, horizon: int) -> np.ndarray:
    """Optimal values of a nominal cell model ``P`` (C, M, C + 1; last: outside)."""
    V = np.ones(P.shape[0])
    for _ in range(horizon):
        V = np.clip((P @ np.append(V, 0.0)).max(axis=1), 0.0, 1.0)
    return V


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--cells", default="30,60")
    p.add_argument("--index", type=int, default=0, help="data set k (seed 1000 + k)")
    args = p.parse_args()
    system = kdrc.TCL(noise=stats.norm(0.0, 0.4))
    lo, hi = np.array([19.0]), np.array([22.0])
    problem = kdrc.SafetyProblem(
        horizon=18, actions=system.actions, safe_set=kdrc.Box((19.0,), (22.0,))
    )
    A = problem.action_array
    grid = np.linspace(19.0, 22.0, 35)[:, None]
    with threadpool_limits(1):
        data = kdrc.sample_transitions(
            system, args.samples, lower=lo, upper=hi, seed=1000 + args.index
        )
        kernel = kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Delta())
        cme = kdrc.ConditionalMeanEmbedding(kernel).fit(data)
        optimum = grid_dp(system, problem, 19.0, 22.0, cells=2000).value(grid)
        for C in (int(c) for c in args.cells.split(",")):
            w = 3.0 / C
            xc = lo + (np.arange(C)[:, None] + 0.5) * w
            edges = 19.0 + w * np.arange(C + 1)
            true_p = np.zeros((C, len(A), C + 1))
            for j, a in enumerate(A):
                mu = system.drift(xc, np.repeat(a[None], C, 0))[:, 0]
                cdf = stats.norm.cdf((edges[None, :] - mu[:, None]) / 0.4)
                true_p[:, j, :C] = np.diff(cdf, axis=1)
                true_p[:, j, C] = 1.0 - true_p[:, j, :C].sum(axis=1)
            succ = _cell_index(data.next_states, lo, hi, (C,))
            succ = np.where(succ < 0, C, succ)
            m = data.next_states.shape[0]
            binner = sparse.csr_matrix((np.ones(m), (succ, np.arange(m))), shape=(C + 1, m))
            clip_p, signed_p = np.zeros_like(true_p), np.zeros_like(true_p)
            negative = []
            for j, (idx, B) in enumerate(cme.weight_blocks(A, gram=cme.query_gram(xc))):
                negative.append(np.abs(np.minimum(B, 0.0)).sum(axis=0).mean())
                W = np.maximum(B, 0.0)
                clip_p[:, j] = (binner[:, idx] @ (W / W.sum(axis=0))).T
                S = np.maximum((binner[:, idx] @ B).T, 0.0)
                signed_p[:, j] = S / S.sum(axis=1, keepdims=True)
            ci = _cell_index(grid, lo, hi, (C,))
            ref = optimum.mean()
            print(
                f"{C} cells: nominal cell models / optimum: true masses "
                f"{cell_model_value(true_p, 18)[ci].mean() / ref:.3f}, clip "
                f"{cell_model_value(clip_p, 18)[ci].mean() / ref:.3f}, signed "
                f"{cell_model_value(signed_p, 18)[ci].mean() / ref:.3f}; negative weight "
                f"mass {np.mean(negative):.3f}",
                flush=True,
            )
            for hull in ("box", "points"):
                for weights in ("clip", "signed"):
                    for level in (0.2, 0.999):
                        spec = kdrc.IntervalMDP(cells=C, level=level, hull=hull, weights=weights)
                        res = kdrc.solve_imdp(problem, cme, spec, points=grid)
                        truth = grid_dp(
                            system, problem, 19.0, 22.0, cells=2000, policy=res.policy_fn()
                        ).value(grid)
                        rob = res.values[0, 0]
                        print(
                            f"  hull {hull:6s} weights {weights:6s} level {level:5g}: "
                            f"coverage {np.mean(rob <= truth + 0.005):.3f}, robust / true "
                            f"{rob.mean() / truth.mean():.3f}, free "
                            f"{res.diagnostics['free_mass_mean']:.3f}",
                            flush=True,
                        )


if __name__ == "__main__":
    main()
