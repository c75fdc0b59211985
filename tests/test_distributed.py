"""kdrc.distributed on a LocalCluster with 2 workers: identical to the serial path, the
fitted model shared (not refitted or re-sent per task), single-threaded BLAS on workers."""

import os

import numpy as np
import pytest

pytest.importorskip("distributed")

from kdrc import (
    TCL,
    Box,
    ConditionalMeanEmbedding,
    Delta,
    Gaussian,
    MMDBall,
    SafetyProblem,
    StateActionKernel,
    sample_transitions,
    solve,
)
from kdrc import distributed as kd
from kdrc.core.errors import InputError
from kdrc.reference.systems import SYSTEMS, TransitionSampler

PROBLEM = SafetyProblem(horizon=6, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
POINTS = np.linspace(18.5, 22.5, 17)[:, None]
TIMING = ("fit_seconds", "solve_seconds")


@pytest.fixture(scope="module")
def client():
    with kd.connect(n_workers=2) as c:
        yield c


@pytest.fixture(scope="module")
def data():
    return sample_transitions(TCL(), 600, lower=[19], upper=[22], seed=3)


def _stats(client) -> dict:
    return client.run(kd.worker_stats)


def _same_rows(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            if k in TIMING:
                continue
            if isinstance(x[k], np.ndarray):
                assert np.array_equal(x[k], y[k]), k
            else:
                assert x[k] == y[k], k


def test_workers_run_single_threaded_blas(client):
    stats = _stats(client)
    assert len(stats) == 2
    assert all(s["blas_threads"] == 1 for s in stats.values())
    env = client.run(lambda: os.environ.get("OPENBLAS_NUM_THREADS"))
    assert set(env.values()) == {"1"}


def test_sweep_is_identical_to_serial_and_fits_once_per_configuration(client, data):
    kw = dict(
        radii=(0.0, 0.01, 0.05),
        regularizations=(0.05, 0.5),
        gammas=(50.0, 100.0),
        points=POINTS,
        reference=np.full(POINTS.shape[0], 0.5),
    )
    serial = kd.sweep(data, PROBLEM, scheduler="serial", **kw)
    before = sum(s["fits"] for s in _stats(client).values())
    on_dask = kd.sweep(data, PROBLEM, scheduler=client, **kw)
    after = sum(s["fits"] for s in _stats(client).values())
    _same_rows(serial, on_dask)
    assert len(on_dask) == 2 * 2 * 3  # one row per configuration and radius
    assert after - before == 4  # one fit per configuration: radii share it
    assert [r["radius"] for r in on_dask[:3]] == [0.0, 0.01, 0.05]
    assert {r["gamma_used"] for r in on_dask} == {50.0, 100.0}
    assert on_dask[0]["values"].shape == (POINTS.shape[0],) and "mae" in on_dask[0]
    # robust values fall with the radius
    assert on_dask[2]["mean_value"] < on_dask[0]["mean_value"]


def test_sweep_over_seeds_and_data_sets(client):
    sampler = TransitionSampler(TCL(), 300, (19.0,), (22.0,))
    kw = dict(regularizations=(0.1,), gammas=(100.0,), points=POINTS)
    serial = kd.sweep(sampler, PROBLEM, seeds=[0, 1, 2], scheduler="serial", **kw)
    _same_rows(serial, kd.sweep(sampler, PROBLEM, seeds=[0, 1, 2], scheduler=client, **kw))
    assert [r["seed"] for r in serial] == [0, 1, 2]
    sets = [sampler(s) for s in (0, 1, 2)]
    listed = kd.sweep(sets, PROBLEM, scheduler=client, **kw)
    _same_rows(
        [{k: v for k, v in r.items() if k != "seed"} for r in serial],
        [{k: v for k, v in r.items() if k != "seed"} for r in listed],
    )
    assert [r["dataset"] for r in listed] == [0, 1, 2]


def test_sweep_connects_to_a_scheduler_address(client, data):
    address = client.scheduler.address
    assert address.startswith("tcp://")
    kw = dict(regularizations=(0.1,), gammas=(100.0,), points=POINTS)
    _same_rows(
        kd.sweep(data, PROBLEM, scheduler="serial", **kw),
        kd.sweep(data, PROBLEM, scheduler=address, **kw),
    )


@pytest.fixture(scope="module")
def solved():
    di = SYSTEMS["double-integrator"]
    system = di()
    tr = sample_transitions(system, 900, lower=di.lower, upper=di.upper, seed=0)
    cme = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(25.0), Delta()), regularization=0.2, bandwidth=None
    ).fit(tr)
    problem = SafetyProblem(horizon=5, actions=system.actions, safe_set=di.safe_set)
    return solve(problem, cme, MMDBall((0.0, 0.02)))


