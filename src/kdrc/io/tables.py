"""Reading and writing recorded transitions (CSV with a header row, or .npz).

A data file holds one transition per row.  The columns that make up the
state, the action and the next state are chosen by name:

* **CSV** — the first row is a header of column names; every other row holds
  one number per column (a trailing blank line is fine).  Only the named
  columns are read, but every row must have as many cells as the header.
* **.npz** — one array per name: a 1-D array of length m is one column; a 2-D
  array (m, k) named ``x`` contributes k columns, named ``x[0]``, ..., ``x[k-1]``.
* **.parquet** — read with pandas (the optional extra ``kdrc[pandas]``, which brings
  pyarrow), then as :meth:`Transitions.from_dataframe
  <kdrc.core.transitions.Transitions.from_dataframe>`.

Every problem is reported as a :class:`~kdrc.core.errors.DataError` whose message
names the file and, where it applies, the line number and the column, e.g.
``tcl.csv, line 12, column 'temp': not a number: 'abc'``.

Writes are atomic: the file is written next to its destination under a
temporary name and renamed over it, so a reader never sees half a file.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import math
import os
import tempfile
import zipfile
import zlib
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from kdrc.core.errors import DataError, KdrcError, ResultError
from kdrc.core.sources import column_names
from kdrc.core.transitions import Transitions
from kdrc.core.validation import MAX_MAGNITUDE, check_spread

__all__ = [
    "atomic_write_bytes",
    "atomic_write_chunks",
    "atomic_write_text",
    "file_sha256",
    "read_transitions",
    "write_table_csv",
    "write_transitions_csv",
]


# ----------------------------------------------------------------------- reading


def _names(value, what: str) -> tuple[str, ...]:
    return column_names(value, what, error=DataError, strings=True)


def read_transitions(
    path: str | os.PathLike,
    state: Sequence[str] | str,
    action: Sequence[str] | str,
    next_state: Sequence[str] | str,
) -> Transitions:
    """Read transitions from a CSV file with a header row or from an ``.npz`` file.

    Parameters
    ----------
    path : path-like
        ``*.npz`` is read with :func:`numpy.load`, ``*.parquet`` with pandas (the
        ``kdrc[pandas]`` extra); anything else as CSV.
    state, action, next_state : sequence of str
        Column (or array) names of the state, the action and the next state,
        in order.

    Returns
    -------
    Transitions
        With ``state_names`` and ``action_names`` set to the column names.

    Raises
    ------
    DataError
        The file does not exist or cannot be read, a named column is
        missing, a row is ragged, a cell is not a number or not finite; the
        message names the file, the line and the column.  Also the numeric
        checks of the data's boundary (see Notes).

    Notes
    -----
    Numeric checks, each naming the file, the column and the value:

    * a value beyond ±1e150 (:data:`~kdrc.core.validation.MAX_MAGNITUDE`),
      whose squared distances would overflow float64 (with the CSV line, or
      the .npz row);
    * a state or next-state column that is constant (zero variance: the
      default kernel's length scale, 0.1 × its std, would be 0, and the data
      say nothing about that coordinate), or whose values spread by less than
      1e-150 (:data:`~kdrc.core.validation.MIN_SPREAD`: squared distances
      underflow).  Action columns may be constant: data of one action are
      fine for a problem with that action (the solve refuses a problem action
      the data never took, with the delta action kernel).

    Exact duplicate rows are kept as repeated samples, without a warning.
    """
    path = Path(path)
    state = _names(state, "state columns")
    action = _names(action, "action columns")
    next_state = _names(next_state, "next-state columns")
    if len(state) != len(next_state):
        raise DataError(
            f"{path}: {len(state)} state column(s) {list(state)} but {len(next_state)} "
            f"next-state column(s) {list(next_state)}"
        )
    if not path.exists():
        raise DataError(f"{path}: data file does not exist")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a data file")
    wanted = [*state, *action, *next_state]
    if path.suffix.lower() == ".parquet":
        return _read_parquet(path, state, action, next_state)
    if path.suffix.lower() == ".npz":
        cols = _read_npz(path, wanted)
    else:
        cols = _read_csv(path, wanted)
    X = np.column_stack([cols[n] for n in state])
    A = np.column_stack([cols[n] for n in action])
    Xn = np.column_stack([cols[n] for n in next_state])

    def expand(names: Sequence[str]) -> tuple[str, ...]:
        # a 2-D .npz array "x" of k columns gives the names x[0], ..., x[k-1]
        out: list[str] = []
        for n in names:
            k = cols[n].shape[1]
            out.extend([n] if k == 1 else [f"{n}[{j}]" for j in range(k)])
        return tuple(out)

    try:
        tr = Transitions(X, A, Xn, expand(state), expand(action))
        _check_spreads(tr, expand(next_state))
    except KdrcError as exc:
        raise DataError(f"{path}: {exc}") from exc
    return tr


def _read_parquet(path: Path, state, action, next_state) -> Transitions:
    from kdrc.core.sources import require

    try:
        pd = require("pandas", "pandas", f"{path}: reading a .parquet file")
        require("pyarrow", "pandas", f"{path}: reading a .parquet file")
    except KdrcError as exc:
        raise DataError(str(exc)) from None
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises its own types for a damaged file
        raise DataError(f"{path}: cannot read as Parquet: {_reason(exc)}") from exc
    try:
        return Transitions.from_dataframe(df, state, action, next_state)
    except KdrcError as exc:
        raise DataError(f"{path}: {exc}") from exc


def _check_spreads(tr: Transitions, next_names: Sequence[str]) -> None:
    """Refuse constant (or unresolvably narrow) state and next-state columns."""
    for j, name in enumerate(tr.state_names):
        check_spread(tr.states[:, j], f"state column {name!r}", "state")
    for j, name in enumerate(next_names):
        check_spread(tr.next_states[:, j], f"next-state column {name!r}", "next state")


def _read_csv(path: Path, wanted: Sequence[str]) -> dict[str, np.ndarray]:
    try:
        fh = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    with fh:
        reader = csv.reader(fh, skipinitialspace=True)
        try:
            header = next(reader, None)
            while header is not None and not any(c.strip() for c in header):
                header = next(reader, None)  # leading blank lines
            if header is None:
                raise DataError(f"{path}: the file is empty (expected a header row)")
            header = [c.strip() for c in header]
            header_line = reader.line_num
            seen: dict[str, int] = {}
            for j, name in enumerate(header):
                if name in seen and name in wanted:
                    raise DataError(
                        f"{path}, line {header_line}: column {name!r} appears twice in the header"
                    )
                seen.setdefault(name, j)
            missing = [n for n in wanted if n not in seen]
            if missing:
                raise DataError(
                    f"{path}, line {header_line}: no column named {missing[0]!r}; "
                    f"the header has {header}"
                )
            index = {n: seen[n] for n in wanted}
            data: dict[str, list[float]] = {n: [] for n in index}
            ncol = len(header)
            for row in reader:
                if not row or (len(row) == 1 and not row[0].strip()):
                    continue  # blank line
                line = reader.line_num
                if len(row) != ncol:
                    raise DataError(
                        f"{path}, line {line}: ragged row: {len(row)} cell(s), "
                        f"the header has {ncol}"
                    )
                for name, j in index.items():
                    cell = row[j].strip()
                    try:
                        v = float(cell)
                    except ValueError:
                        what = "empty cell" if not cell else f"not a number: {cell!r}"
                        raise DataError(f"{path}, line {line}, column {name!r}: {what}") from None
                    if not math.isfinite(v):
                        raise DataError(
                            f"{path}, line {line}, column {name!r}: non-finite value {cell!r}"
                        )
                    if abs(v) > MAX_MAGNITUDE:
                        raise DataError(
                            f"{path}, line {line}, column {name!r}: value {cell!r} is too large "
                            f"in magnitude: |value| <= {MAX_MAGNITUDE:.0e} is accepted, beyond "
                            "which squared distances overflow float64; rescale the column"
                        )
                    data[name].append(v)
        except csv.Error as exc:
            raise DataError(f"{path}, line {reader.line_num}: malformed CSV: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise DataError(f"{path}: not a UTF-8 text file ({exc.reason})") from exc
    if not data[wanted[0]]:
        raise DataError(f"{path}: no data rows after the header")
    return {n: np.asarray(v, dtype=np.float64)[:, None] for n, v in data.items()}


# what a damaged archive can raise: zipfile and zlib errors, a truncated member, a bad
# .npy header, an object array (refused: allow_pickle=False), a compression zipfile lacks
_NPZ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError)


def _reason(exc: BaseException) -> str:
    """An exception's message on one line (never empty)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def _read_npz(path: Path, wanted: Sequence[str]) -> dict[str, np.ndarray]:
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    with fh:
        try:
            archive = np.load(fh, allow_pickle=False)
        except _NPZ_ERRORS as exc:
            raise DataError(f"{path}: cannot read as .npz: {_reason(exc)}") from exc
        if not hasattr(archive, "files"):
            raise DataError(f"{path}: not an .npz archive (a single array); name the arrays")
        with archive:
            return _npz_columns(path, archive, wanted)


