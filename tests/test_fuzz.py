"""Fuzzed parsers: CSV and .npz data files, TOML problem files and ``kdrc solve``.

Hypothesis generates valid inputs and mutates them (random bytes, truncation, wrong
types, unicode, BOM and CRLF, huge numbers, nan/inf, deep nesting, duplicate keys and
columns, empty files).  The property everywhere: the parser either succeeds with a
valid result or raises a :class:`~kdrc.core.errors.KdrcError` whose message is one
line; the command line either succeeds or exits 1 with one line on stderr and no
traceback.

Budgets (a hypothesis settings profile chosen by ``KDRC_FUZZ``):

* unset (``make test``): a few dozen examples per test, derandomized, so the run is
  the same on every machine;
* ``KDRC_FUZZ=long`` (``make fuzz``): thousands of random examples per test.

Each example is bounded in time by a generous alarm (``_EXAMPLE_TIMEOUT_S``): a hang
fails the test instead of stalling the suite; no speed is asserted.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import signal
import tempfile
import tomllib
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from kdrc.cli.app import app
from kdrc.config import Config, config_to_dict, config_to_toml, load_config, parse_config
from kdrc.core.errors import ConfigError, DataError, KdrcError
from kdrc.io.tables import read_transitions

# ----------------------------------------------------------------------- budgets

_PROFILE = os.environ.get("KDRC_FUZZ", "ci")
_HEALTH = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
# examples per test: (the parser tests, the CLI test, which solves tiny problems)
_BUDGETS = {"ci": (300, 16), "long": (12_000, 400)}
if _PROFILE not in _BUDGETS:
    raise RuntimeError(f"KDRC_FUZZ={_PROFILE!r}: expected one of {sorted(_BUDGETS)} or unset")
for _name, (_n, _n_cli) in _BUDGETS.items():
    # ci: derandomized (the same examples on every run, no example database); long: random
    _kw = {"derandomize": True, "database": None} if _name == "ci" else {}
    _base = {"deadline": None, "suppress_health_check": _HEALTH, **_kw}
    settings.register_profile(f"kdrc-fuzz-{_name}", max_examples=_n, **_base)
    settings.register_profile(f"kdrc-fuzz-{_name}-cli", max_examples=_n_cli, **_base)
FUZZ = settings.get_profile(f"kdrc-fuzz-{_PROFILE}")
FUZZ_CLI = settings.get_profile(f"kdrc-fuzz-{_PROFILE}-cli")

_EXAMPLE_TIMEOUT_S = 120


@contextlib.contextmanager
def _bounded(seconds: int = _EXAMPLE_TIMEOUT_S):
    """Fail (not hang) an example that runs past ``seconds``; a no-op off the main
    thread or where SIGALRM does not exist."""
    if not hasattr(signal, "SIGALRM"):
        yield
        return

    def on_alarm(signum, frame):
        raise TimeoutError(f"example ran past {seconds} s")

    try:
        old = signal.signal(signal.SIGALRM, on_alarm)
    except ValueError:  # not the main thread
        yield
        return
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert msg.strip(), f"{type(exc).__name__} with an empty message"
    assert "\n" not in msg and "\r" not in msg, f"multi-line message: {msg!r}"
    return msg


# ----------------------------------------------------------------------- pieces

# column names: ASCII identifiers and unicode words (no separators, quotes or edges of
# blanks, which CSV headers strip)
_NAME = st.one_of(
    st.from_regex(r"[a-z][a-z0-9_]{0,6}", fullmatch=True),
    st.text(
        st.characters(categories=("L", "N"), exclude_characters="\ufeff"), min_size=1, max_size=6
    ),
)

_FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
_SMALL = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)

# cells that are not ordinary numbers
_ODD_CELL = st.sampled_from(
    [
        "",
        " ",
        "nan",
        "NaN",
        "inf",
        "-inf",
        "Infinity",
        "1e999",
        "-1e999",
        "1e308",
        "-1.7976931348623157e308",
        "5e-324",
        "1" * 400,
        "0x10",
        "1_000",
        "１２",  # full-width digits
        "٣",  # arabic-indic digit
        "1,5",
        "abc",
        "\x00",
        '"',
        "True",
        "[1]",
        "\u00e9t\u00e9",
    ]
)


@st.composite
def _columns(draw, min_cols=3):
    """(state, action, next_state) names and the header (the names plus extras)."""
    n = draw(st.integers(1, 2))
    p = draw(st.integers(1, 2))
    names = draw(st.lists(_NAME, min_size=2 * n + p, max_size=2 * n + p + 2, unique=True))
    state, action, nxt = names[:n], names[n : n + p], names[n + p : 2 * n + p]
    header = draw(st.permutations(names))
    return state, action, nxt, list(header)


@st.composite
def csv_inputs(draw):
    """(bytes, state, action, next_state): a valid CSV table, maybe mutated."""
    state, action, nxt, header = draw(_columns())
    m = draw(st.integers(0, 8))
    rows = [[repr(draw(st.one_of(_SMALL, _FINITE))) for _ in header] for _ in range(m)]
    buf = io.StringIO()
    newline = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    w = csv.writer(buf, lineterminator=newline, quoting=draw(st.sampled_from([0, 1, 2])))
    w.writerow(header)
    w.writerows(rows)
    text = buf.getvalue()
    mutation = draw(
        st.sampled_from(
            [
                "none",
                "bom",
                "odd-cell",
                "duplicate-column",
                "ragged",
                "truncate",
                "random-bytes",
                "splice-bytes",
                "empty",
                "header-only",
                "blank-lines",
                "latin-1",
                "missing-column",
            ]
        )
    )
    data = text.encode("utf-8")
    if mutation == "bom":
        data = b"\xef\xbb\xbf" + data
    elif mutation == "odd-cell" and rows:
        i = draw(st.integers(0, m - 1))
        j = draw(st.integers(0, len(header) - 1))
        rows[i][j] = draw(_ODD_CELL)
        buf = io.StringIO()
        csv.writer(buf, lineterminator=newline).writerows([header, *rows])
        data = buf.getvalue().encode("utf-8")
    elif mutation == "duplicate-column":
        dup = draw(st.sampled_from(header))
        buf = io.StringIO()
        csv.writer(buf, lineterminator=newline).writerows(
            [[*header, dup], *([*r, r[0]] for r in rows)]
        )
        data = buf.getvalue().encode("utf-8")
    elif mutation == "ragged" and rows:
        i = draw(st.integers(0, m - 1))
        rows[i] = rows[i][: draw(st.integers(0, len(header) - 1))] or rows[i] + ["1"]
        buf = io.StringIO()
        csv.writer(buf, lineterminator=newline).writerows([header, *rows])
        data = buf.getvalue().encode("utf-8")
    elif mutation in _BYTE_DAMAGE:
        data = _damage(draw, data, mutation)
    elif mutation == "empty":
        data = draw(st.sampled_from([b"", b"\n", b"\r\n\r\n", b"\xef\xbb\xbf", b" , ,\n"]))
    elif mutation == "header-only":
        data = (",".join(header) + newline).encode("utf-8")
    elif mutation == "blank-lines":
        data = newline.encode() * 2 + data + (newline * 3).encode()
    elif mutation == "latin-1":
        data = text.encode("utf-8", "replace").replace(b"a", b"\xe9", 1)
    elif mutation == "missing-column":
        state = [*state[:-1], state[-1] + "_absent"]
    return data, state, action, nxt


#: The byte-level damage the text formats (CSV, TOML) share.
_BYTE_DAMAGE = ("truncate", "random-bytes", "splice-bytes")


def _damage(draw, data: bytes, mutation: str) -> bytes:
    """``data`` cut short, replaced by random bytes, or with random bytes spliced in."""
    if mutation == "truncate":
        return data[: draw(st.integers(0, len(data)))]
    if mutation == "random-bytes":
        return draw(st.binary(max_size=200))
    at = draw(st.integers(0, len(data)))
    return data[:at] + draw(st.binary(min_size=1, max_size=8)) + data[at:]


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


_DTYPES = st.sampled_from(
    ["float64", "float32", "float16", "int64", "int8", "uint8", "bool", "complex128", "U3"]
)


@st.composite
def npz_inputs(draw):
    """(bytes, state, action, next_state): a valid .npz archive, maybe mutated."""
    n = draw(st.integers(1, 2))
    names = draw(st.lists(_NAME, min_size=3, max_size=4, unique=True))
    state, action, nxt = [names[0]], [names[1]], [names[2]]
    m = draw(st.integers(0, 6))
    arrays = {
        names[0]: np.array(draw(st.lists(_SMALL, min_size=m * n, max_size=m * n))).reshape(m, n)
        if n > 1
        else np.array(draw(st.lists(_SMALL, min_size=m, max_size=m))),
        names[1]: np.array(draw(st.lists(st.sampled_from([0.0, 1.0]), min_size=m, max_size=m))),
        names[2]: np.array(draw(st.lists(_SMALL, min_size=m * n, max_size=m * n))).reshape(m, n)
        if n > 1
        else np.array(draw(st.lists(_SMALL, min_size=m, max_size=m))),
    }
    for extra in names[3:]:
        arrays[extra] = np.zeros(m)
    mutation = draw(
        st.sampled_from(
            [
                "none",
                "dtype",
                "odd-value",
                "shape",
                "rows",
                "missing",
                "truncate",
                "flip-bytes",
                "random-bytes",
                "single-array",
                "empty-zip",
                "object",
                "bad-member",
            ]
        )
    )
    target = draw(st.sampled_from(names[:3]))
    if mutation == "dtype":
        arrays[target] = arrays[target].astype(draw(_DTYPES))
    elif mutation == "odd-value" and m:
        a = arrays[target].astype(float)
        a.flat[draw(st.integers(0, a.size - 1))] = draw(
            st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324, 1e300])
        )
        arrays[target] = a
    elif mutation == "shape":
        shape = draw(st.sampled_from([(), (m, 1, 1), (1, m, 2), (0,), (0, 3)]))
        arrays[target] = np.zeros(shape)
    elif mutation == "rows":
        arrays[target] = np.zeros(m + draw(st.integers(1, 3)))
    elif mutation == "missing":
        del arrays[target]
    elif mutation == "object":
        arrays[target] = np.array([{"a": 1}, None], dtype=object)
    data = _npz_bytes(arrays) if mutation != "object" else _object_npz(arrays)
    if mutation == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    elif mutation == "flip-bytes" and data:
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] = draw(st.integers(0, 255))
        data = bytes(b)
    elif mutation == "random-bytes":
        data = draw(st.one_of(st.binary(max_size=200), st.just(b"PK\x03\x04" + b"\x00" * 30)))
    elif mutation == "single-array":
        buf = io.BytesIO()
        np.save(buf, arrays[names[0]])
        data = buf.getvalue()
    elif mutation == "empty-zip":
        data = _npz_bytes({})
    elif mutation == "bad-member":
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for k in arrays:
                z.writestr(f"{k}.npy", draw(st.binary(max_size=40)))
        data = buf.getvalue()
    return data, state, action, nxt


def _object_npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # object arrays are pickled; np.load(allow_pickle=False) refuses
    return buf.getvalue()


# ----------------------------------------------------------------------- TOML


@st.composite
def problem_docs(draw, data_path: str = "data.csv"):
    """A valid problem file (as a dict) of a tiny 1-D problem on ``data_path``."""
    lo = draw(st.floats(-5, 5))
    width = draw(st.floats(0.5, 5))
    kind = draw(st.sampled_from(["safety", "reach-avoid", "cost"]))
    problem: dict = {
        "type": kind,
        "horizon": draw(st.integers(1, 2)),
        "actions": [[0.0], [1.0]],
    }
    if kind in ("safety", "reach-avoid"):
        problem["safe_set"] = {"lower": [lo], "upper": [lo + width]}
    if kind == "reach-avoid":
        problem["target"] = {"lower": [lo + width / 4], "upper": [lo + width / 2]}
    if kind == "cost":
        problem["x_ref"] = [lo + width / 2]
        problem["Q"] = draw(st.sampled_from([1.0, [1.0], [[1.0]]]))
    doc: dict = {
        "data": {"path": data_path, "state": ["x"], "action": ["a"], "next_state": ["x_next"]},
        "problem": problem,
    }
    if draw(st.booleans()):
        doc["kernel"] = {
            "state": {
                "type": draw(st.sampled_from(["gaussian", "laplacian", "matern32"])),
                "length_scale": draw(st.floats(0.1, 10)),
            },
            "action": {"type": "delta"},
        }
    if draw(st.booleans()):
        doc["embedding"] = {"regularization": draw(st.sampled_from(["auto", 0.1, 1e-3]))}
    if draw(st.booleans()):
        doc["ambiguity"] = draw(
            st.sampled_from(
                [
                    {"type": "nominal"},
                    {"type": "mmd-ball", "radii": [0.0, 0.01]},
                ]
            )
        )
    doc["output"] = {
        "grid": {"lower": [lo - 1], "upper": [lo + width + 1], "points": [draw(st.integers(2, 5))]}
    }
    return doc


# TOML values of every type, nested
_TOML_SCALAR = st.one_of(
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.datetimes(),
    st.dates(),
    st.times(),
)
_TOML_VALUE = st.recursive(
    _TOML_SCALAR,
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(st.text(min_size=1, max_size=4), inner, max_size=3),
    ),
    max_leaves=12,
)


def _paths(doc, prefix=()):
    """Every key path of a nested dict."""
    for k, v in doc.items():
        yield (*prefix, k)
        if isinstance(v, dict):
            yield from _paths(v, (*prefix, k))


def _deep(depth: int, kind: str) -> str:
    if kind == "array":
        return "x = " + "[" * depth + "1" + "]" * depth + "\n"
    if kind == "inline":
        return "x = " + "{a = " * depth + "1" + "}" * depth + "\n"
    return "[" + ".".join(["t"] * depth) + "]\nx = 1\n"


@st.composite
def toml_inputs(draw, data_path: str = "data.csv"):
    """TOML text (bytes) of a problem file: valid, or mutated."""
    doc = draw(problem_docs(data_path))
    mutation = draw(
        st.sampled_from(
            [
                "none",
                "wrong-type",
                "extra-key",
                "delete-key",
                "huge",
                "nan-inf",
                "deep",
                "deep-value",
                "duplicate-key",
                "truncate",
                "random-bytes",
                "splice-bytes",
                "bom",
                "crlf",
                "unicode-key",
                "empty",
            ]
        )
    )
    paths = list(_paths(doc))
    path = draw(st.sampled_from(paths))

    def put(value):
        node = doc
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value

    if mutation == "wrong-type":
        put(draw(_TOML_VALUE))
    elif mutation == "extra-key":
        node = doc
        for k in path[:-1]:
            node = node[k]
        node[draw(st.text(min_size=1, max_size=6))] = draw(_TOML_VALUE)
    elif mutation == "delete-key":
        node = doc
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]
    elif mutation == "huge":
        put(draw(st.sampled_from([10**30, -(10**30), 2**64, 1e308, -1e308, 5e-324, [10**100]])))
    elif mutation == "nan-inf":
        put(draw(st.sampled_from([math.nan, math.inf, -math.inf, [math.nan], [[math.inf]]])))
    elif mutation == "deep-value":
        v: object = 1
        for _ in range(draw(st.integers(2, 60))):
            v = [v] if draw(st.booleans()) else {"k": v}
        put(v)
    text = tomli_w.dumps(doc)
    if mutation == "deep":
        kind = draw(st.sampled_from(["array", "inline", "table"]))
        # tomllib takes time quadratic in a dotted header's length: keep those shorter
        depths = [50, 500, 5000] if kind == "table" else [50, 500, 5000, 50000]
        text += _deep(draw(st.sampled_from(depths)), kind)
    elif mutation == "duplicate-key":
        lines = [ln for ln in text.splitlines(keepends=True) if "=" in ln or ln.startswith("[")]
        text += draw(st.sampled_from(lines)) if lines else "x = 1\n"
    data = text.encode("utf-8")
    if mutation in _BYTE_DAMAGE:
        data = _damage(draw, data, mutation)
    elif mutation == "bom":
        data = b"\xef\xbb\xbf" + data
    elif mutation == "crlf":
        data = data.replace(b"\n", b"\r\n")
    elif mutation == "unicode-key":
        data = data + f"\n[{draw(_NAME)}]\n\u00e9 = 1\n".encode()
    elif mutation == "empty":
        data = draw(st.sampled_from([b"", b"\n", b"# only a comment\n", b"\xef\xbb\xbf"]))
    return data


def _tiny_csv(seed: int, m: int = 20) -> bytes:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-6, 11, m)
    a = rng.integers(0, 2, m).astype(float)
    xn = 0.9 * x + a + rng.normal(0, 0.3, m)
    rows = "".join(f"{float(x[i])!r},{float(a[i])!r},{float(xn[i])!r}\n" for i in range(m))
    return ("x,a,x_next\n" + rows).encode()


# ----------------------------------------------------------------------- checks


def _check_transitions(tr, state, action, nxt, *, npz: bool):
    X, A, Xn = tr.states, tr.actions, tr.next_states
    assert X.ndim == A.ndim == Xn.ndim == 2
    assert X.shape[0] == A.shape[0] == Xn.shape[0] == tr.m >= 1
    assert X.shape[1] == Xn.shape[1] == len(tr.state_names)
    assert A.shape[1] == len(tr.action_names)
    for arr in (X, A, Xn):
        assert arr.dtype == np.float64
        assert np.isfinite(arr).all()
    if npz:  # a 2-D array x of k columns gives the names x[0], ..., x[k-1]
        for given_names, got in ((state, tr.state_names), (action, tr.action_names)):
            assert all(any(g == n or g.startswith(f"{n}[") for n in given_names) for g in got)
    else:
        assert tr.state_names == tuple(state)
        assert tr.action_names == tuple(action)


def _read(data: bytes, suffix: str, state, action, nxt):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"data{suffix}"
        path.write_bytes(data)
        with _bounded(), warnings.catch_warnings():
            warnings.simplefilter("error")  # a numpy warning is a bug too
            try:
                tr = read_transitions(path, state, action, nxt)
            except KdrcError as exc:
                _one_line(exc)
                assert isinstance(exc, DataError), type(exc)
                event("DataError")
                return None
            event("read")
    return tr


# ----------------------------------------------------------------------- properties


@FUZZ
@given(csv_inputs())
@example((b"\xef\xbb\xbfx,a,x_next\r\n1,0,2\r\n", ["x"], ["a"], ["x_next"]))
@example(("\u00e9t\u00e9,a,n\n1,0,1e308\n".encode(), ["\u00e9t\u00e9"], ["a"], ["n"]))
def test_read_transitions_csv(inp):
    data, state, action, nxt = inp
    tr = _read(data, ".csv", state, action, nxt)
    if tr is not None:
        _check_transitions(tr, state, action, nxt, npz=False)


def _crc_damaged() -> bytes:
    """An archive whose first member's data (not its header) has one byte changed."""
    data = bytearray(_npz_bytes({"x": np.arange(4.0), "a": np.zeros(4), "n": np.ones(4)}))
    data[data.index(b"}") + 40] ^= 0xFF  # inside x.npy's array bytes: a bad CRC-32
    return bytes(data)