def test_blockwise_evaluation_is_identical_and_shares_one_model(client, solved, monkeypatch):
    queries = np.random.default_rng(1).uniform(-1.1, 1.1, (3000, 2))
    # the serial path never fits or factorises anything either
    import kdrc.kernels.lowrank

    def forbidden(*a, **k):
        raise AssertionError("evaluate must not fit or factorise")

    monkeypatch.setattr(ConditionalMeanEmbedding, "fit", forbidden)
    monkeypatch.setattr(kdrc.kernels.lowrank, "factorize_kernel", forbidden)
    serial = kd.evaluate(solved, queries, block_size=250, scheduler="serial")
    before = _stats(client)
    on_dask = kd.evaluate(solved, queries, block_size=250, scheduler=client)
    after = _stats(client)
    assert on_dask.blocks == 12
    assert np.array_equal(serial.values, on_dask.values)
    assert np.array_equal(serial.policy_index, on_dask.policy_index)
    # ... and equal to the DP result's own (all-at-once) evaluation
    assert np.allclose(on_dask.values, solved.value(queries), rtol=0, atol=1e-12)
    assert np.array_equal(on_dask.policy(1), solved.policy(0, queries, radius_index=1))
    # each worker received the fitted model once, and all its blocks used that one copy
    # (the clusters kdrc starts run no active memory manager: its ReduceReplicas policy
    # would drop the broadcast copies, and a worker would fetch the model again)
    assert not client.amm.running()
    blocks = 0
    for w in after:
        assert after[w]["fits"] == before[w]["fits"]
        assert after[w]["unpickled"] - before[w]["unpickled"] <= 1
        new_ids = set(after[w]["factor_ids"]) - set(before[w]["factor_ids"])
        assert len(new_ids) <= 1
        blocks += after[w]["blocks"] - before[w]["blocks"]
    assert blocks == 12
    # terminal stage
    last = kd.evaluate(solved, queries[:10], stage=solved.horizon, scheduler=client)
    assert np.array_equal(last.values[:, 0], solved.problem.safe_set.contains(queries[:10]))


def test_default_scheduler_starts_and_closes_a_local_cluster(data):
    kw = dict(regularizations=(0.1,), gammas=(100.0,), points=POINTS)
    rows = kd.sweep(data, PROBLEM, **kw)  # scheduler=None: a LocalCluster for this call
    _same_rows(kd.sweep(data, PROBLEM, scheduler="serial", **kw), rows)


def test_input_errors(data, solved):
    with pytest.raises(InputError, match="seeds"):
        kd.sweep(TransitionSampler(TCL(), 10, (19.0,), (22.0,)), PROBLEM, scheduler="serial")
    with pytest.raises(InputError, match="seeds are for a data factory"):
        kd.sweep(data, PROBLEM, seeds=[1], scheduler="serial")
    with pytest.raises(InputError, match="regularizations"):
        kd.sweep(data, PROBLEM, regularizations=(-1.0,), scheduler="serial")
    with pytest.raises(InputError, match="scheduler"):
        kd.sweep(data, PROBLEM, scheduler=3)
    with pytest.raises(InputError, match="stage"):
        kd.evaluate(solved, [[0.0, 0.0]], stage=99, scheduler="serial")
    with pytest.raises(InputError, match="reference"):
        kd.sweep(data, PROBLEM, reference=[0.5], scheduler="serial")


# ------------------------------------------- the template embedding and ambiguity set

SMALL = SafetyProblem(horizon=3, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))


@pytest.fixture(scope="module")
def small():
    return sample_transitions(TCL(), 200, lower=[19], upper=[22], seed=5)


def _solved(tr, cme, ambiguity):
    return solve(SMALL, cme.fit(tr), ambiguity, points=POINTS)


