"""Problem files: the issue's example as written, every key's checks, round trips."""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from cli_issue_problem_file import EXAMPLE
from kdrc import (
    TCL,
    ConditionalMeanEmbedding,
    CostProblem,
    CubicSpline,
    Delta,
    Gaussian,
    MMDBall,
    Nominal,
    QuadraticCost,
    ReachAvoidProblem,
    SafetyProblem,
    sample_transitions,
    write_transitions_csv,
)
from kdrc.ambiguity import AMBIGUITY_SETS
from kdrc.config import (
    Config,
    config_to_toml,
    json_schema,
    load_config,
    parse_config,
    resolve_config,
)
from kdrc.core.errors import ConfigError, DataError
from kdrc.pipeline import solve_config

ROOT = Path(__file__).resolve().parents[1]

# The problem file of the issue, verbatim.


def _doc() -> dict:
    import tomllib

    return tomllib.loads(EXAMPLE)


def _parse(doc: dict, tmp_path=None) -> Config:
    return parse_config(doc, base_dir=tmp_path, source="problem.toml")


def _error(doc: dict) -> str:
    with pytest.raises(ConfigError) as info:
        _parse(doc)
    msg = str(info.value)
    assert msg.startswith("problem.toml: ") and "\n" not in msg
    return msg


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cfg")
    tr = sample_transitions(
        TCL(), 250, lower=[19.0], upper=[22.0], seed=1, state_names=("temp",), action_names=("on",)
    )
    write_transitions_csv(tr, d / "tcl.csv")
    (d / "problem.toml").write_text(EXAMPLE)
    return d


def test_example_reads_as_written(data_dir):
    cfg = load_config(data_dir / "problem.toml")
    assert cfg.data.path == (data_dir / "tcl.csv").resolve()
    assert cfg.data.state == ("temp",) and cfg.data.next_state == ("temp_next",)
    k = cfg.build_kernel()
    assert k.state == Gaussian(100.0) and k.action == Delta() and k.combine == "product"
    cme = cfg.build_embedding()
    assert cme.regularization == "auto" and cme.convention == "unscaled"
    assert cme.bandwidth == "fixed"  # an explicit state kernel keeps its γ (the TOML word)
    prob = cfg.build_problem()
    assert isinstance(prob, SafetyProblem) and prob.horizon == 18
    assert prob.safe_set.lower == (19.0,) and prob.safe_set.upper == (22.0,)
    assert prob.actions == ((0.0,), (1.0,))
    amb = cfg.build_ambiguity()
    assert isinstance(amb, MMDBall) and amb.radii == (0.0, 0.01, 0.05)
    g = cfg.grid()
    assert g.shape == (35, 1)
    np.testing.assert_allclose(g[:, 0], np.linspace(18, 23, 35))


def test_example_solves_and_resolves(data_dir):
    cfg = load_config(data_dir / "problem.toml")
    res = solve_config(cfg)
    assert res.values.shape == (3, 19, 35)
    resolved = resolve_config(cfg, res)
    assert isinstance(resolved.embedding.regularization, float)
    assert resolved.embedding.regularization == pytest.approx(res.cme.regularization_)
    assert (
        res.metadata["config"]["embedding"]["regularization"] == resolved.embedding.regularization
    )
    # the resolved file, solved again, gives the same values
    text = config_to_toml(resolved, relative_to=data_dir)
    (data_dir / "resolved.toml").write_text(text)
    again = solve_config(load_config(data_dir / "resolved.toml"))
    np.testing.assert_allclose(again.values, res.values, rtol=0, atol=1e-12)