# what the fuzzing found: each of these raised a non-KdrcError (EOFError, BadZipFile,
# or a ComplexWarning and a silently dropped imaginary part)
_NPZ_FOUND = [
    b"",  # EOFError: No data left in file
    b"PK\x03\x04",  # BadZipFile: File is not a zip file
    _crc_damaged(),  # BadZipFile: Bad CRC-32 for file 'x.npy'
    _npz_bytes({"x": np.arange(2.0) + 1j, "a": np.zeros(2), "n": np.ones(2)}),  # complex
    _npz_bytes({"x": np.array(["1", "2"]), "a": np.zeros(2), "n": np.ones(2)}),  # strings
]


@FUZZ
@given(npz_inputs())
@example((_NPZ_FOUND[0], ["x"], ["a"], ["n"]))
@example((_NPZ_FOUND[1], ["x"], ["a"], ["n"]))
@example((_NPZ_FOUND[2], ["x"], ["a"], ["n"]))
@example((_NPZ_FOUND[3], ["x"], ["a"], ["n"]))
def test_read_transitions_npz(inp):
    data, state, action, nxt = inp
    tr = _read(data, ".npz", state, action, nxt)
    if tr is not None:
        _check_transitions(tr, state, action, nxt, npz=True)


def _load(data: bytes) -> Config | None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "problem.toml"
        path.write_bytes(data)
        with _bounded(), warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                cfg = load_config(path)
            except KdrcError as exc:
                _one_line(exc)
                assert isinstance(exc, ConfigError), type(exc)
                event("ConfigError")
                return None
            event("loaded")
            # round trip: the written form reads back to the same config
            again = parse_config(tomllib.loads(config_to_toml(cfg)), base_dir=d, source=str(path))
            assert config_to_dict(again) == config_to_dict(cfg)
            return cfg


