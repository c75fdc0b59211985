"""Small gymnasium environments for the tests (tests/test_gym.py, tests/test_docs.py).

``TCLEnv``: the paper's thermostatically controlled load as an environment, with N(0, sd²)
noise: observations Box (1,) in °C, actions Discrete(2) (off / on), states reset uniformly
on the safe set [19, 22].  Its transitions are those of ``kdrc.TCL(noise=norm(0, sd))``,
so a policy's exact safety probability is known (``kdrc.grid_dp``).

``TCLSimulator``: the same dynamics as a plain simulator (``step(states, actions, rng)``),
for ``kdrc validate --system gym_envs:TCLSimulator``.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces
from scipy import stats

from kdrc import TCL

SD = 0.4


class TCLEnv(gymnasium.Env):
    """The TCL as a gymnasium environment (reward 1 per step inside [19, 22])."""

    def __init__(self, sd: float = SD, action_space=None, observation_space=None):
        self.system = TCL(noise=stats.norm(0.0, sd))
        self.observation_space = observation_space or spaces.Box(-100.0, 100.0, (1,), np.float64)
        self.action_space = action_space or spaces.Discrete(2)
        self.x = np.zeros(1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(19.0, 22.0, size=1)
        return self.x.copy(), {}

    def step(self, action):
        a = np.array([[float(action)]])
        self.x = self.system.step(self.x[None, :], a, self.np_random)[0]
        inside = 19.0 <= self.x[0] <= 22.0
        return self.x.copy(), float(inside), False, False, {}


class TCLSimulator:
    """The TCL dynamics as a user simulator: ``step(states, actions, rng)``."""

    state_dim = 1
    action_dim = 1

    def __init__(self):
        self.system = TCL(noise=stats.norm(0.0, SD))

    def step(self, states, actions, rng):
        return self.system.step(states, actions, rng)


class NoStep:
    """Not a simulator: no step method."""


def register() -> None:
    """Register TCLEnv as ``kdrc-tests/TCL-v0`` (100 steps per episode at most)."""
    if "kdrc-tests/TCL-v0" not in gymnasium.registry:
        gymnasium.register("kdrc-tests/TCL-v0", entry_point=TCLEnv, max_episode_steps=100)