def test_sweep_keeps_every_setting_of_the_template_embedding(small):
    """An approximation, the factorisation, a fixed kernel, the seed and the RKHS norm all hold
    at every point: each point is kdrc.solve's result for that embedding and set."""
    from kdrc import Nystrom, RKHSNorm

    kernel = StateActionKernel(Gaussian(60.0), Delta())
    settings = dict(kernel=kernel, bandwidth=None, approximation=Nystrom(rank=15, seed=3))
    template = ConditionalMeanEmbedding(**settings, regularization=0.7, seed=4)
    ball = MMDBall((0.0, 0.3), norm=RKHSNorm(kernel=Gaussian(20.0), regularization=0.5))
    rows = kd.sweep(
        small,
        SMALL,
        embedding=template,
        ambiguity=ball,
        regularizations=(0.05, 0.5),
        points=POINTS,
        scheduler="serial",
    )
    assert [r["regularization"] for r in rows] == [0.05, 0.05, 0.5, 0.5]
    assert [r["radius"] for r in rows] == [0.0, 0.3, 0.0, 0.3]
    for i, lam in enumerate((0.05, 0.5)):
        cme = ConditionalMeanEmbedding(**settings, regularization=lam, seed=4)
        res = _solved(small, cme, ball)
        for r in range(2):
            row = rows[2 * i + r]
            assert row["rank"] == res.cme.rank_ == 2 * 15  # r per action block
            np.testing.assert_allclose(row["values"], res.values[r, 0], rtol=0, atol=1e-12)
            np.testing.assert_array_equal(row["policy_index"], res.policy_index[r, 0])
    # the norm matters (it is not replaced by the default one)
    plain = _solved(
        small, ConditionalMeanEmbedding(**settings, regularization=0.05), MMDBall((0.3,))
    )
    assert not np.allclose(plain.values[0, 0], rows[1]["values"], rtol=0, atol=1e-6)
    assert template.get_params()["regularization"] == 0.7  # the template is not changed


@pytest.mark.parametrize("kind", ["mmd-support", "moment"])
def test_sweep_solves_any_ambiguity_set(small, kind):
    from kdrc import MMDSupport, Moment

    template = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(60.0), Delta()), bandwidth=None, factorization="dense"
    )
    grid = tuple((x,) for x in np.linspace(18.0, 23.0, 15))  # a small support: fast solves
    ambiguity = (
        MMDSupport((0.0, 0.05), support=grid, workers=1) if kind == "mmd-support" else Moment(b=0.1)
    )
    rows = kd.sweep(
        small,
        SMALL,
        embedding=template,
        ambiguity=ambiguity,
        regularizations=(0.1, 1.0),
        points=POINTS,
        scheduler="serial",
    )
    R = len(ambiguity.radii)
    assert len(rows) == 2 * R
    for i, lam in enumerate((0.1, 1.0)):
        cme = ConditionalMeanEmbedding(**{**template.get_params(), "regularization": lam})
        res = _solved(small, cme, ambiguity)
        assert res.cme.rank_ is None  # dense, as the template says
        for r in range(R):
            np.testing.assert_allclose(
                rows[R * i + r]["values"], res.values[r, 0], rtol=0, atol=1e-12
            )


def test_sweep_radii_replace_the_sets_own_and_are_refused_where_it_has_none(small):
    from kdrc import Moment

    kw = dict(regularizations=(0.5,), gammas=(60.0,), points=POINTS, scheduler="serial")
    own = kd.sweep(small, SMALL, ambiguity=MMDBall((0.0, 0.02)), **kw)
    assert [r["radius"] for r in own] == [0.0, 0.02]
    swept = kd.sweep(small, SMALL, ambiguity=MMDBall((0.0, 0.02)), radii=(0.05,), **kw)
    assert [r["radius"] for r in swept] == [0.05]
    with pytest.raises(InputError, match="'moment' has no radii to sweep"):
        kd.sweep(small, SMALL, ambiguity=Moment(), radii=(0.0, 0.1), **kw)
    with pytest.raises(InputError, match="radii must be numbers >= 0 or 'auto'"):
        kd.sweep(small, SMALL, radii="big", **kw)
    with pytest.raises(InputError, match="embedding must be a ConditionalMeanEmbedding"):
        kd.sweep(small, SMALL, embedding=MMDBall(), **kw)
    with pytest.raises(InputError, match="convention"):  # checked before any task runs
        kd.sweep(small, SMALL, embedding=ConditionalMeanEmbedding(convention="x"), **kw)