def _huge_horizon() -> bytes:
    """Found by the long fuzz run: horizon = 10**30 raised a TypeError (numpy's
    isfinite on an integer past int64) from the problem's checks."""
    doc = {
        "data": {"path": "data.csv", "state": ["x"], "action": ["a"]},
        "problem": {
            "type": "safety",
            "horizon": 10**30,
            "actions": [[0.0], [1.0]],
            "safe_set": {"lower": [0.0], "upper": [1.0]},
        },
    }
    return tomli_w.dumps(doc).encode()


@FUZZ
@given(toml_inputs())
@example(_huge_horizon())
@example(b"\xef\xbb\xbf" + _huge_horizon().replace(b"\n", b"\r\n"))
@example(_deep(5000, "array").encode())
def test_load_config(data):
    _load(data)


# ----------------------------------------------------------------------- CLI

_runner = CliRunner()


@st.composite
def cli_inputs(draw):
    """(which, problem bytes, data bytes): both valid, or one of them mutated."""
    which = draw(st.sampled_from(["valid", "problem", "data"]))
    seed = draw(st.integers(0, 3))
    if which == "valid":
        problem = tomli_w.dumps(draw(problem_docs())).encode()
    elif which == "problem":
        problem = draw(toml_inputs())
    else:
        problem = tomli_w.dumps(draw(problem_docs())).encode()
    data = _tiny_csv(seed)
    if which == "data":
        data, *_ = draw(csv_inputs())
        # the problem names x, a, x_next: keep a header that has them, most of the time
        if draw(st.booleans()):
            lines = data.split(b"\n", 1)
            data = b"x,a,x_next\n" + (lines[1] if len(lines) > 1 else b"")
    return which, problem, data


