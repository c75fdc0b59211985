"""Reading and writing transitions: CSV with a header, .npz by name, atomic writes."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from kdrc import TCL, Transitions, sample_transitions
from kdrc.core.errors import DataError, ResultError
from kdrc.io.tables import (
    atomic_write_text,
    file_sha256,
    read_transitions,
    write_table_csv,
    write_transitions_csv,
)

COLS = (["temp"], ["on"], ["temp_next"])


def _write(tmp_path, text: str, name: str = "d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "temp,on,temp_next\n20.0,0,20.2\n21.0,1,20.8\n19.5,0,19.7\n"


def test_csv_round_trip_is_exact(tmp_path):
    tr = sample_transitions(
        TCL(), 50, lower=[19.0], upper=[22.0], seed=3, state_names=("temp",), action_names=("on",)
    )
    p = write_transitions_csv(tr, tmp_path / "t.csv")
    back = read_transitions(p, *COLS)
    np.testing.assert_array_equal(back.states, tr.states)
    np.testing.assert_array_equal(back.actions, tr.actions)
    np.testing.assert_array_equal(back.next_states, tr.next_states)
    assert back.state_names == ("temp",) and back.action_names == ("on",)
    assert p.read_text().splitlines()[0] == "temp,on,temp_next"
    assert [q.name for q in tmp_path.iterdir()] == ["t.csv"]  # no temporary file left


def test_csv_reads_named_columns_in_any_order_and_skips_blank_lines(tmp_path):
    p = _write(tmp_path, "extra,temp_next, on ,temp\n\n9, 20.2,0,20.0\n9,20.8,1,21.0\n\n")
    tr = read_transitions(p, *COLS)
    np.testing.assert_array_equal(tr.states[:, 0], [20.0, 21.0])
    np.testing.assert_array_equal(tr.actions[:, 0], [0.0, 1.0])
    np.testing.assert_array_equal(tr.next_states[:, 0], [20.2, 20.8])


def test_csv_multi_dimensional_state(tmp_path):
    p = _write(tmp_path, "x,y,a,xn,yn\n1,2,0,1.5,2.5\n3,4,1,3.5,4.5\n")
    tr = read_transitions(p, ["x", "y"], ["a"], ["xn", "yn"])
    assert tr.states.shape == (2, 2) and tr.next_states.shape == (2, 2)
    assert tr.state_names == ("x", "y")


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        (GOOD.replace("21.0,1", "nan,1"), ["line 3", "'temp'", "non-finite"]),
        (GOOD.replace("20.8", "inf"), ["line 3", "'temp_next'", "non-finite"]),
        (GOOD.replace("19.5", "warm"), ["line 4", "'temp'", "not a number", "'warm'"]),
        (GOOD.replace("21.0,1,", "21.0,,"), ["line 3", "'on'", "empty cell"]),
        (GOOD.replace("21.0,1,20.8", "21.0,1,20.8,5"), ["line 3", "ragged", "4 cell"]),
        (GOOD.replace("19.5,0,19.7", "19.5,0"), ["line 4", "ragged", "2 cell"]),
        ("temp,on\n20,0\n", ["no column named 'temp_next'", "line 1"]),
        ("", ["empty"]),
        ("temp,on,temp_next\n", ["no data rows"]),
    ],
)
def test_csv_errors_name_file_line_and_column(tmp_path, text, fragments):
    p = _write(tmp_path, text)
    with pytest.raises(DataError) as info:
        read_transitions(p, *COLS)
    msg = str(info.value)
    assert str(p) in msg
    for f in fragments:
        assert f in msg, (f, msg)
    assert "\n" not in msg


def test_line_numbers_count_blank_lines(tmp_path):
    p = _write(tmp_path, "temp,on,temp_next\n\n20,0,20\n\n21,x,20\n")
    with pytest.raises(DataError, match=r"line 5, column 'on'"):
        read_transitions(p, *COLS)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        read_transitions(tmp_path / "nope.csv", *COLS)
    with pytest.raises(DataError, match="directory"):
        read_transitions(tmp_path, *COLS)


def test_state_and_next_state_counts_must_agree(tmp_path):
    p = _write(tmp_path, GOOD)
    with pytest.raises(DataError, match="next-state"):
        read_transitions(p, ["temp", "on"], ["on"], ["temp_next"])


def test_npz_by_name(tmp_path):
    rng = np.random.default_rng(0)
    X, A, Xn = rng.random(20), rng.integers(0, 2, 20), rng.random((20, 1))
    np.savez(tmp_path / "d.npz", temp=X, on=A, temp_next=Xn, other=np.zeros(3))
    tr = read_transitions(tmp_path / "d.npz", *COLS)
    np.testing.assert_array_equal(tr.states[:, 0], X)
    np.testing.assert_array_equal(tr.actions[:, 0], A)
    np.testing.assert_array_equal(tr.next_states, Xn)


def test_npz_two_dimensional_arrays(tmp_path):
    S = np.arange(12.0).reshape(6, 2)
    np.savez(tmp_path / "d.npz", x=S, a=np.zeros(6), xn=S + 1)
    tr = read_transitions(tmp_path / "d.npz", ["x"], ["a"], ["xn"])
    assert tr.state_dim == 2


@pytest.mark.parametrize(
    ("arrays", "fragment"),
    [
        ({"temp": np.zeros(3), "on": np.zeros(3)}, "no array named 'temp_next'"),
        ({"temp": np.zeros(3), "on": np.zeros(3), "temp_next": np.zeros(4)}, "has 4 rows"),
        (
            {"temp": np.array([1.0, np.nan]), "on": np.zeros(2), "temp_next": np.zeros(2)},
            "array 'temp', row 1",
        ),
        ({"temp": np.zeros((2, 2, 2)), "on": np.zeros(2), "temp_next": np.zeros(2)}, "1-D"),
    ],
)
def test_npz_errors(tmp_path, arrays, fragment):
    np.savez(tmp_path / "d.npz", **arrays)
    with pytest.raises(DataError, match=fragment):
        read_transitions(tmp_path / "d.npz", *COLS)


def test_npz_damaged(tmp_path):
    (tmp_path / "d.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match=r"d\.npz"):
        read_transitions(tmp_path / "d.npz", *COLS)


def test_write_refuses_existing_file_without_force(tmp_path):
    tr = Transitions(np.ones((2, 1)), np.zeros((2, 1)), np.ones((2, 1)))
    p = tmp_path / "t.csv"
    p.write_text("mine")
    with pytest.raises(ResultError, match="exists"):
        write_transitions_csv(tr, p)
    assert p.read_text() == "mine"
    write_transitions_csv(tr, p, force=True)
    assert p.read_text().startswith("x0,a0,x0_next")


def test_atomic_write_to_unwritable_place(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(ResultError, match="cannot write"):
        atomic_write_text(f / "sub.txt", "x")


def test_table_csv_writes_nan_as_empty_and_floats_exactly(tmp_path):
    p = write_table_csv(tmp_path / "t.csv", ["a", "b"], [[0.1, float("nan")], [1, None]])
    assert p.read_text() == "a,b\n0.1,\n1,\n"


def test_sha256(tmp_path):
    p = _write(tmp_path, GOOD)
    assert file_sha256(p) == hashlib.sha256(GOOD.encode()).hexdigest()


@pytest.mark.parametrize("bad", [5, [], [""], ["temp", 3]])
def test_column_names_that_are_not_names_are_a_data_error(tmp_path, bad):
    # a number (not iterable) once escaped as a TypeError; every shape of non-names is
    # one DataError naming which columns were asked for
    path = tmp_path / "d.csv"
    path.write_text("temp,on,temp_next\n20,0,20.1\n21,1,20.9\n")
    with pytest.raises(DataError, match=r"^state columns: give one or more column names"):
        read_transitions(path, bad, ["on"], ["temp_next"])