def test_defaults_resolve_with_output_kernel(data_dir):
    """Library defaults (bandwidth selection) resolve to a fully explicit, re-solvable file."""
    doc = _doc()
    del doc["kernel"], doc["embedding"]
    cfg = _parse(doc, data_dir)
    assert cfg.kernel is None
    lib = ConditionalMeanEmbedding.__dataclass_fields__
    assert cfg.embedding.normalize == lib["normalize"].default
    assert (cfg.embedding.bandwidth == "auto") == (lib["bandwidth"].default == "auto")
    res = solve_config(cfg)
    resolved = resolve_config(cfg, res)
    assert resolved.embedding.bandwidth == "fixed"
    again = solve_config(parse_config(tomli_w_round(resolved, data_dir), base_dir=data_dir))
    np.testing.assert_allclose(again.values, res.values, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "ambiguity",
    [
        {"type": "mmd-support", "radii": [0.05]},
        {"type": "mmd-ball", "radii": "auto", "replicates": 5},
    ],
)
def test_defaults_resolve_to_a_file_that_keeps_the_output_kernel(data_dir, ambiguity):
    """The sets that use the output kernel directly (the support ball's MMD, the "auto"
    radius's bootstrap) give the same values from the resolved file: the selected state
    kernel inside k_Y and the output kernel are both written."""
    doc = _doc()
    del doc["kernel"], doc["embedding"]
    doc["problem"]["horizon"] = 3
    doc["ambiguity"] = ambiguity
    cfg = _parse(doc, data_dir)
    res = solve_config(cfg)
    assert res.cme.output_kernel_ != res.cme.kernel_.state  # the selection moved γ
    resolved = resolve_config(cfg, res)
    assert resolved.kernel.output is not None
    again = solve_config(parse_config(tomli_w_round(resolved, data_dir), base_dir=data_dir))
    assert again.cme.output_kernel_ == res.cme.output_kernel_
    np.testing.assert_allclose(again.values, res.values, rtol=0, atol=1e-12)


def test_output_kernel_in_a_problem_file(data_dir):
    doc = _doc()
    doc["kernel"]["output"] = {"type": "gaussian", "gamma": 7.0}
    cfg = _parse(doc, data_dir)
    cme = cfg.build_embedding()
    assert cme.output_kernel == Gaussian(7.0)
    doc["kernel"]["output"] = {"type": "gaussian", "gamma": [1.0, 2.0]}
    assert "kernel.output.gamma" in _error(doc)


def tomli_w_round(cfg: Config, base) -> dict:
    import tomllib

    return tomllib.loads(config_to_toml(cfg, relative_to=base))


def test_toml_round_trip_gives_the_same_config(tmp_path):
    cfg = _parse(_doc(), tmp_path)
    back = parse_config(tomli_w_round(cfg, tmp_path), base_dir=tmp_path, source="problem.toml")
    assert back == cfg


def test_paths_are_relative_to_the_problem_file(tmp_path):
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "p.toml").write_text(EXAMPLE)
    assert load_config(sub / "p.toml").data.path == (sub / "tcl.csv").resolve()
    doc = _doc()
    doc["data"]["path"] = str(tmp_path / "abs.csv")
    assert _parse(doc, sub).data.path == tmp_path / "abs.csv"


def test_defaults_without_optional_sections(tmp_path):
    doc = _doc()
    for s in ("kernel", "embedding", "ambiguity", "output"):
        del doc[s]
    del doc["data"]["next_state"]
    cfg = _parse(doc, tmp_path)
    assert cfg.data.next_state == ("temp_next",)
    assert isinstance(cfg.build_ambiguity(), Nominal)
    assert cfg.embedding.regularization == "auto"
    # default grid: S widened by a third of its width on each side, 35 points
    np.testing.assert_allclose(cfg.grid()[:, 0], np.linspace(18, 23, 35))


