"""
Continuous actions: a thermostat whose power was logged continuously
====================================================================

Logs of a real actuator rarely hold a few exact values: here the TCL's cooling
power ``u`` was recorded as any number in [0, 1] (``kdrc.PowerTCL``, the paper's
load with a continuous power). The controller still chooses from a finite set,
five power levels, written as a box of actions (``actions = { lower, upper,
points }`` in a problem file, :func:`kdrc.action_grid` in Python).

The default action kernel (``kdrc.AutoAction``) sees that the data's actions are
continuous and uses a Gaussian on the power with a leave-one-out length scale, and
the support check confirms that every level has data near it. The values are
compared with the exact optimal safety probability over the same five levels
(:func:`kdrc.grid_dp` on the known model). The :doc:`continuous-actions page
<../continuous-actions>` has the accuracy over several data sets.
"""

# %%
# 3000 transitions, states uniform on S = [19, 22] °C, power uniform on [0, 1].
import matplotlib.pyplot as plt
import numpy as np

import kdrc

system = kdrc.PowerTCL()
data = kdrc.sample_transitions(system, 3000, lower=[19.0], upper=[22.0], seed=0)
print("distinct powers in the data:", np.unique(data.actions).size)

# %%
# Five power levels, the safety problem over 18 transitions, and the fit. The
# problem's actions are given to the fit, so the automatic kernel can check them.
levels = kdrc.action_grid(lower=[0.0], upper=[1.0], points=[5])
problem = kdrc.SafetyProblem(horizon=18, actions=levels, safe_set=kdrc.Box((19.0,), (22.0,)))
cme = kdrc.ConditionalMeanEmbedding().fit(data, actions=problem.action_array)
print("action kernel:", cme.action_kernel_, "length scale:", cme.action_length_scale_)

grid = np.linspace(18.0, 23.0, 35)[:, None]
result = kdrc.solve(problem, cme, points=grid)
support = result.metadata["action_kernel"]["support"]
print("effective count per level:", np.round(support["effective_count"]))

# %%
# The exact answer on the known model, and the error over the points in S.
truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=3000).value(grid)
inside = problem.safe_set.contains(grid)
err = np.abs(result.values[0, 0] - truth)[inside]
print(f"mean abs error in S: {err.mean():.4f}, max {err.max():.4f}")

fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4), layout="constrained")
ax.plot(grid[:, 0], truth, "k-", label="exact (grid DP, known model)")
ax.plot(grid[:, 0], result.values[0, 0], "o", ms=4, label="kdrc, continuous-action data")
ax.axvspan(19.0, 22.0, color="tab:green", alpha=0.1, label="safe set S")
ax.set_xlabel("temperature (°C)")
ax.set_ylabel("safety probability, 18 transitions")
ax.legend(fontsize="small")
kdrc.io.plots.plot_policy(result, ax=bx)
plt.show()

# %%
# A power level the data never came near is refused before any backup, with one
# line that names it: here data logged only at powers up to 0.5.
low = data.actions[:, 0] <= 0.5
partial = kdrc.Transitions(data.states[low], data.actions[low], data.next_states[low])
try:
    kdrc.solve(problem, kdrc.ConditionalMeanEmbedding().fit(partial), points=grid)
except kdrc.InputError as exc:
    print("refused:", exc)