def _npz_columns(path: Path, archive, wanted: Sequence[str]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    rows: int | None = None
    for name in wanted:
        if name not in archive.files:
            raise DataError(
                f"{path}: no array named {name!r}; the archive has {sorted(archive.files)}"
            )
        try:
            raw = archive[name]
        except _NPZ_ERRORS as exc:
            raise DataError(f"{path}: array {name!r} cannot be read: {_reason(exc)}") from exc
        if not isinstance(raw, np.ndarray) or raw.dtype.kind not in "biuf":
            what = raw.dtype if isinstance(raw, np.ndarray) else type(raw).__name__
            raise DataError(f"{path}: array {name!r} holds {what}, expected real numbers")
        arr = np.asarray(raw, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2:
            raise DataError(
                f"{path}: array {name!r} must be 1-D (m,) or 2-D (m, k), shape {arr.shape}"
            )
        if rows is not None and arr.shape[0] != rows:
            raise DataError(
                f"{path}: array {name!r} has {arr.shape[0]} rows, the others have {rows}"
            )
        rows = arr.shape[0]
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            i, j = (int(v) for v in bad[0])
            raise DataError(
                f"{path}: array {name!r}, row {i}, column {j}: non-finite value {arr[i, j]}"
            )
        big = np.argwhere(np.abs(arr) > MAX_MAGNITUDE)
        if big.size:
            i, j = (int(v) for v in big[0])
            raise DataError(
                f"{path}: array {name!r}, row {i}, column {j}: value {arr[i, j]:.6g} is too "
                f"large in magnitude: |value| <= {MAX_MAGNITUDE:.0e} is accepted, beyond "
                "which squared distances overflow float64; rescale the array"
            )
        out[name] = arr
    if not rows:
        raise DataError(f"{path}: the arrays are empty")
    return out


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------- writing


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + rename).

    Raises
    ------
    ResultError
        The destination cannot be written (missing or read-only folder, a
        path through a file, ...).
    """
    return atomic_write_chunks(path, (data,))


def atomic_write_chunks(path: str | os.PathLike, chunks: Iterable[bytes | str]) -> Path:
    """Write the concatenation of ``chunks`` (bytes, or text as UTF-8) to ``path``
    atomically: a large file is written piece by piece, never held whole in memory.

    Raises
    ------
    ResultError
        The destination cannot be written (see :func:`atomic_write_bytes`).
    """
    path = Path(path)
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as fh:
            for chunk in chunks:
                fh.write(chunk.encode("utf-8") if isinstance(chunk, str) else chunk)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise ResultError(f"{path}: cannot write: {exc.strerror or exc}") from exc
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, str):
        return v
    if isinstance(v, bool | np.bool_):
        return str(int(v))
    if isinstance(v, int | np.integer):
        return str(int(v))
    f = float(v)
    if math.isnan(f):
        return ""
    return repr(f)


def table_csv(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """A CSV text with ``header`` and ``rows``; floats written exactly (``repr``)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([_fmt(v) for v in row])
    return buf.getvalue()


def write_table_csv(path: str | os.PathLike, header: Sequence[str], rows: Iterable[Sequence]):
    """Write a CSV table atomically; NaN and None are written as empty cells."""
    return atomic_write_text(path, table_csv(header, rows))


def write_transitions_csv(
    transitions: Transitions,
    path: str | os.PathLike,
    *,
    next_state_names: Sequence[str] | None = None,
    force: bool = False,
) -> Path:
    """Write transitions to a CSV file atomically.

    Columns: the state names, the action names, then the next-state names
    (default: each state name with ``_next`` appended).  Values are written
    with full precision, so reading the file back gives the same numbers.

    Parameters
    ----------
    force : bool
        Replace an existing file; without it an existing file is an error.
    """
    path = Path(path)
    if path.exists() and not force:
        raise ResultError(f"{path}: exists; use --force (force=True) to replace it")
    if path.is_dir():
        raise ResultError(f"{path}: is a directory")
    nn = tuple(next_state_names or (f"{n}_next" for n in transitions.state_names))
    if len(nn) != transitions.state_dim:
        raise DataError(f"{len(nn)} next-state names for {transitions.state_dim} state dimensions")
    header = [*transitions.state_names, *transitions.action_names, *nn]
    M = np.hstack([transitions.states, transitions.actions, transitions.next_states])
    return write_table_csv(path, header, M.tolist())