@FUZZ_CLI
@given(cli_inputs())
def test_cli_solve(inp):
    which, problem, data = inp
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "problem.toml").write_bytes(problem)
        (Path(d) / "data.csv").write_bytes(data)
        with _bounded():
            res = _runner.invoke(
                app, ["solve", str(Path(d) / "problem.toml"), "--out", str(Path(d) / "out"), "-q"]
            )
        assert "Traceback" not in res.output, res.output
        event(f"{which}: exit {res.exit_code}")
        if res.exit_code == 0:
            assert (Path(d) / "out" / "result.npz").is_file()
            return
        assert which != "valid", f"a valid problem failed: {res.stderr}"
        assert res.exit_code == 1, (res.exit_code, res.output, res.exception)
        assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
        err = res.stderr.strip()
        assert len(err.splitlines()) == 1, err


# ----------------------------------------------------------------------- regressions


@pytest.mark.parametrize(
    ("kind", "depth"), [("array", 100_000), ("inline", 100_000), ("table", 5000)]
)
def test_deeply_nested_toml_is_a_config_error(tmp_path, kind, depth):
    """Found by the fuzzing: nested arrays or inline tables raised RecursionError."""
    path = tmp_path / "problem.toml"
    path.write_text(_deep(depth, kind))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    _one_line(info.value)