def test_paper_kernel(tmp_path):
    doc = _doc()
    doc["kernel"] = {
        "state": {"type": "gaussian", "length_scale": 0.1},
        "action": {"type": "cubic-spline"},
        "combine": "sum",
    }
    doc["embedding"] = {"regularization": 200, "convention": "paper", "normalize": False}
    cfg = _parse(doc, tmp_path)
    k = cfg.build_kernel()
    assert k.action == CubicSpline() and k.combine == "sum"
    assert k.state.gamma == pytest.approx(50.0)
    cme = cfg.build_embedding()
    assert cme.regularization == 200.0 and cme.convention == "paper" and not cme.normalize


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (lambda d: d.update(extra={}), ["unknown key 'extra'", "data", "problem"]),
        (lambda d: d["problem"].update(horizn=3), ["'problem.horizn'", "horizon", "safe_set"]),
        (lambda d: d["data"].update(columns=[]), ["'data.columns'", "next_state"]),
        (lambda d: d["kernel"].update(kind="x"), ["'kernel.kind'", "combine"]),
        (lambda d: d["embedding"].update(lam=1.0), ["'embedding.lam'", "regularization"]),
        (lambda d: d["ambiguity"].update(eps=[0.1]), ["'ambiguity.eps'", "radii"]),
        (lambda d: d["output"]["grid"].update(n=3), ["'output.grid.n'", "points"]),
        (lambda d: d["problem"].update(target={}), ["'problem.target'", "safe_set"]),
    ],
)
def test_unknown_keys_name_the_key_and_what_is_allowed(edit, fragments):
    doc = _doc()
    edit(doc)
    msg = _error(doc)
    for f in fragments:
        assert f in msg, (f, msg)


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (lambda d: d["problem"].update(horizon="18"), ["problem.horizon", "integer", "string"]),
        (lambda d: d["problem"].update(horizon=0), ["problem.horizon", ">= 1"]),
        (lambda d: d["problem"].update(horizon=1.5), ["problem.horizon", "integer"]),
        (lambda d: d["problem"].update(type="reach"), ["problem.type", "'safety'", "'cost'"]),
        (lambda d: d["problem"].update(type=["safety"]), ["problem.type", "'safety'", "list"]),
        (lambda d: d["ambiguity"].update(radii=0.1), ["ambiguity.radii", "list"]),
        (lambda d: d["ambiguity"].update(radii=["a"]), ["ambiguity.radii[0]", "number"]),
        (lambda d: d["ambiguity"].update(type="ball"), ["ambiguity.type", "'mmd-ball'"]),
        (lambda d: d["embedding"].update(regularization="big"), ["embedding.regularization"]),
        (lambda d: d["embedding"].update(regularization=-1.0), ["embedding.regularization"]),
        (lambda d: d["embedding"].update(normalize="yes"), ["embedding.normalize", "true"]),
        (lambda d: d["embedding"].update(convention="theorem"), ["embedding.convention"]),
        (lambda d: d["kernel"]["state"].update(gamma="x"), ["kernel.state.gamma", "number"]),
        (lambda d: d["kernel"]["state"].update(type="rbf"), ["kernel.state.type", "'gaussian'"]),
        (lambda d: d["kernel"]["state"].update(width=1.0), ["kernel.state", "width"]),
        (lambda d: d["kernel"].update(combine="mul"), ["kernel.combine", "'product'"]),
        (lambda d: d["kernel"].update(state="gaussian"), ["kernel.state", "table"]),
        (lambda d: d["data"].update(state="temp", path=3), ["data.path", "string"]),
        (lambda d: d["data"].update(state=[1]), ["data.state[0]", "column name"]),
        (lambda d: d["problem"]["safe_set"].update(lower=["a"]), ["safe_set.lower[0]"]),
        (lambda d: d["problem"].update(actions="on"), ["problem.actions", "list"]),
        (lambda d: d["problem"].update(actions=[[0.0], [0.0]]), ["problem.actions", "repeat"]),
        (lambda d: d["output"]["grid"].update(points=[0]), ["output.grid.points[0]", ">= 1"]),
        (lambda d: d["output"].update(grid=[1]), ["output.grid", "table"]),
        (lambda d: d.pop("problem"), ["[problem]", "missing"]),
        (lambda d: d["problem"].pop("safe_set"), ["problem.safe_set", "missing"]),
    ],
)
def test_wrong_types_name_the_key(edit, fragments):
    doc = _doc()
    edit(doc)
    msg = _error(doc)
    for f in fragments:
        assert f in msg, (f, msg)


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (
            lambda d: d["problem"].update(safe_set={"lower": [19.0, 0.0], "upper": [22.0, 1.0]}),
            ["problem.safe_set.lower", "dimension 2", "data.state", "1 column"],
        ),
        (
            lambda d: d["output"]["grid"].update(lower=[18.0, 0.0]),
            ["output.grid.lower", "dimension 2", "1 column"],
        ),
        (
            lambda d: d["output"]["grid"].update(points=[35, 3]),
            ["output.grid.points", "dimension 2"],
        ),
        (
            lambda d: d["data"].update(state=["temp", "on"], next_state=["a", "b"]),
            ["problem.safe_set.lower", "dimension 1", "2 column"],
        ),
        (
            lambda d: d["problem"].update(actions=[[0.0], [1.0, 0.0]]),
            ["problem.actions[1]", "length 2", "data.action", "1 column"],
        ),
        (
            lambda d: d["problem"].update(safe_set={"lower": [22.0], "upper": [19.0]}),
            ["problem.safe_set", "empty", "22.0 > upper[0] = 19.0"],
        ),
        (
            lambda d: d["ambiguity"].update(radii=[0.0, -0.01]),
            ["ambiguity.radii[1]", ">= 0", "-0.01"],
        ),
        (
            lambda d: d["kernel"]["state"].update(gamma=[1.0, 2.0]),
            ["kernel.state.gamma", "2"],
        ),
        (
            lambda d: d["output"]["grid"].update(lower=[24.0]),
            ["output.grid", "lower[0] = 24.0 > upper[0] = 23.0"],
        ),
    ],
)
def test_dimension_and_value_errors(edit, fragments):
    doc = _doc()
    edit(doc)
    msg = _error(doc)
    for f in fragments:
        assert f in msg, (f, msg)


