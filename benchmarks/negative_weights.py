"""Negative CME weights: what clipping them to 0 and renormalising does (issue 14 study).

On the TCL row of ``benchmarks/accuracy.py`` (N(0, 0.4²) noise unless ``--row``, m = 7000,
18 transitions, library defaults), for each fresh data set: the explicit weight
matrices ``β(x, a)`` at the data's next states, the 35 output points and ``--cells``
policy cells are formed once; the dynamic programme is run with them as they are
(which must equal ``kdrc.solve``; checked) and with ``β⁺ = max(β, 0) / Σ max(β, 0)``.
Per variant: the MAE and signed error over the output points in S against the exact
value (``kdrc.grid_dp``, 3000 cells); the share of points in S where the nominal value is
*not above* the true value of its own policy (``kdrc.grid_dp(policy=...)`` of the
estimator's greedy policy on the policy cells — the share where the estimate is not
optimistic); and the mean true value of that policy over S (the ratio clipped/plain is
the cost of clipping in actual safety).  Also the share of the weights' absolute mass
that is negative, at the output points.

Run:  python benchmarks/negative_weights.py [--datasets 10] [--samples 7000] [--row tcl-normal]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

import kdrc
from accuracy import ROWS, ground_truth, make_case


def explicit_dp(problem, W: np.ndarray, m: int, terms) -> tuple[np.ndarray, np.ndarray]:
    """The safety DP with explicit weights ``W`` (n, M, m) at n query states whose first m
    rows are the data's next states: stage-0 values (n,) and the policy (N, n)."""
    N = problem.horizon
    v = terms.terminal.astype(float)
    pol = np.empty((N, W.shape[0]), dtype=np.int64)
    for k in range(N - 1, -1, -1):
        q = W @ v[:m]  # (n, M)
        q = problem.q_values(q, terms)
        best, j = problem.best(q)
        v = problem.stage_values(best, terms)
        pol[k] = j
    return v, pol


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", type=int, default=10)
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--seed0", type=int, default=1)
    p.add_argument("--cells", type=int, default=1500, help="policy-evaluation cells")
    p.add_argument("--row", default="tcl-normal", choices=[r for r in ROWS if r != "di"])
    args = p.parse_args(argv)
    case = make_case(args.row, args.samples)
    problem, system = case.problem, case.system
    acts = problem.action_array
    inside = problem.safe_set.contains(case.points)
    t_all = time.perf_counter()
    out: dict[str, list] = {k: [] for k in ("mae", "signed", "not_above", "policy_value")}
    neg_share = []
    with threadpool_limits(1):
        truth = ground_truth(case, 0)
        edges = np.linspace(case.lower[0], case.upper[0], args.cells + 1)
        centres = (0.5 * (edges[:-1] + edges[1:]))[:, None]
        for i in range(args.datasets):
            seed = args.seed0 + i
            data = kdrc.sample_transitions(
                system, case.samples, lower=case.lower, upper=case.upper, seed=seed
            )
            cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=acts)
            m = data.m
            G = case.points.shape[0]
            Q = np.vstack([data.next_states, case.points, centres])
            terms = problem.terms(Q)
            W = cme.weights(Q, acts)  # (n, M, m), normalised
            Wout = W[m : m + G]
            neg_share.append(float(np.abs(np.minimum(Wout, 0)).sum() / np.abs(Wout).sum()))
            ref = kdrc.solve(problem, cme, points=case.points).values[0, 0]
            row = {}
            for name, B in (("plain", W), ("clipped", None)):
                if B is None:
                    B = np.maximum(W, 0.0)
                    B /= np.maximum(B.sum(axis=2, keepdims=True), 1e-300)
                v, pol = explicit_dp(problem, B, m, terms)
                if name == "plain":
                    assert np.allclose(v[m : m + G], ref, atol=1e-8), "explicit DP != kdrc.solve"
                est = v[m : m + G]
                cell_pol = pol[:, m + G :]

                def policy(stage, states, cell_pol=cell_pol):
                    j = np.clip(
                        np.floor((states[:, 0] - edges[0]) / (edges[-1] - edges[0]) * args.cells),
                        0,
                        args.cells - 1,
                    ).astype(int)
                    return acts[cell_pol[stage, j]]

                ev = kdrc.grid_dp(
                    system, problem, case.lower[0], case.upper[0], cells=args.cells, policy=policy
                ).value(case.points)
                err = (est - truth)[inside]
                row[name] = (
                    float(np.abs(err).mean()),
                    float(err.mean()),
                    float(np.mean(est[inside] <= ev[inside] + 1e-12)),
                    float(ev[inside].mean()),
                )
            for k, key in enumerate(("mae", "signed", "not_above", "policy_value")):
                out[key].append((row["plain"][k], row["clipped"][k]))
            print(
                f"seed {seed}: negative mass {neg_share[-1]:.3f}; plain MAE {row['plain'][0]:.4f} "
                f"sign {row['plain'][1]:+.4f} not-above {row['plain'][2]:.2f}; clipped MAE "
                f"{row['clipped'][0]:.4f} sign {row['clipped'][1]:+.4f} not-above "
                f"{row['clipped'][2]:.2f}; policy value ratio "
                f"{row['clipped'][3] / row['plain'][3]:.4f}",
                flush=True,
            )
            del W
    A = {k: np.asarray(v) for k, v in out.items()}
    print()
    print(f"{case.label}, m = {case.samples}, {args.datasets} data sets (seeds {args.seed0}..)")
    print(f"negative share of the weights' absolute mass: {np.mean(neg_share):.3f}")
    print("| weights | MAE over S | signed error | share not above its policy's truth |")
    print("|---|---|---|---|")
    for c, name in enumerate(("as fitted", "clipped + renormalised")):
        print(
            f"| {name} | {A['mae'][:, c].mean():.4f} ± {A['mae'][:, c].std(ddof=1):.4f} | "
            f"{A['signed'][:, c].mean():+.4f} ± {A['signed'][:, c].std(ddof=1):.4f} | "
            f"{A['not_above'][:, c].mean():.2f} |"
        )
    ratio = A["policy_value"][:, 1] / A["policy_value"][:, 0]
    print(
        f"true value of the clipped policy / the plain one, mean over S: {ratio.mean():.4f} "
        f"(range {ratio.min():.4f}–{ratio.max():.4f}); {time.perf_counter() - t_all:.0f} s"
    )


if __name__ == "__main__":
    main()
