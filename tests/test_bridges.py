"""Transitions from DataFrames, Parquet files, episodes and Minari datasets.

pandas, pyarrow and minari are in the test extra (CI runs these); a test skips only
when the optional package it exercises is absent.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import optional
from kdrc import DataError, InputError, ShapeError, Transitions, read_transitions


@pytest.fixture
def pd():
    return optional("pandas")


@pytest.fixture
def frame(rng, pd):
    n = 60
    return pd.DataFrame(
        {
            "temp": rng.uniform(19, 22, n),
            "hum": rng.uniform(0.2, 0.8, n),
            "power": rng.uniform(0, 1, n),
            "temp_next": rng.uniform(19, 22, n),
            "hum_next": rng.uniform(0.2, 0.8, n),
            "label": ["a"] * n,
        },
        index=np.arange(100, 100 + n),
    )


# ------------------------------------------------------------------- DataFrame


def test_from_dataframe_keeps_names_and_values(frame):
    tr = Transitions.from_dataframe(
        frame, state=["temp", "hum"], action="power", next_state=["temp_next", "hum_next"]
    )
    assert tr.state_names == ("temp", "hum") and tr.action_names == ("power",)
    np.testing.assert_array_equal(tr.states, frame[["temp", "hum"]].to_numpy())
    np.testing.assert_array_equal(tr.actions[:, 0], frame["power"].to_numpy())
    np.testing.assert_array_equal(tr.next_states, frame[["temp_next", "hum_next"]].to_numpy())


def test_from_dataframe_matches_the_csv_reader(frame, tmp_path):
    cols = ["temp", "power", "temp_next"]
    frame[cols].to_csv(tmp_path / "d.csv", index=False, float_format="%.17g")
    a = read_transitions(tmp_path / "d.csv", ["temp"], ["power"], ["temp_next"])
    b = Transitions.from_dataframe(frame, ["temp"], ["power"], ["temp_next"])
    for x, y in ((a.states, b.states), (a.actions, b.actions), (a.next_states, b.next_states)):
        np.testing.assert_array_equal(x, y)
    assert (a.state_names, a.action_names) == (b.state_names, b.action_names)


def test_from_dataframe_accepts_ints_bools_and_nullable(frame, pd):
    df = frame.assign(on=(frame["power"] > 0.5), level=pd.array(np.arange(60) % 3, "Int64"))
    tr = Transitions.from_dataframe(df, "temp", ["on", "level"], "temp_next")
    assert set(np.unique(tr.actions[:, 0])) == {0.0, 1.0}
    assert set(np.unique(tr.actions[:, 1])) == {0.0, 1.0, 2.0}


def test_from_dataframe_bad_input_names_it(frame, pd):
    with pytest.raises(InputError, match=r"no column named 'tmp'.*'temp'"):
        Transitions.from_dataframe(frame, "tmp", "power", "temp_next")
    with pytest.raises(InputError, match=r"column 'label' has dtype .*expected numbers"):
        Transitions.from_dataframe(frame, "temp", "label", "temp_next")
    cat = frame.assign(power=frame["power"].astype("category"))
    with pytest.raises(InputError, match=r"'power' has dtype category"):
        Transitions.from_dataframe(cat, "temp", "power", "temp_next")
    with pytest.raises(InputError, match=r"2 state column\(s\).*1 next-state"):
        Transitions.from_dataframe(frame, ["temp", "hum"], "power", "temp_next")
    holes = frame.copy()
    holes.loc[105, "temp_next"] = np.nan
    with pytest.raises(InputError, match=r"'temp_next' has a missing value at index 105"):
        Transitions.from_dataframe(holes, "temp", "power", "temp_next")
    flat = frame.assign(temp=20.0)
    with pytest.raises(InputError, match="state column 'temp' is constant"):
        Transitions.from_dataframe(flat, "temp", "power", "temp_next")
    with pytest.raises(InputError, match="expected a pandas DataFrame"):
        Transitions.from_dataframe({"temp": [1.0]}, "temp", "power", "temp_next")
    with pytest.raises(InputError, match="no rows"):
        Transitions.from_dataframe(frame.iloc[:0], "temp", "power", "temp_next")
    twice = pd.concat([frame[["temp"]], frame[["temp", "power", "temp_next"]]], axis=1)
    with pytest.raises(InputError, match="2 columns named 'temp'"):
        Transitions.from_dataframe(twice, "temp", "power", "temp_next")


def test_from_dataframe_without_pandas_says_which_extra(frame, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pandas", None)  # `import pandas` raises ImportError
    with pytest.raises(InputError, match=r"needs the optional package 'pandas'.*kdrc\[pandas\]"):
        Transitions.from_dataframe(frame, "temp", "power", "temp_next")


# --------------------------------------------------------------------- Parquet


def test_parquet_file_reads_like_the_frame(frame, tmp_path):
    optional("pyarrow")
    frame.to_parquet(tmp_path / "d.parquet")
    a = read_transitions(tmp_path / "d.parquet", ["temp"], ["power"], ["temp_next"])
    b = Transitions.from_dataframe(frame, ["temp"], ["power"], ["temp_next"])
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.next_states, b.next_states)
    with pytest.raises(DataError, match=r"d\.parquet: the DataFrame has no column named 'x'"):
        read_transitions(tmp_path / "d.parquet", ["x"], ["power"], ["temp_next"])
    raw = (tmp_path / "d.parquet").read_bytes()
    (tmp_path / "cut.parquet").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match=r"cut\.parquet: cannot read as Parquet"):
        read_transitions(tmp_path / "cut.parquet", ["temp"], ["power"], ["temp_next"])


# -------------------------------------------------------------------- episodes


def test_from_episodes_never_crosses_a_boundary():
    obs = [np.array([0.0, 1.0, 2.0, 3.0]), np.array([10.0, 11.0]), np.array([20.0, 21.0, 22.0])]
    act = [np.array([0, 1, 0]), np.array([1]), np.array([0, 0])]
    tr = Transitions.from_episodes(obs, act, state_names=["x"], action_names=["u"])
    np.testing.assert_array_equal(tr.states[:, 0], [0, 1, 2, 10, 20, 21])
    np.testing.assert_array_equal(tr.next_states[:, 0], [1, 2, 3, 11, 21, 22])
    np.testing.assert_array_equal(tr.actions[:, 0], [0, 1, 0, 1, 0, 0])
    assert tr.state_names == ("x",) and tr.action_names == ("u",)


def test_from_episodes_terminations_keep_the_terminal_step_only():
    obs = [np.arange(5.0), np.arange(10.0, 14.0)]
    act = [np.zeros(4), np.ones(3)]
    term = [np.array([False, True, False, True]), np.array([False, False, False])]
    tr = Transitions.from_episodes(obs, act, term)
    # episode 0 ends at step 1 (into o_2): steps 0, 1 kept; episode 1 whole
    np.testing.assert_array_equal(tr.states[:, 0], [0, 1, 10, 11, 12])
    np.testing.assert_array_equal(tr.next_states[:, 0], [1, 2, 11, 12, 13])


def test_from_episodes_arrays_of_several_dimensions():
    E, T = 3, 4
    obs = np.arange(E * (T + 1) * 2, dtype=float).reshape(E, T + 1, 2)
    act = np.arange(E * T * 2, dtype=float).reshape(E, T, 2)
    tr = Transitions.from_episodes(obs, act)
    assert (tr.m, tr.state_dim, tr.action_dim) == (E * T, 2, 2)
    np.testing.assert_array_equal(tr.next_states[T - 1], obs[0, T])
    one = Transitions.from_episodes(obs[1], act[1])  # a 2-D array is one episode
    np.testing.assert_array_equal(one.states, obs[1, :T])


@settings(max_examples=40, deadline=None)
@given(lengths=st.lists(st.integers(0, 6), min_size=1, max_size=5), cut=st.data())
def test_from_episodes_property(lengths, cut):
    # observation o_t of episode e is 100 e + t: a transition crosses no boundary iff
    # next - state == 1 on every row, and the count is the sum of the kept lengths
    if sum(lengths) == 0:
        return
    obs = [100.0 * e + np.arange(T + 1) for e, T in enumerate(lengths)]
    act = [np.zeros(T) for T in lengths]
    terms = [np.array(cut.draw(st.lists(st.booleans(), min_size=T, max_size=T))) for T in lengths]
    kept = [int(np.argmax(t)) + 1 if t.any() else len(t) for t in terms]
    if sum(kept) == 0:
        return
    tr = Transitions.from_episodes(obs, act, terms)
    assert tr.m == sum(kept)
    np.testing.assert_array_equal(tr.next_states - tr.states, 1.0)
    start = np.cumsum([0, *kept])[:-1]
    for e, s in enumerate(start):
        if kept[e]:
            assert tr.states[s, 0] == 100.0 * e


def test_from_episodes_bad_input_names_it():
    with pytest.raises(ShapeError, match=r"episode 1: 3 observation row\(s\) and 3 action row"):
        Transitions.from_episodes([np.zeros(3), np.zeros(3)], [np.zeros(2), np.zeros(3)])
    with pytest.raises(ShapeError, match=r"2 episode.* of observations but 1 of actions"):
        Transitions.from_episodes([np.zeros(3), np.zeros(3)], [np.zeros(2)])
    with pytest.raises(ShapeError, match="episode 1: observations of dimension 2"):
        Transitions.from_episodes([np.zeros((3, 1)), np.zeros((3, 2))], [np.zeros(2)] * 2)
    with pytest.raises(ShapeError, match=r"episode 0: 1 termination flag\(s\) for 2 step"):
        Transitions.from_episodes([np.zeros(3)], [np.zeros(2)], [[True]])
    with pytest.raises(InputError, match="one array per episode"):
        Transitions.from_episodes(np.zeros(3), np.zeros(2))
    with pytest.raises(InputError, match="no episodes"):
        Transitions.from_episodes([], [])
    with pytest.raises(ShapeError, match="no transitions"):
        Transitions.from_episodes([np.zeros(1)], [np.zeros(0)])
    with pytest.raises(InputError, match="not numeric"):
        Transitions.from_episodes([["a", "b"]], [[1.0]])


# ---------------------------------------------------------------------- Minari


def _pendulum_dataset(tmp_path, monkeypatch, episodes=3, steps=15):
    """A Minari dataset made locally with minari's own API (nothing downloaded)."""
    gymnasium = optional("gymnasium")
    minari = optional("minari")
    from minari.data_collector.episode_buffer import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = gymnasium.make("Pendulum-v1", max_episode_steps=steps)
    env.action_space.seed(0)
    buffers, raw = [], []
    for e in range(episodes):
        obs, _ = env.reset(seed=e)
        o, a, r, te, tr = [obs], [], [], [], []
        for _ in range(steps):
            act = env.action_space.sample()
            obs, rew, term, trunc, _ = env.step(act)
            o.append(obs), a.append(act), r.append(rew), te.append(term), tr.append(trunc)
        te[steps // 2] = e == 1  # episode 1 "terminates" half way: the rest is dropped
        buffers.append(
            EpisodeBuffer(
                id=e,
                observations=o,
                actions=a,
                rewards=r,
                terminations=te,
                truncations=tr,
                infos={},
            )
        )
        raw.append((np.array(o), np.array(a)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "kdrc-tests/pendulum-v0",
            buffers,
            env=env,
            algorithm_name="random",
            data_format="arrow",
        )
        return minari.load_dataset("kdrc-tests/pendulum-v0"), raw


def test_from_minari_reads_episodes_with_terminations(tmp_path, monkeypatch):
    ds, raw = _pendulum_dataset(tmp_path, monkeypatch)
    tr = Transitions.from_minari(ds, state_names=["cos", "sin", "omega"])
    steps = 15
    kept = [steps, steps // 2 + 1, steps]
    assert tr.m == sum(kept) and tr.state_dim == 3 and tr.action_dim == 1
    assert tr.state_names == ("cos", "sin", "omega")
    o, a = raw[2]
    s = kept[0] + kept[1]
    np.testing.assert_allclose(tr.states[s:], o[:-1], rtol=0, atol=0)
    np.testing.assert_allclose(tr.next_states[s:], o[1:], rtol=0, atol=0)
    np.testing.assert_allclose(tr.actions[s:], a, rtol=0, atol=0)


def test_from_minari_refuses_what_it_cannot_read():
    class Space:
        def __repr__(self):
            return "Dict('pos': Box(...))"

    class Dict(Space):
        pass

    class FakeDataset:
        observation_space = Dict()
        action_space = None

        def iterate_episodes(self):
            return iter(())

    with pytest.raises(InputError, match=r"unsupported observation space Dict\('pos'"):
        Transitions.from_minari(FakeDataset())
    with pytest.raises(InputError, match="expected a Minari dataset"):
        Transitions.from_minari([1, 2])


def test_problem_file_with_a_parquet_data_file(tmp_path, pd):
    # kdrc solve on a .parquet data file gives the result of the same data as CSV
    optional("pyarrow")
    from typer.testing import CliRunner

    from cli_issue_problem_file import EXAMPLE
    from kdrc import load_result
    from kdrc.cli.app import app

    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "tcl", "-n", "150", "--out", str(tmp_path / "tcl.csv")])
    assert res.exit_code == 0, res.output
    pd.read_csv(tmp_path / "tcl.csv").to_parquet(tmp_path / "tcl.parquet")
    short = EXAMPLE.replace("horizon = 18", "horizon = 3")
    (tmp_path / "csv.toml").write_text(short)
    (tmp_path / "pq.toml").write_text(short.replace('"tcl.csv"', '"tcl.parquet"'))
    for name in ("csv", "pq"):
        res = runner.invoke(
            app, ["solve", str(tmp_path / f"{name}.toml"), "-o", str(tmp_path / name), "-q"]
        )
        assert res.exit_code == 0, res.output
    a, b = load_result(tmp_path / "csv"), load_result(tmp_path / "pq")
    np.testing.assert_array_equal(a.values, b.values)
    bad = short.replace('"tcl.csv"', '"tcl.parquet"').replace('state = ["temp"]', 'state = ["tmp"]')
    (tmp_path / "bad.toml").write_text(bad)
    res = runner.invoke(app, ["solve", str(tmp_path / "bad.toml"), "-o", str(tmp_path / "bad")])
    assert res.exit_code == 1 and "no column named 'tmp'" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_gym_without_gymnasium_says_which_extra(monkeypatch):
    import sys

    from kdrc.gym import collect

    monkeypatch.setitem(sys.modules, "gymnasium", None)
    with pytest.raises(InputError, match=r"kdrc\[gym\]"):
        collect("Pendulum-v1", 5)
