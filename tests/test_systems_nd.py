"""Multi-dimensional systems (double integrator, CWH), the N-D grid ground truth, and kdrc's
CME + DP against it."""

import numpy as np
import pytest
from scipy import stats
from scipy.integrate import solve_ivp

from kdrc import (
    AdditiveNoiseSystem,
    Box,
    ConditionalMeanEmbedding,
    CostProblem,
    Delta,
    Gaussian,
    MMDBall,
    Nominal,
    QuadraticCost,
    ReachAvoidProblem,
    SafetyProblem,
    StateActionKernel,
    sample_transitions,
    solve,
)
from kdrc.core.errors import InputError, ShapeError
from kdrc.reference.groundtruth import grid_dp, grid_dp_nd, monte_carlo, tensor_grid
from kdrc.reference.systems import (
    CWH,
    SYSTEMS,
    DiagonalGaussian,
    DoubleIntegrator,
    TransitionSampler,
    zoh_discretize,
)

DI = SYSTEMS["double-integrator"]
S2 = DI.safe_set  # [-1, 1]^2
T2 = DI.target  # [-0.25, 0.25]^2: its faces lie on cell edges for 8k cells
H = 8  # transitions


# --------------------------------------------------------------------------- systems


def test_double_integrator_dynamics_and_noise():
    di = DoubleIntegrator(dt=0.5, noise_sd=(0.01, 0.2))
    assert np.allclose(di.A, [[1.0, 0.5], [0.0, 1.0]])
    assert np.allclose(di.B, [[0.125], [0.5]])
    x, a = np.array([[0.2, -0.4]]), np.array([[1.0]])
    assert np.allclose(di.mean_next(x, a), [[0.2 - 0.2 + 0.125, -0.4 + 0.5]])
    w = di.step(np.zeros((40000, 2)), np.zeros((40000, 1)), rng=3)
    assert np.allclose(w.std(axis=0), [0.01, 0.2], rtol=0.02)  # sd of 40000 draws: ±0.4 %
    assert abs(np.corrcoef(w.T)[0, 1]) < 0.03
    assert np.array_equal(di.step(x, a, rng=1), di.step(x, a, rng=1))
    assert DoubleIntegrator(noise_sd=0.3).noise.sd == (0.3, 0.3)
    assert DI(dt=0.1).dt == 0.1
    with pytest.raises(InputError):
        DoubleIntegrator(dt=0.0)
    with pytest.raises(ShapeError):
        DoubleIntegrator(noise_sd=(0.1, 0.1, 0.1))
    with pytest.raises(InputError, match="parameters"):
        DI(bogus=1)


def test_cwh_exact_discretisation_matches_the_ode():
    cwh = CWH()
    x0, u = np.array([12.0, -30.0, 0.2, -0.1]), np.array([0.005, -0.005])
    sol = solve_ivp(
        lambda t, x: cwh.continuous_A @ x + cwh.continuous_B @ u,
        (0.0, cwh.dt),
        x0,
        rtol=1e-12,
        atol=1e-12,
    )
    assert np.allclose(cwh.mean_next(x0, u)[0], sol.y[:, -1], rtol=0, atol=1e-8)
    # no orbit (n -> 0): two decoupled double integrators
    Ad, Bd = zoh_discretize(CWH(mean_motion=1e-9).continuous_A, np.eye(4)[:, 2:], 30.0)
    di = DoubleIntegrator(dt=30.0)
    assert np.allclose(Ad[np.ix_([0, 2], [0, 2])], di.A, atol=1e-6)
    assert np.allclose(Bd[[0, 2], 0], di.B[:, 0], atol=1e-6)
    assert len(cwh.actions) == 5 and cwh.noise.dim == 4


def test_registry_builds_every_system_and_samples_named_data():
    assert set(SYSTEMS) >= {"tcl", "double-integrator", "cwh"}
    for name, spec in SYSTEMS.items():
        system = spec()
        assert system.state_dim == len(spec.state_names) == len(spec.lower) == spec.safe_set.dim
        assert system.action_dim == len(spec.action_names)
        tr = sample_transitions(
            system,
            50,
            lower=spec.lower,
            upper=spec.upper,
            seed=0,
            state_names=spec.state_names,
            action_names=spec.action_names,
        )
        assert tr.state_names == spec.state_names and tr.m == 50, name
        if spec.target is not None:
            assert np.all(np.asarray(spec.target.lower) >= spec.safe_set.lower)
            assert np.all(np.asarray(spec.target.upper) <= spec.safe_set.upper)
    assert SYSTEMS["tcl"](noise_sd=0.4).noise.std() == pytest.approx(0.4)
    with pytest.raises(InputError, match="not both"):
        SYSTEMS["tcl"](noise_sd=0.4, noise_uniform=0.3)
    sampler = TransitionSampler(DI(), 20, DI.lower, DI.upper)
    assert np.array_equal(sampler(4).next_states, sampler(4).next_states)


