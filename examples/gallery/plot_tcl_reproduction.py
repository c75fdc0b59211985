"""
The paper's TCL experiment, against the exact answer
====================================================

A thermostatically controlled load (the paper's example): the room temperature
follows ``x+ = α x + (1 − α)(θ − η R P a) + ω``, with the cooling load off
(``a = 0``: the room warms towards the ambient θ = 32 °C) or on (``a = 1``: it
cools). The task is to keep it in S = [19, 22] °C for 90 minutes, 18
five-minute transitions, and the value is the probability of doing so.

kdrc learns the transition law from recorded transitions alone. This example
solves the safety problem twice from the same data, with the paper's settings
(sum kernel, γ = 100, λ = 200, raw weights) and with kdrc's defaults (product
kernel, λ and bandwidth by leave-one-out, normalised weights), each for the
paper's MMD radii ε ∈ {0, 0.01, 0.05}, and compares both with the exact optimal
safety probability, computed by dynamic programming on a fine grid with the
true transition law (:func:`kdrc.grid_dp`).

This is the paper's size, m = 7000 transitions (under a minute on a
2-core machine). ``kdrc reproduce tcl`` (or ``make demo``) runs the same experiment
with the moment-set baseline of Yang (2018) as well, and writes its files; the
:doc:`accuracy study <../accuracy>` gives the evidence behind the defaults.
"""

# %%
# Data: transitions from states uniform on S, actions uniform on {0, 1}, and the
# authors' noise (a normal with sd 6.25 truncated to ±0.3608 °C).
import matplotlib.pyplot as plt
import numpy as np

import kdrc

system = kdrc.TCL()
m = 7000  # the paper's size
data = kdrc.sample_transitions(system, m, lower=[19.0], upper=[22.0], seed=0)
print(data.m, "transitions; first rows (x, a, x+):")
print(np.column_stack([data.states[:3], data.actions[:3], data.next_states[:3]]))

# %%
# The problem, the two embeddings and the solves. Every radius is solved in the
# same pass.
problem = kdrc.SafetyProblem(
    horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
)
grid = np.linspace(18.0, 23.0, 35)[:, None]  # the paper's 35 output points
radii = (0.0, 0.01, 0.05)

paper = kdrc.ConditionalMeanEmbedding(
    kernel=kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.CubicSpline(), "sum"),
    regularization=200.0,
    bandwidth="fixed",
    normalize=False,
).fit(data)
defaults = kdrc.ConditionalMeanEmbedding().fit(data)
print(
    f"defaults chose λ = {defaults.regularization_:.3g} and, inside k_Y, "
    f"γ = {defaults.kernel_.state.gamma:.3g}"
)

results = {
    "paper's settings": kdrc.solve(problem, paper, kdrc.MMDBall(radii), points=grid),
    "kdrc defaults": kdrc.solve(problem, defaults, kdrc.MMDBall(radii), points=grid),
}

# %%
# The exact answer: the same problem solved on 4000 cells with the true
# transition law.
truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=4000)
true_v0 = truth.value(grid)  # stage-0 value at the output points (0 outside S)
inside = (grid[:, 0] >= 19.0) & (grid[:, 0] <= 22.0)

for name, result in results.items():
    err = np.abs(result.values[0, 0] - true_v0)[inside].mean()
    print(f"{name:>17}: mean |v0 - truth| over S at ε = 0: {err:.3f}")

# %%
# The value functions. The paper's settings give values far below one inside
# S (the plateau of the paper's figure); the truth is about one there, and the
# defaults follow it. Larger radii lower the robust values, as they should.
fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
for ax, (name, result) in zip(axes, results.items(), strict=True):
    ax.axvspan(19, 22, color="0.92", label="safe set S")
    ax.plot(grid[:, 0], true_v0, "k--", lw=1.5, label="exact optimum")
    for i, eps in enumerate(result.radii):
        ax.plot(grid[:, 0], result.values[i, 0], marker=".", label=f"ε = {eps:g}")
    ax.set_title(name)
    ax.set_xlabel("temperature x₀ (°C)")
axes[0].set_ylabel("safety probability, stage 0")
axes[1].legend(loc="lower center", fontsize=8)
fig.tight_layout()
plt.show()

# %%
# The policy of the defaults at ε = 0, per stage: cool (a = 1, red) near the
# upper bound of S, let the room warm (a = 0, blue) near the lower one. Where
# both actions keep the room in S with probability about one the choice
# matters little, and the policy alternates there.
fig, ax = plt.subplots(figsize=(6, 3))
policy = results["kdrc defaults"].policy_index[0]  # (stages, points)
ax.imshow(
    policy,
    aspect="auto",
    origin="lower",
    cmap="coolwarm",
    extent=(grid[0, 0], grid[-1, 0], -0.5, problem.horizon - 0.5),
)
ax.set_xlabel("temperature (°C)")
ax.set_ylabel("stage")
ax.set_title("action (red: load on, a = 1)")
fig.tight_layout()
plt.show()
