"""
A 2-D system: reach a target with a double integrator
=====================================================

A sampled double integrator, state x = (position p, velocity v), acceleration
a ∈ {−1, 0, 1}, period 0.25 s and Gaussian noise on both coordinates
(:class:`kdrc.DoubleIntegrator`). The task is *reach-avoid*: bring the state
into the target T = [−0.2, 0.2]² within 12 transitions (3 s) while staying in
the safe box S = [−1, 1]²; the value is the probability of doing so.

kdrc learns from 3000 recorded transitions with its default embedding, and
the result is checked against the exact optimum, computed by dynamic
programming on a 100 × 100 grid with the true transition law
(:func:`kdrc.grid_dp_nd`), and against Monte Carlo rollouts of kdrc's own
policy on the true system (:func:`kdrc.monte_carlo`).
"""

# %%
import matplotlib.pyplot as plt
import numpy as np

import kdrc

system = kdrc.DoubleIntegrator()
data = kdrc.sample_transitions(system, 3000, lower=[-1.0, -1.0], upper=[1.0, 1.0], seed=0)

problem = kdrc.ReachAvoidProblem(
    horizon=12,
    actions=system.actions,
    safe_set=kdrc.Box((-1.0, -1.0), (1.0, 1.0)),
    target=kdrc.Box((-0.2, -0.2), (0.2, 0.2)),
)

# %%
# Fit and solve, nominal (ε = 0) and robust (ε = 0.05), on a 31 × 31 output grid.
cme = kdrc.ConditionalMeanEmbedding().fit(data)
grid = kdrc.tensor_grid([-1.0, -1.0], [1.0, 1.0], [31, 31])  # last coordinate fastest
result = kdrc.solve(problem, cme, kdrc.MMDBall(radii=(0.0, 0.05)), points=grid)
print("values:", result.values.shape, "(radii, stages, points)")

# %%
# The exact optimum on 100 × 100 cells (T's faces fall on cell edges).
truth = kdrc.grid_dp_nd(system, problem, [-1.0, -1.0], [1.0, 1.0], [100, 100])
true_v0 = truth.value(grid)
err = np.abs(result.values[0, 0] - true_v0)
worst = grid[np.argmax(err)]
print(f"mean |v0 - exact| over the grid: {err.mean():.3f}")
print(f"largest: {err.max():.3f}, at x = {worst} (the edge of S, where the value jumps)")

# %%
# Monte Carlo: kdrc's ε = 0 policy rolled out 1000 times on the true system from
# a few starts. The rollouts estimate the true value of kdrc's policy (no policy
# beats the exact optimum, up to the rollouts' sampling error); kdrc's own value
# is its estimate of that from the data, here within about 0.03.
starts = np.array([[-0.8, 0.5], [0.6, -0.6], [-0.5, -0.5], [0.0, 0.9]])
mc = kdrc.monte_carlo(system, problem, result.policy_fn(0), starts, rollouts=1000, seed=1)
for x0, computed, rolled, exact in zip(
    starts, result.value(starts)[:, 0], mc.estimate, truth.value(starts), strict=True
):
    print(f"x0 = {x0}: kdrc {computed:.3f}, rollouts {rolled:.3f}, exact optimum {exact:.3f}")

# %%
# The value functions: kdrc (ε = 0 and ε = 0.05) beside the exact optimum, and
# the stage-0 policy (the acceleration kdrc chooses).
shape = (31, 31)
P = grid[:, 0].reshape(shape)
V = grid[:, 1].reshape(shape)
panels = [
    ("kdrc, ε = 0", result.values[0, 0]),
    ("kdrc, ε = 0.05", result.values[1, 0]),
    ("exact optimum", true_v0),
]
fig, axes = plt.subplots(1, 4, figsize=(14, 3.6), layout="constrained")
for ax, (title, z) in zip(axes, panels, strict=False):
    cs = ax.contourf(P, V, z.reshape(shape), levels=np.linspace(0, 1, 11), cmap="viridis")
    ax.add_patch(plt.Rectangle((-0.2, -0.2), 0.4, 0.4, fill=False, ec="w", lw=1.5))
    ax.set_title(title)
    ax.set_xlabel("position p")
axes[0].set_ylabel("velocity v")
fig.colorbar(cs, ax=axes[:3], shrink=0.9, label="reach-avoid probability")
actions = np.asarray(system.actions)[:, 0]
im = axes[3].pcolormesh(
    P,
    V,
    actions[result.policy_index[0, 0]].reshape(shape),
    cmap="coolwarm",
    vmin=-1,
    vmax=1,
    shading="nearest",
)
axes[3].set_title("stage-0 acceleration (ε = 0)")
axes[3].set_xlabel("position p")
fig.colorbar(im, ax=axes[3], ticks=[-1, 0, 1])
plt.show()
