"""kdrc.gym: transitions from gymnasium environments and policies rolled out in them;
``kdrc validate --env`` and ``kdrc validate --system package.module:name``.

The independent answers: Pendulum-v1's equations of motion (gymnasium's source) for the
collected transitions and its cost for the returns; hand-computed outcomes on a
deterministic line; the exact grid DP of a policy on the TCL environment (whose
dynamics are kdrc's TCL) for the rollouts' safety estimate.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from conftest import optional
from kdrc import (
    TCL,
    Box,
    ConditionalMeanEmbedding,
    CostProblem,
    InputError,
    ReachAvoidProblem,
    SafetyProblem,
    grid_dp,
    load_policy,
    save_result,
    solve,
)

gymnasium = optional("gymnasium")
from gymnasium import spaces  # noqa: E402

import gym_envs  # noqa: E402
from kdrc.cli.app import app  # noqa: E402
from kdrc.gym import collect, rollout  # noqa: E402

gym_envs.register()
runner = CliRunner()


class LineEnv(gymnasium.Env):
    """x+ = x + a on the integers, a in {-1, 0, 1} (Discrete(3, start=-1)), x_0 = 0;
    reward -|x+|; terminated when |x+| >= ``end``."""

    def __init__(self, end: float = np.inf):
        self.observation_space = spaces.Box(-100.0, 100.0, (1,), np.float64)
        self.action_space = spaces.Discrete(3, start=-1)
        self.end = end

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0.0
        return np.array([self.x]), {}

    def step(self, action):
        self.x += int(action)
        return np.array([self.x]), -abs(self.x), abs(self.x) >= self.end, False, {}


def up(stage, states):
    return np.ones((states.shape[0], 1))


# --------------------------------------------------------------------- collect


def test_collect_pendulum_follows_its_equations_of_motion():
    tr = collect("Pendulum-v1", 450, seed=0)  # episodes of 200 steps: two resets
    assert (tr.m, tr.state_dim, tr.action_dim) == (450, 3, 1)
    assert np.all(np.abs(tr.actions) <= 2.0)
    # gymnasium's Pendulum-v1: g = 10, m = l = 1, dt = 0.05
    th = np.arctan2(tr.states[:, 1], tr.states[:, 0])
    thdot = tr.states[:, 2]
    u = np.clip(tr.actions[:, 0], -2, 2)
    new_thdot = np.clip(thdot + (3 * 10.0 / 2 * np.sin(th) + 3.0 * u) * 0.05, -8, 8)
    new_th = th + new_thdot * 0.05
    expect = np.column_stack([np.cos(new_th), np.sin(new_th), new_thdot])
    np.testing.assert_allclose(tr.next_states, expect, atol=2e-5)  # float32 observations
    # the same seed gives the same data; another seed other data
    again = collect("Pendulum-v1", 450, seed=0)
    np.testing.assert_array_equal(again.states, tr.states)
    np.testing.assert_array_equal(again.actions, tr.actions)
    assert not np.array_equal(collect("Pendulum-v1", 450, seed=1).states, tr.states)


def test_collect_discrete_actions_and_episode_boundaries():
    env = gymnasium.wrappers.TimeLimit(LineEnv(), max_episode_steps=4)
    tr = collect(env, 10, policy=lambda obs: 1, seed=0, state_names=["x"], action_names=["u"])
    # 0->1->2->3->4 | reset 0->1->2->3->4 | 0->1 : no transition from 4 back to 0
    np.testing.assert_array_equal(tr.states[:, 0], [0, 1, 2, 3, 0, 1, 2, 3, 0, 1])
    np.testing.assert_array_equal(tr.next_states[:, 0], [1, 2, 3, 4, 1, 2, 3, 4, 1, 2])
    np.testing.assert_array_equal(tr.actions[:, 0], 1.0)
    rnd = collect(env, 200, seed=3)  # random actions from Discrete(3, start=-1)
    assert set(np.unique(rnd.actions)) == {-1.0, 0.0, 1.0}
    np.testing.assert_array_equal(rnd.next_states - rnd.states, rnd.actions)


def test_unsupported_spaces_are_named():
    dict_obs = gym_envs.TCLEnv(observation_space=spaces.Dict({"t": spaces.Box(0, 1, (1,))}))
    with pytest.raises(InputError, match=r"unsupported observation space Dict\(.*\(Dict\)"):
        collect(dict_obs, 5)
    multi = gym_envs.TCLEnv(action_space=spaces.MultiDiscrete([2, 3]))
    with pytest.raises(InputError, match=r"unsupported action space MultiDiscrete.*Box or a"):
        collect(multi, 5)
    disc_obs = gym_envs.TCLEnv(observation_space=spaces.Discrete(4))
    with pytest.raises(InputError, match="unsupported observation space Discrete"):
        rollout(disc_obs, up, 2, horizon=3)
    with pytest.raises(InputError, match="environment 'NoSuchEnv-v9'"):
        collect("NoSuchEnv-v9", 5)
    with pytest.raises(InputError, match="n must be an integer >= 1"):
        collect("Pendulum-v1", 0)


# --------------------------------------------------------------------- rollout


def test_rollout_outcomes_by_hand():
    env = LineEnv()
    safe = SafetyProblem(horizon=2, actions=[[-1.0], [0.0], [1.0]], safe_set=Box((-2.5,), (2.5,)))
    r = rollout(env, up, 3, seed=0, problem=safe)  # 0, 1, 2: safe
    assert r.kind == "safety" and r.outcomes.tolist() == [1.0] * 3 and r.estimate == 1.0
    assert r.returns.tolist() == [-3.0] * 3 and r.lengths.tolist() == [2] * 3
    unsafe = SafetyProblem(horizon=3, actions=safe.actions, safe_set=safe.safe_set)
    r = rollout(env, up, 4, seed=0, problem=unsafe)  # 0, 1, 2, 3: leaves S at stage 3
    assert r.outcomes.tolist() == [0.0] * 4 and (r.lower, r.upper)[0] == 0.0
    reach = ReachAvoidProblem(
        horizon=4,
        actions=safe.actions,
        safe_set=Box((-5.0,), (5.0,)),
        target=Box((2.0,), (9.0,)),
    )
    r = rollout(env, up, 2, seed=0, problem=reach)
    assert r.kind == "reach-avoid" and r.outcomes.tolist() == [1.0, 1.0]
    cost = CostProblem(
        horizon=3,
        actions=safe.actions,
        stage_cost=lambda X, A: X[:, 0] ** 2 + A[:, 0],
        terminal_cost=lambda X: 10 * X[:, 0],
    )
    r = rollout(env, up, 2, seed=0, problem=cost)  # (0+1) + (1+1) + (4+1) + 10*3
    assert r.kind == "cost" and r.outcomes.tolist() == [38.0, 38.0] and r.estimate == 38.0
    # the env ends the episode at |x| = 2 before stage 3: safety undecided there
    r = rollout(LineEnv(end=2), up, 2, seed=0, problem=unsafe)
    assert np.isnan(r.outcomes).all() and r.decided == 0 and r.estimate is None
    assert r.terminated.all() and r.lengths.tolist() == [2, 2]
    # ... but decided when it has left S first
    tight = SafetyProblem(horizon=3, actions=safe.actions, safe_set=Box((-0.5,), (0.5,)))
    r = rollout(LineEnv(end=2), up, 2, seed=0, problem=tight)
    assert r.outcomes.tolist() == [0.0, 0.0] and r.decided == 2


def test_rollout_refuses_actions_outside_the_space():
    with pytest.raises(InputError, match=r"stage 0: the policy's action \[2.0\] is not in"):
        rollout(LineEnv(), lambda k, X: np.full((1, 1), 2.0), 1, horizon=2)
    with pytest.raises(InputError, match=r"lies outside the env's action space Box"):
        rollout("Pendulum-v1", lambda k, X: np.full((1, 1), 3.0), 1, horizon=2)
    with pytest.raises(InputError, match="needs a horizon"):
        rollout(LineEnv(), up, 1)
    with pytest.raises(InputError, match="episodes must be an integer"):
        rollout(LineEnv(), up, 0, horizon=1)
    wrong = SafetyProblem(horizon=2, actions=[[0.0]], safe_set=Box((0.0, 0.0), (1.0, 1.0)))
    with pytest.raises(InputError, match="observations are 1-D"):
        rollout(LineEnv(), up, 1, problem=wrong)


def test_pendulum_returns_are_its_costs():
    def cost(X, A):
        th = np.arctan2(X[:, 1], X[:, 0])
        return th**2 + 0.1 * X[:, 2] ** 2 + 0.001 * A[:, 0] ** 2

    prob = CostProblem(horizon=25, actions=[[-1.0], [0.5]], stage_cost=cost)
    r = rollout("Pendulum-v1", lambda k, X: np.full((1, 1), 0.5), 5, seed=2, problem=prob)
    np.testing.assert_allclose(r.outcomes, -r.returns, rtol=1e-5)
    assert r.lower < r.estimate < r.upper
    same = rollout("Pendulum-v1", lambda k, X: np.full((1, 1), 0.5), 5, seed=2, problem=prob)
    np.testing.assert_array_equal(same.returns, r.returns)


@pytest.fixture(scope="module")
def tcl_solved(tmp_path_factory):
    """A result solved from data collected in the TCL environment, saved to a folder."""
    tr = collect("kdrc-tests/TCL-v0", 400, seed=0, state_names=["temp"], action_names=["on"])
    prob = SafetyProblem(horizon=5, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
    res = solve(
        prob, ConditionalMeanEmbedding().fit(tr), points=np.linspace(18.5, 22.5, 33)[:, None]
    )
    d = save_result(res, tmp_path_factory.mktemp("gym") / "result", plots=False)
    return res, d


def test_rollout_safety_matches_the_exact_value(tcl_solved, tmp_path):
    # the env's dynamics are TCL(noise=N(0, 0.4²)): the exact safety probability of the
    # exported policy (grid DP of that policy), averaged over the episodes' initial
    # states, is what the rollouts estimate.  1500 episodes: standard error <= 0.013, the
    # check at 4 standard errors (off-by-one errors are caught by hand above).
    res, _ = tcl_solved
    policy = load_policy(res.export_policy(tmp_path / "p.npz"))
    r = rollout("kdrc-tests/TCL-v0", policy, 1500, seed=4, problem=res.problem)
    system = TCL(noise=stats.norm(0.0, gym_envs.SD))
    exact = grid_dp(system, res.problem, 19.0, 22.0, cells=1500, policy=policy)
    p = float(exact.value(r.initial_states, 0).mean())
    se = np.sqrt(p * (1 - p) / r.episodes)
    assert abs(r.estimate - p) <= 4 * se + 2e-3, (r.estimate, p, se)
    assert r.lower <= r.estimate <= r.upper


def test_rollout_takes_a_result(tcl_solved):
    res, _ = tcl_solved
    a = rollout("kdrc-tests/TCL-v0", res, 30, seed=1)
    b = rollout("kdrc-tests/TCL-v0", res.policy_fn(), 30, seed=1, problem=res.problem)
    assert a.horizon == 5 and a.kind == "safety"
    np.testing.assert_array_equal(a.outcomes, b.outcomes)
    header, rows = a.table()
    assert header[0] == "episode" and len(rows) == 30


# ------------------------------------------------------------------------- CLI


def assert_one_line_error(res, *fragments):
    assert res.exit_code == 1, res.output
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in res.output, err
    for f in fragments:
        assert f in err, (f, err)


def test_validate_env(tcl_solved):
    res, d = tcl_solved
    out = runner.invoke(app, ["validate", str(d), "--env", "kdrc-tests/TCL-v0", "--rollouts", "40"])
    assert out.exit_code == 0, out.output
    assert "validation in kdrc-tests/TCL-v0, 40 episodes" in out.stdout
    meta = json.loads((d / "validation-env.json").read_text())
    assert meta["env"] == "kdrc-tests/TCL-v0" and meta["episodes"] == 40
    (row,) = meta["radii"]
    again = rollout("kdrc-tests/TCL-v0", res, 40, seed=0)
    assert row["estimate"] == again.estimate and row["decided"] == 40
    assert row["computed"] == pytest.approx(float(res.value(again.initial_states, 0)[:, 0].mean()))
    assert_one_line_error(
        runner.invoke(app, ["validate", str(d), "--env", "Pendulum-v1"]), "3-D observations"
    )
    assert_one_line_error(
        runner.invoke(app, ["validate", str(d), "--env", "Nope-v0"]), "environment 'Nope-v0'"
    )
    assert_one_line_error(
        runner.invoke(app, ["validate", str(d), "--env", "Pendulum-v1", "--system", "tcl"]),
        "--env: give no --system",
    )


def test_validate_user_simulator(tcl_solved, monkeypatch):
    from kdrc.validation import plan_validation

    res, d = tcl_solved
    args = ["validate", str(d), "--rollouts", "30", "--seed", "2", "-q"]
    out = runner.invoke(app, [*args, "--system", "gym_envs:TCLSimulator"])
    assert out.exit_code == 0, out.output
    lines = (d / "validation.csv").read_text().splitlines()
    assert len(lines) == 1 + 33
    # what the library computes with the same simulator (Monte Carlo only)
    plan = plan_validation(res, gym_envs.TCLSimulator(), rollouts=30)
    assert plan.solver is None and "Monte Carlo only" in plan.exact
    _, rows = plan.run(seed=2).table()
    got = [line.split(",") for line in lines[1:]]
    np.testing.assert_array_equal(
        np.array([[float(c) for c in r[:6]] for r in got]), np.array(rows, dtype=float)[:, :6]
    )
    assert all(r[6] == "" and r[7] == "" for r in got)  # no exact values
    assert_one_line_error(
        runner.invoke(app, [*args, "--system", "no_such_module_x:Sim"]),
        "cannot import module 'no_such_module_x'",
        "ModuleNotFoundError",
    )
    assert_one_line_error(
        runner.invoke(app, [*args, "--system", "gym_envs:NoStep"]), "has no method step"
    )
    assert_one_line_error(
        runner.invoke(app, [*args, "--system", "gym_envs:Missing"]), "has no 'Missing'"
    )
    assert_one_line_error(runner.invoke(app, [*args, "--system", "pendulum"]), "not a built-in")
    assert_one_line_error(
        runner.invoke(app, [*args, "--system", "gym_envs:TCLSimulator", "--noise-sd", "0.1"]),
        "built-in systems only",
    )


def test_validate_env_on_pendulum(tmp_path):
    # a classic-control env end to end: data from Pendulum-v1 with three torques, a
    # safety problem (|ω| <= 6), the result saved, then `kdrc validate --env Pendulum-v1`
    torques = np.array([-2.0, 0.0, 2.0], dtype=np.float32)
    pick = np.random.default_rng(0)
    tr = collect("Pendulum-v1", 300, policy=lambda o: torques[pick.integers(3)][None], seed=0)
    prob = SafetyProblem(
        horizon=3, actions=[[-2.0], [0.0], [2.0]], safe_set=Box((-1.0, -1.0, -6.0), (1.0, 1.0, 6.0))
    )
    res = solve(prob, ConditionalMeanEmbedding().fit(tr), points=tr.states[:5])
    d = save_result(res, tmp_path / "pendulum", plots=False)
    out = runner.invoke(app, ["validate", str(d), "--env", "Pendulum-v1", "--rollouts", "6"])
    assert out.exit_code == 0, out.output
    (row,) = json.loads((d / "validation-env.json").read_text())["radii"]
    again = rollout("Pendulum-v1", res, 6, seed=0)
    assert row["estimate"] == again.estimate and row["mean_return"] == pytest.approx(
        float(again.returns.mean())
    )
    assert 0.0 <= row["lower"] <= row["estimate"] <= row["upper"] <= 1.0
