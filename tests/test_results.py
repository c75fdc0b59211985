"""Result folders: save → load → equal, atomic writes, refusing to overwrite, plots."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy import stats

import kdrc
from kdrc import (
    TCL,
    AdditiveNoiseSystem,
    Box,
    ConditionalMeanEmbedding,
    CostProblem,
    Gaussian,
    MMDBall,
    MMDSupport,
    QuadraticCost,
    SafetyProblem,
    StateActionKernel,
    load_result,
    results_equal,
    sample_transitions,
    save_result,
    solve,
)
from kdrc.control.store import OWN_FILES, values_csv_chunks, values_table
from kdrc.core.errors import ResultError
from kdrc.io.folders import MANIFEST
from kdrc.io.plots import new_figure, plot_policy, plot_values
from kdrc.io.tables import table_csv

GRID = np.linspace(18.0, 23.0, 15)[:, None]
PROBLEM = SafetyProblem(horizon=6, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))


@pytest.fixture(scope="module")
def transitions():
    return sample_transitions(
        TCL(), 200, lower=[19.0], upper=[22.0], seed=0, state_names=("temp",), action_names=("on",)
    )


@pytest.fixture(scope="module")
def result(transitions):
    cme = ConditionalMeanEmbedding().fit(transitions)
    return solve(PROBLEM, cme, MMDBall((0.0, 0.02)), points=GRID)


def _files(d):
    return sorted(p.name for p in d.iterdir())


def test_round_trip_is_equal_and_usable(result, tmp_path):
    d = save_result(result, tmp_path / "res")
    assert set(_files(d)) == {
        "values.csv",
        "result.npz",
        "problem.toml",
        "metadata.json",
        "value_function.png",
        "policy.png",
        "transitions.csv",
        MANIFEST,
    }
    back = load_result(d)
    assert back == result and result == back
    assert results_equal(back, result)
    # the embedding was restored, not refitted: the chosen λ and γ, and the selection itself
    assert back.cme.get_params() == result.cme.get_params()
    assert back.cme.selection_ == result.cme.selection_ is not None
    x = np.linspace(18.5, 22.5, 9)[:, None]
    for k in range(PROBLEM.horizon):
        np.testing.assert_array_equal(back.policy(k, x), result.policy(k, x))
        np.testing.assert_array_equal(back.value(x, k), result.value(x, k))
    # plotting works on the loaded result
    _, ax = new_figure()
    assert back.plot(ax=ax) is ax
    _, ax = new_figure()
    assert back.plot_policy(ax=ax) is ax
    # the written problem file solves to the same result
    again = kdrc.solve_config(d / "problem.toml")
    np.testing.assert_allclose(again.values, result.values, rtol=0, atol=1e-12)


def test_method_save_and_metadata(result, tmp_path):
    d = result.save(tmp_path / "r", metadata={"note": "hi"})
    meta = json.loads((d / "metadata.json").read_text())
    for key in ("kdrc_version", "created", "saved", "seed", "solve_seconds", "config", "note"):
        assert key in meta, key
    assert meta["config"]["embedding"]["regularization"] == pytest.approx(
        result.cme.regularization_
    )
    manifest = json.loads((d / MANIFEST).read_text())
    assert manifest["format"] == "kdrc-result" and "result.npz" in manifest["files"]


def test_values_csv_layout(result, tmp_path):
    header, rows = values_table(result)
    assert header == ["radius", "stage", "temp", "value", "on"]
    R, N1, G = result.values.shape
    assert len(rows) == R * N1 * G
    first = rows[0]
    assert first[:3] == [0.0, 0, 18.0]
    assert first[4] == result.problem.actions[result.policy_index[0, 0, 0]][0]
    last = rows[-1]
    assert last[1] == N1 - 1 and last[4] is None  # no decision at the terminal stage
    d = save_result(result, tmp_path / "r")
    lines = (d / "values.csv").read_text().splitlines()
    assert lines[0] == "radius,stage,temp,value,on"
    assert len(lines) == 1 + R * N1 * G
    assert lines[-1].endswith(",")


def test_unequal_results(result, transitions):
    cme = ConditionalMeanEmbedding().fit(transitions)
    other = solve(PROBLEM, cme, MMDBall((0.0, 0.05)), points=GRID)
    assert other != result
    cme2 = ConditionalMeanEmbedding(regularization=1.0).fit(transitions)
    other2 = solve(PROBLEM, cme2, MMDBall((0.0, 0.02)), points=GRID)
    assert other2 != result


def test_equality_compares_the_specifications_not_only_the_arrays(result):
    """Same arrays, another problem, set or embedding setting: another result. Equality
    reads the specifications themselves (no round trip through a problem file)."""
    from dataclasses import replace

    assert replace(result, metadata={}) == result  # metadata is not compared
    other_set = replace(PROBLEM, safe_set=Box((19.0,), (22.5,)))
    assert replace(result, problem=other_set) != result
    assert replace(result, ambiguity=MMDBall((0.0, 0.02), confidence=0.9)) != result
    custom = SafetyProblem(
        horizon=6,
        actions=[[0.0], [1.0]],
        safe_set=kdrc.Predicate(lambda x: (x[:, 0] >= 19) & (x[:, 0] <= 22), 1),
    )
    # a Python predicate only equals itself, and custom problems still compare
    assert replace(result, problem=custom) == replace(result, problem=custom)
    assert replace(result, problem=custom) != result


def test_refuses_non_empty_folder_and_keeps_user_files(result, tmp_path):
    d = tmp_path / "r"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    with pytest.raises(ResultError, match=r"not empty.*force"):
        save_result(result, d)
    assert _files(d) == ["notes.txt"]
    save_result(result, d, force=True)
    assert (d / "notes.txt").read_text() == "mine"
    assert load_result(d) == result
    # an empty existing folder is fine without force
    e = tmp_path / "empty"
    e.mkdir()
    save_result(result, e)
    assert load_result(e) == result


def test_unwritable_destinations(result, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ResultError, match="not a folder"):
        save_result(result, f / "r")
    with pytest.raises(ResultError, match="not a folder"):
        save_result(result, f)
    assert f.read_text() == "x"


def test_interrupted_save_leaves_nothing_loadable(result, tmp_path, monkeypatch):
    import kdrc.io.plots

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(kdrc.io.plots, "save_result_figures", boom)
    with pytest.raises(KeyboardInterrupt):
        save_result(result, tmp_path / "r")
    assert _files(tmp_path) == []  # neither the folder nor a temporary one

    # overwriting an existing result with force: interrupted, the old one is intact
    monkeypatch.undo()
    d = save_result(result, tmp_path / "r")
    (d / "mine.txt").write_text("keep")
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    monkeypatch.setattr(kdrc.io.plots, "save_result_figures", boom)
    with pytest.raises(KeyboardInterrupt):
        save_result(result, d, force=True)
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    assert _files(tmp_path) == ["r"]
    assert load_result(d) == result


def test_incomplete_or_damaged_folders_are_refused(result, tmp_path):
    d = save_result(result, tmp_path / "r")
    (d / "values.csv").write_text("changed")
    with pytest.raises(ResultError, match=r"values\.csv was changed"):
        load_result(d)
    d = save_result(result, tmp_path / "r2")
    (d / "result.npz").unlink()
    with pytest.raises(ResultError, match=r"result\.npz is missing"):
        load_result(d)
    d = save_result(result, tmp_path / "r3")
    (d / MANIFEST).unlink()
    with pytest.raises(ResultError, match="not a complete kdrc result"):
        load_result(d)
    with pytest.raises(ResultError, match="no such result folder"):
        load_result(tmp_path / "none")


def test_cost_problem_round_trip(transitions, tmp_path):
    prob = CostProblem(
        horizon=4,
        actions=[[0.0], [1.0]],
        stage_cost=QuadraticCost((20.5,), ((1.0,),), ((0.1,),)),
        terminal_cost=QuadraticCost((20.5,), ((5.0,),)),
    )
    cme = ConditionalMeanEmbedding(regularization=0.01, normalize=True).fit(transitions)
    res = solve(prob, cme, MMDBall((0.0, 0.1)), points=GRID)
    back = load_result(save_result(res, tmp_path / "c"))
    assert back == res
    assert back.problem.terminal_cost.Q == ((5.0,),)


def test_custom_costs_cannot_be_saved(transitions, tmp_path):
    prob = CostProblem(
        horizon=2, actions=[[0.0], [1.0]], stage_cost=lambda x, a: (x[:, 0] - 20) ** 2
    )
    cme = ConditionalMeanEmbedding(regularization=0.01).fit(transitions)
    res = solve(prob, cme, points=GRID)
    with pytest.raises(ResultError, match="custom Python costs"):
        save_result(res, tmp_path / "c")
    assert not (tmp_path / "c").exists()
    assert res == res


def test_two_dimensional_result_and_plots(tmp_path):
    sys2 = AdditiveNoiseSystem(
        drift=lambda x, a: 0.9 * x + 0.1 * a,
        noise=stats.norm(0, 0.05),
        state_dim=2,
        action_dim=1,
        actions=((0.0,), (1.0,)),
    )
    tr = sample_transitions(sys2, 150, lower=[0, 0], upper=[1, 1], seed=2)
    cme = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(20.0)), regularization=0.01, bandwidth=None
    ).fit(tr)
    g = np.stack(np.meshgrid(np.linspace(0, 1, 5), np.linspace(0, 1, 4), indexing="ij"), -1)
    pts = g.reshape(-1, 2)
    prob = SafetyProblem(horizon=3, actions=[[0.0], [1.0]], safe_set=Box((0.1, 0.1), (0.9, 0.9)))
    res = solve(prob, cme, MMDBall((0.0, 0.01)), points=pts)
    d = save_result(res, tmp_path / "two")
    assert {"value_function.png", "policy.png"} <= set(_files(d))
    back = load_result(d)
    assert back == res
    _, ax = new_figure()
    plot_values(back, ax=ax, radius=0.01)
    _, ax = new_figure()
    plot_policy(back, ax=ax)


def test_own_files_list():
    assert MANIFEST in OWN_FILES and "result.npz" in OWN_FILES


def test_reach_avoid_round_trip(transitions, tmp_path):
    from kdrc import ReachAvoidProblem

    prob = ReachAvoidProblem(
        horizon=5,
        actions=[[0.0], [1.0]],
        safe_set=Box((19.0,), (22.0,)),
        target=Box((20.0,), (20.5,)),
    )
    cme = ConditionalMeanEmbedding(regularization=0.01).fit(transitions)
    res = solve(prob, cme, MMDBall((0.0, 0.01)), points=GRID)
    back = load_result(save_result(res, tmp_path / "ra"))
    assert back == res and back.problem.target.upper == (20.5,)
    assert np.all(back.values[:, 0][:, (GRID[:, 0] >= 20.0) & (GRID[:, 0] <= 20.5)] == 1.0)


@pytest.mark.parametrize(
    "approximation",
    [kdrc.Nystrom(rank=25, landmarks="kmeans", seed=4), kdrc.RandomFourier(features=40, seed=2)],
)
def test_round_trip_with_an_approximation_restores_the_same_embedding(
    transitions, tmp_path, approximation, monkeypatch
):
    cme = ConditionalMeanEmbedding(regularization=0.05, approximation=approximation)
    res = solve(PROBLEM, cme.fit(transitions), MMDBall((0.0, 0.02)), points=GRID)
    d = save_result(res, tmp_path / "approx")
    assert "[embedding.approximation]" in (d / "problem.toml").read_text()
    meta = json.loads((d / "metadata.json").read_text())
    assert meta["embedding"]["approximation"]["type"] == approximation.type
    assert meta["embedding"]["rank"] == res.cme.rank_
    _forbid_fitting(monkeypatch)
    back = load_result(d)
    assert back == res
    assert back.cme.approximation == approximation and back.cme.rank_ == res.cme.rank_
    # the restored low-rank embedding is the same one: same values and policy anywhere
    X = np.linspace(18.7, 22.3, 11)[:, None]
    np.testing.assert_array_equal(back.value(X), res.value(X))
    np.testing.assert_array_equal(back.policy(2, X, radius=0.02), res.policy(2, X, radius=0.02))
    # another approximation is another result
    monkeypatch.undo()
    other = ConditionalMeanEmbedding(regularization=0.05).fit(transitions)
    assert solve(PROBLEM, other, MMDBall((0.0, 0.02)), points=GRID) != res


def _forbid_fitting(monkeypatch):
    """Make any fit or factorisation of the embedding (the RKHS norm may) fail the test."""
    import kdrc.embedding.cme as cme_module

    def forbidden(*a, **k):
        raise AssertionError("loading must not fit the embedding")

    monkeypatch.setattr(ConditionalMeanEmbedding, "fit", forbidden)
    monkeypatch.setattr(cme_module, "factorize_kernel", forbidden)
    monkeypatch.setattr(cme_module, "select_regularization", forbidden)
    monkeypatch.setattr(cme_module.FeatureCME, "fit", forbidden)


def test_loading_restores_the_embedding_without_fitting(tmp_path, monkeypatch):
    tr = sample_transitions(TCL(), 600, lower=[19.0], upper=[22.0], seed=1)
    cme = ConditionalMeanEmbedding(StateActionKernel(Gaussian(20.0)), 0.1, bandwidth=None)
    res = solve(PROBLEM, cme.fit(tr), MMDBall((0.0, 0.02)), points=GRID)
    assert res.cme.rank_ is not None  # low-rank blocks, one per action
    d = save_result(res, tmp_path / "res", plots=False)
    with np.load(d / "result.npz") as z:
        stored = {k: z[k].shape for k in z.files if k.startswith("cme_state.")}
    # the factors F (m_g x r_g) are stored
    assert sum(shape[1] for k, shape in stored.items() if k.endswith(".F")) == res.cme.rank_
    assert sum(shape[0] for k, shape in stored.items() if k.endswith(".F")) == tr.m
    _forbid_fitting(monkeypatch)
    import kdrc.ambiguity.mmd_support as support_module
    from kdrc.embedding.rkhs import RKHSNorm

    # nor does binding the set factorise anything: the norm is fitted at the first use
    with monkeypatch.context() as m:
        m.setattr(RKHSNorm, "fit", lambda *a, **k: pytest.fail("load fitted the RKHS norm"))
        m.setattr(support_module, "pivoted_cholesky", lambda *a, **k: pytest.fail("factorised"))
        back = load_result(d)
        MMDSupport((0.1,)).bind(back.cme)
    assert results_equal(back, res)
    x = np.linspace(18.0, 23.0, 21)[:, None]
    np.testing.assert_array_equal(back.value(x, 0), res.value(x, 0))
    np.testing.assert_array_equal(
        back.policy(0, x, radius_index=1), res.policy(0, x, radius_index=1)
    )


def test_folders_saved_without_the_embedding_state_still_load(result, tmp_path):
    """Version 1 folders written before the fitted state was saved: the embedding is refitted."""
    from kdrc.io.tables import file_sha256

    d = save_result(result, tmp_path / "old", plots=False)
    with np.load(d / "result.npz") as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("cme_state.")}
    spec = json.loads(str(arrays["spec"]))
    del spec["embedding_state"]
    arrays["spec"] = np.asarray(json.dumps(spec))
    with open(d / "result.npz", "wb") as fh:
        np.savez_compressed(fh, **arrays)
    manifest = json.loads((d / MANIFEST).read_text())
    manifest["files"]["result.npz"] = file_sha256(d / "result.npz")
    (d / MANIFEST).write_text(json.dumps(manifest))
    back = load_result(d)
    assert results_equal(back, result)
    assert back.cme.selection_ is None  # refitted with the chosen λ and γ: no selection ran
    x = np.linspace(18.5, 22.5, 9)[:, None]
    np.testing.assert_allclose(back.value(x, 0), result.value(x, 0), rtol=0, atol=1e-12)


def test_round_trip_with_dense_factorization(transitions, tmp_path):
    cme = ConditionalMeanEmbedding(regularization=0.05, factorization="dense").fit(transitions)
    res = solve(PROBLEM, cme, points=GRID)
    d = save_result(res, tmp_path / "dense")
    with np.load(d / "result.npz") as z:  # dense factors are not stored: rebuilt on loading
        assert not any(k.endswith(".factor") for k in z.files)
    back = load_result(d)
    assert back == res and back.cme.factorization == "dense"
    x = np.linspace(18.5, 22.5, 9)[:, None]
    np.testing.assert_array_equal(back.value(x, 0), res.value(x, 0))
    # ... unless asked for: then they are read back instead of rebuilt
    full = res.save(tmp_path / "dense-full", dense_factors=True, plots=False)
    with np.load(full / "result.npz") as z:
        assert sum(k.endswith(".factor") for k in z.files) == 2  # one block per action
    again = load_result(full)
    assert again == res
    np.testing.assert_array_equal(again.value(x, 0), res.value(x, 0))
    np.testing.assert_array_equal(again.policy(0, x), res.policy(0, x))


def test_scattered_two_dimensional_points_are_plotted(tmp_path):
    sys2 = AdditiveNoiseSystem(
        drift=lambda x, a: 0.9 * x + 0.1 * a,
        noise=stats.norm(0, 0.05),
        state_dim=2,
        action_dim=1,
        actions=((0.0,), (1.0,)),
    )
    tr = sample_transitions(sys2, 120, lower=[0, 0], upper=[1, 1], seed=5)
    cme = ConditionalMeanEmbedding(
        StateActionKernel(Gaussian(20.0)), regularization=0.01, bandwidth=None
    ).fit(tr)
    pts = np.random.default_rng(1).uniform(0, 1, (12, 2))  # not a grid
    prob = SafetyProblem(horizon=3, actions=[[0.0], [1.0]], safe_set=Box((0.1, 0.1), (0.9, 0.9)))
    res = solve(prob, cme, points=pts)
    d = save_result(res, tmp_path / "scattered")
    assert {"value_function.png", "policy.png"} <= set(_files(d))
    assert load_result(d) == res


def test_values_csv_is_written_block_by_block_as_the_row_table(result, tmp_path):
    # the fast writer formats each point, action and value once; its text must be the
    # row-by-row reference table's, byte for byte (NaN as an empty cell included)
    text = "".join(values_csv_chunks(result))
    assert text == table_csv(*values_table(result))
    values = result.values.copy()
    values[0, 0, 0] = np.nan
    values[-1, -1, -1] = 5e-324
    odd = dataclasses.replace(result, values=values)
    assert "".join(values_csv_chunks(odd)) == table_csv(*values_table(odd))
    d = save_result(result, tmp_path / "r")
    assert (d / "values.csv").read_text() == text
