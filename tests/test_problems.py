"""Problem specifications (kdrc.core.problems): construction, validation, membership.

The independent answers are hand computations (a quadratic form worked out on
paper, membership decided by clipping into the box) and numpy's einsum-free
arithmetic; the tolerances are stated where floating point enters.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.problems import (
    Box,
    CostProblem,
    Predicate,
    QuadraticCost,
    ReachAvoidProblem,
    SafetyProblem,
)

UNIT = Box((0.0, -1.0), (1.0, 2.0))

# ---------------------------------------------------------------------- Box


def test_box_stores_float_tuples_and_compares_by_value():
    b = Box([0, -1], np.array([1, 2]))
    assert b.lower == (0.0, -1.0) and b.upper == (1.0, 2.0)
    assert all(type(v) is float for v in b.lower + b.upper)
    assert b.dim == 2
    assert b == UNIT and hash(b) == hash(UNIT)  # frozen, compared by value
    assert Box(19, 22) == Box((19.0,), (22.0,))  # scalars are 1-D boxes


@pytest.mark.parametrize(
    "lower, upper, error, match",
    [
        ([], [], InputError, "lower is empty"),
        ([0.0], [], InputError, "upper is empty"),
        ([0.0, np.nan], [1.0, 1.0], InputError, r"lower has a non-finite entry: \[0.0, nan\]"),
        ([0.0], [np.inf], InputError, "upper has a non-finite entry"),
        ([0.0, 0.0], [1.0], ShapeError, "box lower has 2 entries, upper has 1"),
        ([0.0, 2.0], [1.0, 1.0], InputError, r"empty box: lower\[1\] = 2.0 > upper\[1\] = 1.0"),
    ],
)
def test_box_validation_errors(lower, upper, error, match):
    with pytest.raises(error, match=match):
        Box(lower, upper)


def test_box_is_closed_edges_and_corners_are_inside():
    lo, hi = np.array(UNIT.lower), np.array(UNIT.upper)
    corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
    assert UNIT.contains(corners).tolist() == [True] * 4
    # one ulp outside any face is outside
    out = np.array(
        [
            [np.nextafter(lo[0], -np.inf), 0.0],
            [np.nextafter(hi[0], np.inf), 0.0],
            [0.5, np.nextafter(lo[1], -np.inf)],
            [0.5, np.nextafter(hi[1], np.inf)],
        ]
    )
    assert UNIT.contains(out).tolist() == [False] * 4
    # a degenerate box (lower == upper) is the single point
    p = Box((1.0,), (1.0,))
    assert p.contains([0.5, 1.0, 1.5]).tolist() == [False, True, False]


def test_box_contains_shapes():
    # 1-D box: a flat array is n points; 2-D box: a flat array of length 2 is one point
    assert Box(0, 1).contains([0.0, 0.5, 2.0]).shape == (3,)
    assert UNIT.contains([0.5, 0.5]).tolist() == [True]
    assert UNIT.contains(np.zeros((0, 2))).shape == (0,)
    with pytest.raises(ShapeError, match="expected dimension 2, got 3"):
        UNIT.contains(np.zeros((4, 3)))
    with pytest.raises(InputError, match="non-finite"):
        UNIT.contains([[np.nan, 0.0]])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-3, 3, allow_nan=False),
            st.floats(-3, 3, allow_nan=False),
        ),
        min_size=1,
        max_size=20,
    )
)
def test_box_membership_equals_invariance_under_clipping(points):
    """Independent formulation: x is in the box iff clipping x into the box leaves it as is."""
    X = np.array(points)
    expected = np.all(np.clip(X, UNIT.lower, UNIT.upper) == X, axis=1)
    assert np.array_equal(UNIT.contains(X), expected)


# ---------------------------------------------------------------- Predicate


def test_predicate_membership_and_its_checks():
    disc = Predicate(lambda X: (X**2).sum(axis=1) <= 1.0, dim=2)
    got = disc.contains([[0.0, 0.0], [1.0, 0.0], [0.8, 0.7], [0.0, -1.5]])
    assert got.tolist() == [True, True, False, False]
    assert got.dtype == bool
    # values that are not booleans are read as truth values
    assert Predicate(lambda X: X[:, 0], dim=1).contains([0.0, 2.0]).tolist() == [False, True]
    with pytest.raises(ShapeError, match="predicate returned the wrong number of values"):
        Predicate(lambda X: np.ones(X.shape[0] + 1, bool), dim=1).contains([0.0, 1.0])
    with pytest.raises(ShapeError, match="expected dimension 2"):
        disc.contains(np.zeros((3, 1)))


# ----------------------------------------------------------------- problems


@pytest.mark.parametrize(
    "actions, shape",
    [
        ([[0.0], [1.0]], (2, 1)),
        ([0.0, 1.0, 2.0], (3, 1)),  # a flat list is a list of scalar actions
        ([[0.0, 1.0]], (1, 2)),  # one action of dimension 2
        (np.array([[0, 0], [1, 0], [0, 1]]), (3, 2)),
    ],
)
def test_action_array_shapes(actions, shape):
    p = SafetyProblem(horizon=2, actions=actions, safe_set=Box(0, 1))
    assert p.action_array.shape == shape and p.action_array.dtype == np.float64
    assert np.array_equal(p.action_array, np.asarray(actions, float).reshape(shape))
    assert p.actions == tuple(map(tuple, p.action_array.tolist()))


@pytest.mark.parametrize(
    "actions, error, match",
    [
        ([], InputError, "empty action set: give at least one action"),
        (np.zeros((2, 1, 1)), ShapeError, r"got shape \(2, 1, 1\)"),
        ([[0.0], [np.nan]], InputError, "actions contain a non-finite value"),
        ([[0.0], [1.0], [0.0]], InputError, "actions contain duplicates"),
    ],
)
def test_bad_action_sets(actions, error, match):
    with pytest.raises(error, match=match):
        SafetyProblem(horizon=2, actions=actions, safe_set=Box(0, 1))


@pytest.mark.parametrize(
    "horizon", [0, -1, 1.5, True, "3", None, float("nan"), float("inf"), -(10**30)]
)
def test_bad_horizons(horizon):
    with pytest.raises(InputError, match=r"horizon must be an integer >= 1 \(number"):
        SafetyProblem(horizon=horizon, actions=[0.0], safe_set=Box(0, 1))


def test_a_huge_integer_horizon_is_an_int_here():
    # the resource guards, not the problem, refuse what cannot be solved
    assert SafetyProblem(horizon=10**30, actions=[0.0], safe_set=Box(0, 1)).horizon == 10**30


def test_integral_float_horizon_is_an_int():
    p = SafetyProblem(horizon=3.0, actions=[0.0], safe_set=Box(0, 1))
    assert p.horizon == 3 and type(p.horizon) is int


def test_problem_kinds_and_required_sets():
    s = Box(0, 4)
    t = Box(1, 2)
    assert SafetyProblem(horizon=1, actions=[0.0], safe_set=s).kind == "safety"
    ra = ReachAvoidProblem(horizon=1, actions=[0.0], safe_set=s, target=t)
    assert ra.kind == "reach-avoid" and ra.target is t and ra.safe_set is s
    with pytest.raises(InputError, match="a safety problem needs a safe_set"):
        SafetyProblem(horizon=1, actions=[0.0])
    for kw in ({"safe_set": s}, {"target": t}, {}):
        with pytest.raises(InputError, match="a reach-avoid problem needs a safe_set and a target"):
            ReachAvoidProblem(horizon=1, actions=[0.0], **kw)
    with pytest.raises(InputError, match="a cost problem needs a stage_cost"):
        CostProblem(horizon=1, actions=[0.0])


def test_cost_problem_stage_and_terminal():
    X = np.array([[1.0, 2.0], [3.0, -1.0], [0.0, 0.0]])
    seen = []

    def stage(states, actions):
        seen.append(actions.copy())
        return states[:, 0] * actions[:, 0] + actions[:, 1]

    p = CostProblem(horizon=2, actions=[[2.0, 5.0], [0.0, 1.0]], stage_cost=stage)
    assert p.kind == "cost"
    np.testing.assert_array_equal(p.stage(X, p.actions[0]), [1 * 2 + 5, 3 * 2 + 5, 5])
    # the one action is repeated for every state
    np.testing.assert_array_equal(seen[0], [[2.0, 5.0]] * 3)
    # no terminal cost means zero; a given one is called on the states
    np.testing.assert_array_equal(p.terminal(X), np.zeros(3))
    q = CostProblem(
        horizon=2, actions=[0.0], stage_cost=stage, terminal_cost=lambda S: S[:, [1]] ** 2
    )
    np.testing.assert_array_equal(q.terminal(X), [4.0, 1.0, 0.0])  # (n, 1) flattened to (n,)


# ------------------------------------------------------------ QuadraticCost


def test_quadratic_cost_against_a_hand_computation():
    c = QuadraticCost(x_ref=(1.0, 2.0), Q=[[2.0, 0.5], [0.5, 1.0]], R=[[3.0]])
    # x = (2, 0): d = x - x_ref = (1, -2); dᵀQd = 2·1 + 2·0.5·(1)(-2) + 1·4 = 4
    # x = (1, 2): d = 0 -> 0;  x = (0, 3): d = (-1, 1): 2 - 1 + 1 = 2
    X = [[2.0, 0.0], [1.0, 2.0], [0.0, 3.0]]
    # the values are small integers and halves: exact in float64
    np.testing.assert_array_equal(c(X), [4.0, 0.0, 2.0])
    # a = 2: aᵀRa = 3·4 = 12, one action for every state
    np.testing.assert_array_equal(c(X, [[2.0]]), [16.0, 12.0, 14.0])
    # one action per state: a = (1, 0, -1) -> + (3, 0, 3)
    np.testing.assert_array_equal(c(X, [[1.0], [0.0], [-1.0]]), [7.0, 0.0, 5.0])


def test_quadratic_cost_without_r_ignores_actions_and_normalises_inputs():
    c = QuadraticCost(x_ref=1.0, Q=2.0)  # scalars: a 1-D state
    assert c.x_ref == (1.0,) and c.Q == ((2.0,),) and c.R is None
    np.testing.assert_array_equal(c([0.0, 1.0, 3.0]), [2.0, 0.0, 8.0])
    np.testing.assert_array_equal(c([0.0, 3.0], [[5.0]]), [2.0, 8.0])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 3), st.integers(1, 2))
def test_quadratic_cost_matches_a_loop_of_dot_products(seed, d, p):
    """Against a per-row numpy computation; the relative 1e-12 is a few roundings of
    sums of d² + p² terms of size O(10)."""
    rng = np.random.default_rng(seed)
    Q, R = rng.normal(size=(d, d)), rng.normal(size=(p, p))
    x_ref = rng.normal(size=d)
    X, A = rng.normal(size=(5, d)), rng.normal(size=(5, p))
    c = QuadraticCost(tuple(x_ref), Q.tolist(), R.tolist())
    want = [(x - x_ref) @ Q @ (x - x_ref) + a @ R @ a for x, a in zip(X, A, strict=True)]
    np.testing.assert_allclose(c(X, A), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "kw, error, match",
    [
        ({"x_ref": (0.0, 0.0), "Q": [[1.0, 0.0]]}, ShapeError, r"Q must be 2x2, got \(1, 2\)"),
        ({"x_ref": (0.0,), "Q": np.eye(2)}, ShapeError, r"Q must be 1x1, got \(2, 2\)"),
        ({"x_ref": (0.0,), "Q": 1.0, "R": [[1.0, 0.0]]}, ShapeError, "R must be square"),
        ({"x_ref": (), "Q": 1.0}, InputError, "x_ref is empty"),
        ({"x_ref": (np.nan,), "Q": 1.0}, InputError, "x_ref has a non-finite entry"),
    ],
)
def test_quadratic_cost_validation(kw, error, match):
    with pytest.raises(error, match=match):
        QuadraticCost(**kw)


def test_quadratic_cost_checks_call_shapes():
    c = QuadraticCost((0.0, 0.0), np.eye(2), np.eye(1))
    with pytest.raises(ShapeError, match="states: expected dimension 2"):
        c(np.zeros((3, 3)))
    with pytest.raises(ShapeError, match="actions: expected dimension 1"):
        c(np.zeros((3, 2)), np.zeros((3, 2)))