@pytest.mark.parametrize(
    "data", _NPZ_FOUND, ids=["empty", "zip-magic", "bad-crc", "complex", "str"]
)
def test_damaged_npz_is_a_data_error(tmp_path, data):
    path = tmp_path / "data.npz"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DataError, match=r"data\.npz") as info:
            read_transitions(path, ["x"], ["a"], ["n"])
    _one_line(info.value)


def test_toml_with_a_bom_reads_like_one_without(tmp_path):
    (tmp_path / "data.csv").write_bytes(_tiny_csv(0))
    text = tomli_w.dumps(
        {
            "data": {"path": "data.csv", "state": ["x"], "action": ["a"]},
            "problem": {
                "type": "safety",
                "horizon": 1,
                "actions": [[0.0], [1.0]],
                "safe_set": {"lower": [0.0], "upper": [5.0]},
            },
        }
    ).encode()
    (tmp_path / "plain.toml").write_bytes(text)
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + text.replace(b"\n", b"\r\n"))
    plain, bom = load_config(tmp_path / "plain.toml"), load_config(tmp_path / "bom.toml")
    assert config_to_dict(plain) == config_to_dict(bom)


@pytest.mark.parametrize(
    ("key", "value"),
    [("horizon", 10**30), ("horizon", 2**63), ("grid", 2**64), ("seed", 10**20)],
)
def test_integers_past_int64_are_a_config_error(tmp_path, key, value):
    """TOML integers have no size limit; a count past int64 is refused where it is read."""
    doc = {
        "data": {"path": "data.csv", "state": ["x"], "action": ["a"]},
        "problem": {
            "type": "safety",
            "horizon": value if key == "horizon" else 1,
            "actions": [[0.0], [1.0]],
            "safe_set": {"lower": [0.0], "upper": [1.0]},
        },
    }
    if key == "grid":
        doc["output"] = {"grid": {"lower": [0.0], "upper": [1.0], "points": [value]}}
    if key == "seed":
        doc["embedding"] = {"seed": value}
    path = tmp_path / "problem.toml"
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(ConfigError, match="<= 9223372036854775807") as info:
        load_config(path)
    _one_line(info.value)