def test_invalid_toml_and_missing_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[data\npath = 1\n")
    with pytest.raises(ConfigError, match=r"bad.toml: invalid TOML.*line 1"):
        load_config(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "none.toml")


def test_missing_data_file_is_named(tmp_path):
    (tmp_path / "p.toml").write_text(EXAMPLE)
    cfg = load_config(tmp_path / "p.toml")
    with pytest.raises(DataError, match=r"tcl.csv: data file does not exist"):
        cfg.load_data()


def test_data_dimension_checked_against_the_problem(tmp_path):
    S = np.random.default_rng(0).random((10, 2))
    np.savez(tmp_path / "d.npz", temp=S, on=np.zeros(10), temp_next=S)
    doc = _doc()
    doc["data"]["path"] = "d.npz"
    cfg = _parse(doc, tmp_path)
    with pytest.raises(
        ConfigError, match=r"d.npz: the data's states have dimension 2.*dimension 1"
    ):
        cfg.load_data()


def test_cost_problem_keys():
    doc = _doc()
    del doc["output"]
    doc["problem"] = {
        "type": "cost",
        "horizon": 5,
        "actions": [0.0, 1.0],  # a flat list is fine for 1-D actions
        "x_ref": [20.5],
        "Q": 2.0,
        "R": [[0.1]],
        "terminal_Q": [10.0],
    }
    cfg = _parse(doc)
    prob = cfg.build_problem()
    assert isinstance(prob, CostProblem)
    assert isinstance(prob.stage_cost, QuadraticCost) and prob.stage_cost.Q == ((2.0,),)
    assert prob.stage_cost.R == ((0.1,),)
    assert prob.terminal_cost.Q == ((10.0,),) and prob.terminal_cost.x_ref == (20.5,)
    np.testing.assert_allclose(prob.stage(np.array([[21.5]]), [1.0]), [2.0 + 0.1])
    np.testing.assert_allclose(prob.terminal(np.array([[20.0]])), [2.5])
    # no output grid given: it comes from the data's range when solving
    assert cfg.grid().size == 0
    doc["problem"]["Q"] = [[1.0, 0.0]]
    assert "problem.Q" in _error(doc)
    doc["problem"]["Q"] = 1.0
    doc["problem"]["x_ref"] = [1.0, 2.0]
    assert "problem.x_ref" in _error(doc)
    doc["problem"]["x_ref"] = [20.5]
    doc["problem"]["safe_set"] = {"lower": [19.0], "upper": [22.0]}
    assert "unknown key 'problem.safe_set'" in _error(doc)


def test_reach_avoid_problem():
    doc = _doc()
    doc["problem"]["type"] = "reach-avoid"
    doc["problem"]["target"] = {"lower": [20.0], "upper": [21.0]}
    prob = _parse(doc).build_problem()
    assert isinstance(prob, ReachAvoidProblem) and prob.target.lower == (20.0,)
    doc["problem"]["target"] = {"lower": [18.0], "upper": [21.0]}
    assert "inside problem.safe_set" in _error(doc)
    del doc["problem"]["target"]
    assert "problem.target" in _error(doc)


def test_mmd_norm_table():
    doc = _doc()
    doc["ambiguity"]["norm"] = {"kernel": {"type": "gaussian", "gamma": 5.0}, "regularization": 2}
    amb = _parse(doc).build_ambiguity()
    assert amb.norm.kernel == Gaussian(5.0) and amb.norm.regularization == 2.0
    doc["ambiguity"]["norm"] = {"kernel": {"type": "gaussian"}, "points": [1.0]}
    assert "ambiguity.norm.points" in _error(doc)


def test_ambiguity_table_is_extensible(monkeypatch):
    @dataclasses.dataclass(frozen=True)
    class Moment:
        b: float = 0.1
        c: float = 1.5
        name: str = dataclasses.field(default="moment", init=False)

        @property
        def radii(self):
            return (0.0,)

    monkeypatch.setitem(AMBIGUITY_SETS, "moment", Moment)
    doc = _doc()
    doc["ambiguity"] = {"type": "moment", "b": 0.2, "c": 2.0}
    amb = _parse(doc).build_ambiguity()
    assert isinstance(amb, Moment) and (amb.b, amb.c) == (0.2, 2.0)
    doc["ambiguity"] = {"type": "moment", "radii": [0.1]}
    msg = _error(doc)
    assert "'ambiguity.radii'" in msg and "b, c" in msg
    doc["ambiguity"] = {"type": "nope"}
    assert "'moment'" in _error(doc)


def test_config_is_frozen():
    cfg = _parse(_doc())
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.problem.horizon = 3  # type: ignore[misc]


def test_data_config_written_relative(tmp_path):
    cfg = _parse(_doc(), tmp_path)
    text = config_to_toml(cfg, relative_to=tmp_path / "out")
    assert 'path = "../tcl.csv"' in text
    assert tomli_w.dumps({"a": 1})  # tomli_w is what writes problem files
    assert textwrap.dedent(text)


# --------------------------------------------------------- approximation, points file


def _with_embedding(**kw) -> dict:
    doc = _doc()
    doc["embedding"].update(kw)
    return doc


def test_approximation_is_read_with_every_parameter_explicit(tmp_path):
    from kdrc import Nystrom, RandomFourier

    cfg = _parse(_with_embedding(approximation={"type": "nystrom", "rank": 500}), tmp_path)
    items = dict(cfg.embedding.approximation)
    assert items["type"] == "nystrom" and items["rank"] == 500
    assert {"landmarks", "subsample", "tol", "seed"} <= set(items)
    cme = cfg.build_embedding()
    assert cme.approximation == Nystrom(rank=500) and cme.factorization == "auto"
    # written back as a table and read again to the same config
    text = config_to_toml(cfg, relative_to=tmp_path)
    assert "[embedding.approximation]" in text and 'type = "nystrom"' in text
    back = parse_config(tomli_w_round(cfg, tmp_path), base_dir=tmp_path, source="problem.toml")
    assert back == cfg
    rff = {"type": "random-fourier", "features": 64, "seed": 3}
    cfg = _parse(_with_embedding(approximation=rff, factorization="auto"))
    assert cfg.build_embedding().approximation == RandomFourier(features=64, seed=3)
    dense = _parse(_with_embedding(factorization="dense"))
    assert dense.build_embedding().factorization == "dense"
    assert dense.embedding.approximation is None
    assert "approximation" not in config_to_toml(dense)  # TOML has no null: the key is left out


@pytest.mark.parametrize(
    ("approximation", "fragments"),
    [
        (
            {"type": "svd", "rank": 5},
            ["embedding.approximation.type", "unknown approximation", "'nystrom'", "'svd'"],
        ),
        ({"rank": 5}, ["embedding.approximation", "missing 'type'", "'random-fourier'"]),
        (
            {"type": "nystrom", "rnk": 5},
            ["unknown key 'embedding.approximation.rnk'", "rank", "landmarks"],
        ),
        ({"type": "nystrom", "rank": "big"}, ["embedding.approximation.rank", "integer"]),
        ({"type": "nystrom", "rank": 0}, ["embedding.approximation.rank", ">= 1"]),
        ({"type": "nystrom", "rank": 2.5}, ["embedding.approximation.rank", "integer"]),
        (
            {"type": "nystrom", "landmarks": "random"},
            ["embedding.approximation.landmarks", "'kmeans'"],
        ),
        ({"type": "nystrom", "tol": -1.0}, ["embedding.approximation.tol", "> 0"]),
        (
            {"type": "random-fourier", "rank": 5},
            ["'embedding.approximation.rank'", "features"],
        ),
        ({"type": "random-fourier", "features": 0}, ["approximation.features", ">= 1"]),
        ("nystrom", ["embedding.approximation", "table"]),
    ],
)
def test_approximation_errors_name_the_key(approximation, fragments):
    msg = _error(_with_embedding(approximation=approximation))
    for f in fragments:
        assert f in msg, (f, msg)


def test_approximation_and_kernel_or_factorization_conflicts():
    doc = _with_embedding(approximation={"type": "random-fourier"})
    doc["kernel"]["state"] = {"type": "cubic-spline"}
    msg = _error(doc)
    assert "shift-invariant" in msg and "'cubic-spline'" in msg and "nystrom" in msg
    msg = _error(_with_embedding(approximation={"type": "nystrom"}, factorization="dense"))
    assert "embedding.factorization" in msg and "approximation" in msg
    msg = _error(_with_embedding(factorization="qr"))
    assert "embedding.factorization" in msg and "'dense'" in msg


def test_resolved_config_keeps_the_approximation(data_dir):
    doc = _doc()
    doc["embedding"] = {"regularization": 0.5, "approximation": {"type": "nystrom", "rank": 20}}
    doc["ambiguity"]["radii"] = [0.0]
    doc["problem"]["horizon"] = 3
    cfg = parse_config(doc, base_dir=data_dir, source="problem.toml")
    res = solve_config(cfg)
    assert res.cme.rank_ is not None
    resolved = resolve_config(cfg, res)
    assert dict(resolved.embedding.approximation)["rank"] == 20
    assert resolved.build_embedding().approximation == res.cme.approximation
    assert res.metadata["config"]["embedding"]["approximation"]["rank"] == 20


def test_points_file(tmp_path):
    doc = _doc()
    doc["output"] = {"points": "pts.csv"}
    (tmp_path / "pts.csv").write_text("note,temp\na,20.5\nb,18.0\nc,22.25\n")
    cfg = _parse(doc, tmp_path)
    assert cfg.output.file == tmp_path / "pts.csv"
    np.testing.assert_array_equal(cfg.grid(), [[20.5], [18.0], [22.25]])
    text = config_to_toml(cfg, relative_to=tmp_path / "out")
    assert 'points = "../pts.csv"' in text
    back = parse_config(tomli_w_round(cfg, tmp_path), base_dir=tmp_path, source="problem.toml")
    assert back == cfg
    np.savez(tmp_path / "pts.npz", temp=np.array([19.0, 21.0]))
    doc["output"] = {"points": "pts.npz"}
    np.testing.assert_array_equal(_parse(doc, tmp_path).grid(), [[19.0], [21.0]])


@pytest.mark.parametrize(
    ("content", "fragments"),
    [
        ("t,x\n1,2\n", ["pts.csv", "line 1", "no column named 'temp'", "output.points"]),
        ("temp\n20\nwarm\n", ["pts.csv", "line 3", "column 'temp'", "not a number"]),
        ("temp,x\n20,1\n21\n", ["pts.csv", "line 3", "ragged"]),
        ("temp\n", ["pts.csv", "no data rows"]),
        (None, ["pts.csv", "does not exist", "output.points"]),
    ],
)
def test_points_file_errors(tmp_path, content, fragments):
    doc = _doc()
    doc["output"] = {"points": "pts.csv"}
    if content is not None:
        (tmp_path / "pts.csv").write_text(content)
    cfg = _parse(doc, tmp_path)  # the file is read when the points are needed
    with pytest.raises(DataError) as info:
        cfg.grid()
    for f in fragments:
        assert f in str(info.value), (f, str(info.value))


def test_points_file_key_errors():
    doc = _doc()
    doc["output"]["points"] = "pts.csv"
    assert "not both" in _error(doc)
    doc["output"] = {"points": 3}
    msg = _error(doc)
    assert "output.points" in msg and "file" in msg
    doc["output"] = {"pts": "a.csv"}
    assert "'output.pts'" in _error(doc) and "points" in _error(doc)


def test_tensor_grid_in_two_dimensions(tmp_path):
    doc = _doc()
    doc["data"] = {"path": "d.csv", "state": ["pos", "vel"], "action": ["acc"]}
    doc.pop("kernel")
    doc["problem"]["safe_set"] = {"lower": [-1.0, -1.0], "upper": [1.0, 1.0]}
    doc["output"]["grid"] = {"lower": [-1.0, -2.0], "upper": [1.0, 2.0], "points": [3, 5]}
    cfg = _parse(doc, tmp_path)
    G = cfg.grid()
    assert G.shape == (15, 2)
    np.testing.assert_allclose(G[:5, 1], np.linspace(-2, 2, 5))  # the last dimension fastest
    doc["output"]["grid"]["points"] = 4  # one count for every dimension
    assert _parse(doc, tmp_path).grid().shape == (16, 2)
    doc.pop("output")  # default: the safe set widened, ⌊1000^(1/2)⌋ points per dimension
    assert _parse(doc, tmp_path).grid().shape == (31 * 31, 2)


# ------------------------------------------------- registry-driven ambiguity sets


@dataclasses.dataclass(frozen=True)
class TVBall:
    """A set registered by a test: its keys come from these fields, with no edit to config."""

    radii: tuple[float, ...] = (0.0, 0.1)
    scale: float = 1.0
    name: str = dataclasses.field(default="tv-ball", init=False)

    def bind(self, cme, actions=None):
        return MMDBall(radii=tuple(self.scale * r for r in self.radii)).bind(cme, actions)


def test_a_registered_set_is_read_written_and_resolved(monkeypatch, data_dir):
    monkeypatch.setitem(AMBIGUITY_SETS, "tv-ball", TVBall)
    doc = _doc()
    doc["ambiguity"] = {"type": "tv-ball", "radii": [0.0, 0.02]}
    doc["problem"]["horizon"] = 3
    cfg = parse_config(doc, base_dir=data_dir, source="problem.toml")
    assert cfg.build_ambiguity() == TVBall(radii=(0.0, 0.02))
    text = config_to_toml(cfg, relative_to=data_dir)
    assert 'type = "tv-ball"' in text
    back = parse_config(tomli_w_round(cfg, data_dir), base_dir=data_dir, source="problem.toml")
    assert back == cfg
    # a solved result writes its set back, every field explicit
    res = solve_config(cfg)
    resolved = resolve_config(cfg, res)
    assert dict(resolved.ambiguity.params) == {"radii": (0.0, 0.02), "scale": 1.0}
    again = parse_config(tomli_w_round(resolved, data_dir), base_dir=data_dir)
    assert again.build_ambiguity() == TVBall(radii=(0.0, 0.02), scale=1.0)
    # its fields' types are checked like the built-in sets'
    doc["ambiguity"] = {"type": "tv-ball", "scale": "big"}
    assert "ambiguity.scale: expected a number, got a string ('big')" in _error(doc)
    doc["ambiguity"] = {"type": "tv-ball", "radii": [-1.0]}
    assert "ambiguity.radii[0]: expected a number >= 0" in _error(doc)
    doc["ambiguity"] = {"type": "tv-ball", "norm": {}}
    assert "allowed in [ambiguity]: radii, scale, type" in _error(doc)
    # and it is in the JSON Schema
    names = [o["properties"]["type"]["const"] for o in _ambiguity_schema(json_schema())]
    assert "tv-ball" in names


def test_nominal_accepts_its_fixed_radius():
    doc = _doc()
    doc["ambiguity"] = {"type": "nominal", "radii": [0.0]}
    cfg = _parse(doc)
    assert isinstance(cfg.build_ambiguity(), Nominal) and cfg.ambiguity.params == ()
    del doc["ambiguity"]["radii"]
    assert _parse(doc) == cfg
    doc["ambiguity"]["radii"] = [0.0, 0.05]
    msg = _error(doc)
    for f in ("unknown key 'ambiguity.radii'", "'nominal'", "fixed radii [0.0]", "[0.0, 0.05]"):
        assert f in msg, (f, msg)


# ------------------------------------------------------------------- JSON Schema


def _ambiguity_schema(schema: dict) -> list[dict]:
    return schema["$defs"]["AmbiguityConfig"]["anyOf"]


def test_committed_json_schema_is_the_generated_one():
    """docs/problem.schema.json is json_schema(); regenerate it with
    ``python -c "import json, kdrc.config as c; print(json.dumps(c.json_schema(), indent=2))"
    > docs/problem.schema.json`` after changing the schema."""
    committed = json.loads((ROOT / "docs" / "problem.schema.json").read_text(encoding="utf-8"))
    assert committed == json_schema()


def test_json_schema_describes_the_file():
    schema = json_schema()
    assert schema["required"] == ["data", "problem"]
    assert set(schema["properties"]) == {
        "data",
        "kernel",
        "embedding",
        "problem",
        "ambiguity",
        "output",
    }
    assert schema["additionalProperties"] is False
    names = {o["properties"]["type"]["const"] for o in _ambiguity_schema(schema)}
    assert names == set(AMBIGUITY_SETS)
    emb = schema["$defs"]["EmbeddingConfig"]["properties"]
    assert emb["bandwidth"]["enum"] == ["auto", "fixed"]  # the words of the API too
    assert "null" not in json.dumps(schema)  # TOML has no null: optional keys are left out

    def walk(node):
        if isinstance(node, dict):
            yield node
            for v in node.values():
                yield from walk(v)
        elif isinstance(node, list):
            for v in node:
                yield from walk(v)

    # a list's constraints are list constraints (a misplaced one comes out as minLength)
    assert not [n for n in walk(schema) if n.get("type") == "array" and "minLength" in n]
    box = schema["$defs"]["BoxConfig"]["properties"]["lower"]
    assert box["type"] == "array" and box["minItems"] == 1


@pytest.mark.parametrize(
    ("ambiguity", "fragment"),
    [
        (
            {"type": "mmd-support", "support": [[19.0], ["a"]]},
            "ambiguity.support[1][0]: expected a number, got a string ('a')",
        ),
        (
            {"type": "mmd-support", "report_bounds": 1},
            "ambiguity.report_bounds: expected true or false, got an integer (1)",
        ),
        (
            {"type": "mmd-ball", "norm": {"regularization": -1}},
            "ambiguity.norm.regularization: expected a number > 0, got an integer (-1)",
        ),
        (
            {"type": "mmd-ball", "radii": []},
            "ambiguity.radii: expected a non-empty list of numbers >= 0 or 'auto', got []",
        ),
        ({"type": "moment", "c": 0.5}, "ambiguity: moment: c must be >= 1, got 0.5"),
    ],
)
def test_set_parameters_are_typed_from_the_registered_class(ambiguity, fragment):
    """Types come from the dataclass annotations; the class's own checks still run."""
    doc = _doc()
    doc["ambiguity"] = ambiguity
    assert fragment in _error(doc)


def test_mmd_support_grid_as_a_flat_list_for_1d_states():
    doc = _doc()
    doc["ambiguity"] = {"type": "mmd-support", "support": [19.0, 20.0]}
    assert _parse(doc).build_ambiguity().support == ((19.0,), (20.0,))
    doc["kernel"]["state"] = {"type": "gaussian", "gamma": 1.0, "length_scale": 1.0}
    assert "kernel.state: give gamma or length_scale, not both" in _error(doc)
