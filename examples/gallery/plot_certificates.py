"""
A safety value to act on: the calibrated set against the truth
==============================================================

The nominal value (the embedding's expectation) is an estimate: it lies above
the true safety probability of its own policy at about half the states. The
``calibrated`` set (:class:`kdrc.Calibrated`) puts a Clopper–Pearson band on
the law of the next value under the embedding's weights at every backup, so
its value is meant to lie *below* the truth at the stated confidence, and no
radius has to be chosen.

This example measures both promises on fresh data sets of the TCL with
N(0, 0.4²) noise, where the exact value of any policy is known (grid DP): how
often the value covers the truth of the policy it returned (coverage), and how
much it gives up (robust / true). It is a small version of
``benchmarks/coverage.py``; the :doc:`certificates page <../certificates>`
has the full table (33 data sets at m = 7000: coverage 1.000, 0.83 × the true
value) and the trust–tightness frontier.
"""

# %%
# Five data sets of 2000 transitions each; the safety problem over 18 transitions.
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

import kdrc

system = kdrc.TCL(noise=stats.norm(0.0, 0.4))
problem = kdrc.SafetyProblem(
    horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
)
points = np.linspace(19.0, 22.0, 31)[:, None]  # all in S
methods = {"nominal": kdrc.Nominal(), "calibrated (0.95)": kdrc.Calibrated(confidence=0.95)}

rows = {name: [] for name in methods}
for seed in range(5):
    data = kdrc.sample_transitions(system, 2000, lower=[19.0], upper=[22.0], seed=100 + seed)
    cme = kdrc.ConditionalMeanEmbedding().fit(data)
    for name, ambiguity in methods.items():
        result = kdrc.solve(problem, cme, ambiguity, points=points)
        # the exact safety probability of the policy this solve returned
        truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=2000, policy=result.policy_fn())
        rows[name].append((result.values[0, 0], truth.value(points)))

# %%
# Coverage (value ≤ truth + 0.005 at each point) and tightness (robust / true).
for name, pairs in rows.items():
    v = np.concatenate([p[0] for p in pairs])
    t = np.concatenate([p[1] for p in pairs])
    ratio = np.mean([p[0].mean() / p[1].mean() for p in pairs])
    print(f"{name:18s} coverage {np.mean(v <= t + 0.005):.3f}   robust / true {ratio:.3f}")

fig, axes = plt.subplots(1, 2, figsize=(10, 4), layout="constrained", sharey=True)
for ax, (name, pairs) in zip(axes, rows.items(), strict=True):
    for v, t in pairs:
        ax.plot(t, v, "o", ms=3, alpha=0.7)
    ax.plot([0, 1], [0, 1], "k-", lw=1, label="value = truth")
    ax.set_title(name)
    ax.set_xlabel("true safety probability of the returned policy")
    ax.legend(loc="upper left", fontsize="small")
axes[0].set_ylabel("computed value")
plt.show()

# %%
# Points above the diagonal are promises broken: the nominal value breaks about
# half of them; the calibrated value sits below the diagonal, lower where the data
# are thin (the edges of S, where fewer transitions inform each backup).
