"""
From a gymnasium environment to a deployed policy, and back
===========================================================

The loop a robotics or building-control engineer runs: record transitions from an
environment, solve, export the policy as a standalone file, load it with numpy
alone, and run it back in the environment.

The environment here is the paper's thermostat written as a ``gymnasium.Env``
(observation: the temperature, a ``Box``; action: off or on, a ``Discrete(2)``),
with N(0, 0.4²) noise. Because its dynamics are known, the policy's true safety
probability can also be computed exactly (:func:`kdrc.grid_dp`), so the rollouts
can be checked against it.
"""

# %%
# The environment.
import tempfile
from pathlib import Path

import gymnasium
import matplotlib.pyplot as plt
import numpy as np
from gymnasium import spaces
from scipy import stats

import kdrc
from kdrc.gym import collect, rollout


class Thermostat(gymnasium.Env):
    """The TCL as an environment; episodes start uniformly in [19, 22] °C."""

    def __init__(self):
        self.system = kdrc.TCL(noise=stats.norm(0.0, 0.4))
        self.observation_space = spaces.Box(-100.0, 100.0, (1,), np.float64)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(19.0, 22.0, size=1)
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.system.step(self.x[None, :], np.array([[float(action)]]), self.np_random)[0]
        return self.x.copy(), float(19.0 <= self.x[0] <= 22.0), False, False, {}


env = Thermostat()

# %%
# 4000 transitions with random actions; no transition crosses an episode's end.
data = collect(env, 4000, seed=0, state_names=["temp"], action_names=["on"])
print(data.m, "transitions; actions seen:", np.unique(data.actions))

# %%
# Solve the safety problem (stay in S for 18 transitions) and export the policy.
problem = kdrc.SafetyProblem(
    horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
)
grid = np.linspace(18.0, 23.0, 101)[:, None]
result = kdrc.solve(problem, kdrc.ConditionalMeanEmbedding().fit(data), points=grid)
path = Path(tempfile.mkdtemp()) / "thermostat-policy.npz"  # where your controller reads it
result.export_policy(path)

# %%
# The controller side: load the file (numpy only) and run it in the environment.
policy = kdrc.load_policy(path)
print(policy)
report = rollout(env, policy, episodes=400, seed=1, problem=problem)
print(f"safe in {report.estimate:.3f} of 400 episodes ({report.lower:.3f}–{report.upper:.3f})")

# %%
# Checked against the exact safety probability of the same policy on the known model
# (grid DP of the exported policy), averaged over the episodes' starting states. The
# rollouts and the exact value agree within the rollouts' interval. kdrc's own
# (nominal) estimate from the data lies above both: a nominal value is an estimate,
# not a bound, and its error has a sign (the optimiser's curse of the max over
# actions). A value that covers the truth needs a calibrated ambiguity set.
starts = np.array([ep[0] for ep in report.initial_states])[:, None]
exact = kdrc.grid_dp(env.system, problem, 19.0, 22.0, cells=2000, policy=policy)
print(
    f"exact, over the same starts: {exact.value(starts).mean():.3f}; "
    f"kdrc's own estimate: {result.value(starts)[:, 0].mean():.3f}"
)

fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
ax.plot(grid[:, 0], result.values[0, 0], label="kdrc value (from the data)")
ax.plot(grid[:, 0], exact.value(grid), "k--", label="exact value of the exported policy")
ax.axvspan(19.0, 22.0, color="tab:green", alpha=0.1, label="safe set S")
ax.set_xlabel("temperature (°C)")
ax.set_ylabel("safety probability")
ax.legend(fontsize="small")
plt.show()
