"""A new ambiguity set plugs in from outside the library: defined here, registered, then
used by ``kdrc.solve``, a problem file through ``kdrc solve``, and save / load — with no
edit to ``kdrc.control``, ``kdrc.config`` or the CLI.

The set is a total-variation ball around the embedding's weights on the data's next
states (negative weights clipped, renormalised): ``{q in the simplex : ½‖q − w‖₁ <= ε}``.
Its worst case has a closed form (move ε of mass from the best atoms to the worst one),
checked here against a general-purpose LP solver (cvxpy with Clarabel).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import pytest
from typer.testing import CliRunner

import kdrc
from kdrc.ambiguity import AMBIGUITY_SETS, Bound, WorstCase
from kdrc.cli.app import app


# ---------------------------------------------------------------- the set (30 lines)
def tv_worst(w: np.ndarray, v: np.ndarray, eps: float, sense: str) -> np.ndarray:
    """inf (or sup) of qᵀv over the TV ball of radius eps around each row of w (n, m)."""
    s = 1.0 if sense == "inf" else -1.0
    order = np.argsort(-s * v)  # the atoms the adversary takes mass from first
    ws = w[:, order]
    before = np.cumsum(ws, axis=1) - ws  # mass of the better atoms before each one
    taken = np.clip(eps - before, 0.0, ws)  # taken greedily, at most eps in all
    moved = taken.sum(axis=1)
    return (ws - taken) @ v[order] + moved * v[order[-1]]


@dataclass(frozen=True)
class TVBall:
    radii: tuple[float, ...] = (0.0, 0.1)
    name: str = field(default="tv-ball", init=False)

    def bind(self, cme, actions=None):
        return _BoundTV(cme, tuple(float(r) for r in self.radii))


@dataclass(eq=False)
class _BoundTV(Bound):
    cme: object
    radii: tuple[float, ...]

    def worst_case(self, values, gram, actions, sense, *, support_values=None, needed=None):
        W = np.clip(self.cme.weights(None, actions, gram=gram), 0.0, None)  # (n, M, m)
        W = W / np.maximum(W.sum(axis=2, keepdims=True), 1e-300)
        n, M, _ = W.shape
        out = np.empty((n, M, len(self.radii)))
        for r, eps in enumerate(self.radii):
            out[:, :, r] = tv_worst(W.reshape(n * M, -1), values[:, r], eps, sense).reshape(n, M)
        return WorstCase(out)


# ---------------------------------------------------------------------------- tests
@pytest.fixture
def registered(monkeypatch):
    monkeypatch.setitem(AMBIGUITY_SETS, "tv-ball", TVBall)


@pytest.mark.parametrize("sense", ["inf", "sup"])
def test_tv_worst_case_matches_an_lp_solver(sense):
    # Clarabel's interior point solves this LP to ~1e-8; the closed form is exact
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(12), size=4)
    v = rng.uniform(size=12)
    eps = 0.15
    for i in range(w.shape[0]):
        q = cp.Variable(12, nonneg=True)
        cons = [cp.sum(q) == 1, 0.5 * cp.norm1(q - w[i]) <= eps]
        obj = cp.Minimize(q @ v) if sense == "inf" else cp.Maximize(q @ v)
        lp = cp.Problem(obj, cons).solve(solver=cp.CLARABEL)
        assert tv_worst(w[i : i + 1], v, eps, sense)[0] == pytest.approx(lp, abs=1e-6)


def _problem():
    return kdrc.SafetyProblem(horizon=3, actions=[[0.0], [1.0]], safe_set=kdrc.Box([19.0], [22.0]))


@pytest.fixture(scope="module")
def cme():
    tr = kdrc.sample_transitions(
        kdrc.TCL(),
        300,
        lower=[18.0],
        upper=[23.0],
        seed=1,
        state_names=["temp"],
        action_names=["on"],
    )
    return kdrc.ConditionalMeanEmbedding(regularization=1e-3).fit(tr)


def test_the_new_set_solves_saves_and_loads(cme, registered, tmp_path):
    grid = np.linspace(18.5, 22.5, 9)[:, None]
    res = kdrc.solve(_problem(), cme, TVBall((0.0, 0.1)), points=grid)
    # the last backup by hand, outside the DP: max_a of the clipped, renormalised weights'
    # mass on the safe next states, less eps moved to an unsafe one (mass exists there)
    W = np.clip(cme.weights(grid, _problem().action_array), 0.0, None)
    W = W / W.sum(axis=2, keepdims=True)
    safe = _problem().safe_set.contains(cme.transitions_.next_states)
    inside = _problem().safe_set.contains(grid)
    for r, eps in enumerate((0.0, 0.1)):
        by_hand = np.where(inside, np.clip((W @ safe - eps).max(axis=1), 0, 1), 0.0)
        np.testing.assert_allclose(res.values[r, 2], by_hand, rtol=0, atol=1e-12)
    assert np.all(res.values[1] <= res.values[0] + 1e-12)  # a larger ball, lower values
    res.save(tmp_path / "r")
    back = kdrc.load_result(tmp_path / "r")
    assert back == res and isinstance(back.ambiguity, TVBall)
    np.testing.assert_array_equal(back.value(grid[:3]), res.value(grid[:3]))


def test_the_new_set_in_a_problem_file(cme, registered, tmp_path):
    kdrc.write_transitions_csv(cme.transitions_, tmp_path / "tcl.csv")
    (tmp_path / "p.toml").write_text(
        """
[data]
path = "tcl.csv"
state = ["temp"]
action = ["on"]
next_state = ["temp_next"]
[embedding]
regularization = 0.001
[problem]
type = "safety"
horizon = 3
safe_set = { lower = [19.0], upper = [22.0] }
actions = [[0.0], [1.0]]
[ambiguity]
type = "tv-ball"
radii = [0.0, 0.1]
[output]
grid = { lower = [18.5], upper = [22.5], points = [9] }
"""
    )
    out = CliRunner().invoke(app, ["solve", str(tmp_path / "p.toml"), "--out", str(tmp_path / "o")])
    assert out.exit_code == 0, out.output
    back = kdrc.load_result(tmp_path / "o")
    assert isinstance(back.ambiguity, TVBall) and back.radii == (0.0, 0.1)
    direct = kdrc.solve(_problem(), back.cme, TVBall((0.0, 0.1)), points=back.points)
    np.testing.assert_allclose(back.values, direct.values, rtol=0, atol=1e-12)
    assert 'type = "tv-ball"' in (tmp_path / "o" / "problem.toml").read_text()