def test_tensor_grid_order_is_last_coordinate_fastest():
    g = tensor_grid([0.0, 10.0], [1.0, 12.0], [2, 3])
    assert g.tolist() == [[0, 10], [0, 11], [0, 12], [1, 10], [1, 11], [1, 12]]
    assert tensor_grid([0.0], [1.0], 5).shape == (5, 1)
    with pytest.raises(InputError):
        tensor_grid([1.0, 0.0], [0.0, 1.0], 3)


# ---------------------------------------------------------------------- ground truth


def test_grid_dp_nd_of_a_product_system_is_the_product_of_1d_grid_dps():
    """Independent coordinates, one action, a product safe set: the 2-D chain is the
    product of the 1-D chains, so its values are exactly the products (to rounding)."""
    a = np.array([0.9, 1.02])
    b = np.array([0.1, -0.05])
    noise = stats.norm(0.0, 0.08)
    sys2 = AdditiveNoiseSystem(lambda X, U: X * a + b, noise, state_dim=2, action_dim=1)
    sys1 = [AdditiveNoiseSystem(lambda X, U, i=i: X * a[i] + b[i], noise) for i in range(2)]
    lo, hi, cells = (-1.0, -0.5), (1.0, 0.8), (70, 45)
    prob2 = SafetyProblem(horizon=6, actions=[[0.0]], safe_set=Box(lo, hi))
    v2 = grid_dp_nd(sys2, prob2, lo, hi, cells).values
    v1 = [
        grid_dp(
            sys1[i],
            SafetyProblem(horizon=6, actions=[[0.0]], safe_set=Box((lo[i],), (hi[i],))),
            lo[i],
            hi[i],
            cells[i],
        ).values
        for i in range(2)
    ]
    assert np.allclose(v2, v1[0][:, :, None] * v1[1][:, None, :], rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def di_truth():
    """Ground truth of the double integrator, safety and reach-avoid, H = 8, 160² cells.

    Resolution check (done once while writing this test): 80² vs 160² cells differ by at
    most 0.008 (safety) and 0.0035 (reach-avoid) on the test grid, 40² vs 160² by 0.04;
    the error falls about 5× per halving, so at 160² it is about 0.002.
    """
    di = DI()
    problems = {
        "safety": SafetyProblem(horizon=H, actions=di.actions, safe_set=S2),
        "reach-avoid": ReachAvoidProblem(horizon=H, actions=di.actions, safe_set=S2, target=T2),
    }
    truth = {k: grid_dp_nd(di, p, S2.lower, S2.upper, 160) for k, p in problems.items()}
    return di, problems, truth


def test_grid_dp_nd_resolution(di_truth):
    di, problems, truth = di_truth
    pts = tensor_grid([-0.95, -0.95], [0.95, 0.95], [12, 12])
    for kind, p in problems.items():
        coarse = grid_dp_nd(di, p, S2.lower, S2.upper, 80)
        assert np.abs(coarse.value(pts) - truth[kind].value(pts)).max() < 0.012, kind


@pytest.mark.parametrize("kind", ["safety", "reach-avoid"])
def test_grid_dp_nd_agrees_with_monte_carlo_of_its_own_policy(di_truth, kind):
    """The grid's value at x0 against 4000 rollouts of the grid policy on the true system:
    within 4 standard errors plus 0.01 for the grid (the policy is the cell's, the value
    the cell-centre chain's)."""
    di, problems, truth = di_truth
    x0 = tensor_grid([-0.9, -0.9], [0.9, 0.9], [5, 5])
    mc = monte_carlo(di, problems[kind], truth[kind].policy, x0, rollouts=4000, seed=1)
    v = truth[kind].value(x0)
    se = np.maximum(mc.std_error, 1.0 / 4000)
    assert np.all(np.abs(v - mc.estimate) <= 4.0 * se + 0.01)
    assert 0.05 < v.mean() < 0.99  # a non-trivial problem


def test_grid_dp_nd_evaluates_a_given_policy():
    """Evaluation of a fixed feedback policy against Monte Carlo of the same policy."""
    di = DI()
    prob = SafetyProblem(horizon=6, actions=di.actions, safe_set=S2)

    def brake(stage, X):
        return -np.sign(np.round(X[:, 1:2] + 0.5 * X[:, 0:1], 1))

    ev = grid_dp_nd(di, prob, S2.lower, S2.upper, 120, policy=brake)
    assert ev.evaluated
    x0 = np.array([[0.0, 0.0], [0.6, 0.6], [-0.7, 0.2], [0.8, -0.9], [-0.2, 0.95]])
    mc = monte_carlo(di, prob, brake, x0, rollouts=4000, seed=2)
    se = np.maximum(mc.std_error, 1.0 / 4000)
    assert np.all(np.abs(ev.value(x0) - mc.estimate) <= 4.0 * se + 0.02)
    with pytest.raises(InputError, match="not in the problem's action set"):
        grid_dp_nd(di, prob, S2.lower, S2.upper, 20, policy=lambda k, X: X[:, :1] + 5)


def test_grid_dp_nd_cost_problem_against_monte_carlo():
    """A quadratic cost on a wide box (mass leaving it is clamped to the edge cells): the
    grid value against 20000 rollouts of the grid policy, within 4 standard errors plus
    0.01 (the cell-centre error; 60 cells were 0.06 off, 120 cells 0.005)."""
    di = DI()
    c = QuadraticCost((0.0, 0.0), ((1.0, 0.0), (0.0, 0.5)), ((0.1,),))
    prob = CostProblem(horizon=4, actions=di.actions, stage_cost=c, terminal_cost=c)
    g = grid_dp_nd(di, prob, (-3.0, -3.0), (3.0, 3.0), 120)
    x0 = np.array([[0.5, 0.5], [-1.0, 0.3], [0.0, -1.0]])
    mc = monte_carlo(di, prob, g.policy, x0, rollouts=20000, seed=0)
    assert np.all(np.abs(g.value(x0) - mc.estimate) <= 4 * mc.std_error + 0.01)


def test_grid_dp_nd_checks_its_inputs():
    di = DI()
    prob = SafetyProblem(horizon=2, actions=di.actions, safe_set=S2)
    with pytest.raises(InputError, match="does not cover"):
        grid_dp_nd(di, prob, (-0.5, -1.0), (1.0, 1.0), 20)
    with pytest.raises(InputError, match="cells"):
        grid_dp_nd(di, prob, S2.lower, S2.upper, 1)
    with pytest.raises(ShapeError):
        grid_dp_nd(di, prob, (-1.0,), (1.0,), 20)
    res = grid_dp_nd(di, prob, S2.lower, S2.upper, (10, 12))
    assert res.values.shape == (3, 10, 12) and res.points.shape == (120, 2)
    assert np.array_equal(res.value(res.points, stage=2), np.ones(120))
    assert res.policy(0, [[0.0, 0.0], [5.0, 5.0]]).shape == (2, 1)
    assert DiagonalGaussian((0.1, 0.2)).marginals[1].std() == pytest.approx(0.2)


# ------------------------------------------------------- kdrc against the ground truth


@pytest.fixture(scope="module")
def di_cme(di_truth):
    di = di_truth[0]
    tr = sample_transitions(di, 3000, lower=S2.lower, upper=S2.upper, seed=1)
    kernel = StateActionKernel(Gaussian(25.0), Delta())
    return ConditionalMeanEmbedding(kernel, regularization=0.2, bandwidth=None).fit(tr)


# MAE of v0 over the 20 x 20 tensor grid, m = 3000, gamma = 25, lambda = 0.2, H = 8, data
# seeds 1-8: safety 0.011-0.020, reach-avoid 0.017-0.029 (the best constant: 0.087 and
# 0.187).  The error is the estimator's (statistical, ~330 samples per action within a
# kernel length scale of 0.14, plus the kernel's smoothing of the value's steep edges),
# not the ground truth's (about 0.002).  Tolerances: 1.5x the worst seed.
TOL = {"safety": 0.03, "reach-avoid": 0.045}


@pytest.mark.parametrize("kind", ["safety", "reach-avoid"])
def test_cme_dp_matches_2d_ground_truth_on_a_tensor_grid_and_scattered_points(
    di_truth, di_cme, kind
):
    _, problems, truth = di_truth
    grid = tensor_grid([-0.95, -0.95], [0.95, 0.95], [20, 20])
    scattered = np.random.default_rng(0).uniform(-1.0, 1.0, (200, 2))
    res = solve(problems[kind], di_cme, Nominal(), points=np.vstack([grid, scattered]))
    v = res.values[0, 0]
    err_grid = np.abs(v[:400] - truth[kind].value(grid))
    err_scat = np.abs(v[400:] - truth[kind].value(scattered))
    assert err_grid.mean() <= TOL[kind]
    assert err_scat.mean() <= TOL[kind]
    assert np.mean(err_grid > 0.2) <= 0.05  # large errors only on the value's steep edges
    # the DP's values on the grid reshape to the grid
    assert v[:400].reshape(20, 20)[3, 7] == v[3 * 20 + 7]
    # values at scattered points are the same Bellman step as DPResult.value
    assert np.allclose(res.value(scattered)[:, 0], v[400:], rtol=0, atol=1e-12)


def test_robust_values_lie_below_nominal_on_the_2d_system(di_truth, di_cme):
    _, problems, _ = di_truth
    grid = tensor_grid([-0.95, -0.95], [0.95, 0.95], [10, 10])
    res = solve(problems["safety"], di_cme, MMDBall((0.0, 0.02)), points=grid)
    assert np.all(res.values[1] <= res.values[0] + 1e-12)
    assert res.values[1, 0].mean() < res.values[0, 0].mean() - 0.01


# ------------------------------------------------------------------------------ 4-D


def test_cwh_kdrc_policy_by_monte_carlo():
    """4-D: no grid ground truth; the truth is Monte Carlo of a given policy, with a 95 %
    Wilson interval (500 rollouts: half-width <= 0.044).  kdrc's safety policy, learnt
    from 3000 transitions, keeps the chaser in the box (8 transitions) from states where
    a hand-written braking policy shows it can be kept in, and where free drift leaves it.

    Measured (data seeds 0, 1, 2): mean success of kdrc's policy 0.998, 0.94, 0.986
    (braking 1.0, free drift 0.29).  kdrc's own value estimate is conservative here
    (0.65-0.85 where the policy's true value is ~1: 600 samples per action in 4-D), so it
    is not compared."""
    spec = SYSTEMS["cwh"]
    cwh = spec()
    prob = SafetyProblem(horizon=8, actions=cwh.actions, safe_set=spec.safe_set)
    x0 = np.random.default_rng(5).uniform(-0.8, 0.8, (8, 4))[:7] * np.asarray(spec.upper)

    def brake(stage, X):
        u = np.zeros((X.shape[0], 2))
        d = X[:, 2:] + 0.01 * X[:, :2]
        ax = np.argmax(np.abs(d), axis=1)
        u[np.arange(X.shape[0]), ax] = -np.sign(d[np.arange(X.shape[0]), ax]) * cwh.thrust
        return u

    tr = sample_transitions(cwh, 3000, lower=spec.lower, upper=spec.upper, seed=0)
    kernel = StateActionKernel(Gaussian.from_length_scale((12.0, 12.0, 0.12, 0.12)), Delta())
    cme = ConditionalMeanEmbedding(kernel, regularization=3.0, bandwidth=None).fit(tr)
    res = solve(prob, cme, Nominal(), points=x0)
    assert np.all((res.values >= 0) & (res.values <= 1))
    mc = monte_carlo(cwh, prob, res.policy_fn(), x0, rollouts=500, seed=0)
    braking = monte_carlo(cwh, prob, brake, x0, rollouts=500, seed=0)
    drift = monte_carlo(cwh, prob, lambda k, X: np.zeros((X.shape[0], 2)), x0, 500, seed=0)
    assert np.all(mc.upper - mc.lower <= 2 * 0.044 + 1e-9)
    assert braking.estimate.min() >= 0.98  # every initial state can be kept safe
    assert mc.estimate.mean() >= 0.85
    assert mc.estimate.mean() >= drift.estimate.mean() + 0.3
