"""Transitions from the containers users hold their data in.

The constructors behind :meth:`Transitions.from_dataframe
<kdrc.core.transitions.Transitions.from_dataframe>`, :meth:`~kdrc.core.transitions.
Transitions.from_episodes` and :meth:`~kdrc.core.transitions.Transitions.from_minari`,
and the check of gymnasium spaces that :mod:`kdrc.gym` shares.  pandas, gymnasium and
minari are never imported here: a DataFrame, a space and a dataset are read through
their public attributes, so this module needs only numpy.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.validation import check_spread

__all__ = [
    "episodes_arrays",
    "frame_arrays",
    "require",
    "space_kind",
]


def require(module: str, extra: str, what: str) -> Any:
    """Import an optional dependency, or raise :class:`InputError` naming the extra.

    Parameters
    ----------
    module : str
        The module to import (``"pandas"``).
    extra : str
        The kdrc extra that installs it (``"pandas"`` for ``kdrc[pandas]``).
    what : str
        What needs it, for the message.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise InputError(
            f"{what} needs the optional package {module!r}, which is not installed; "
            f"install it with: pip install 'kdrc[{extra}]'"
        ) from None


def column_names(
    value, what: str, *, error: type[Exception] = InputError, strings: bool = False
) -> tuple:
    """One or more column names (a single name is a one-name tuple).

    ``strings``: each name must be a non-empty string (files have text headers; a
    DataFrame's columns may be any label).  Anything else raises ``error`` naming
    ``what``.
    """
    if isinstance(value, str):
        value = [value]
    try:
        names = tuple(value)
    except TypeError:
        names = ()
    if not names or (strings and not all(isinstance(n, str) and n for n in names)):
        raise error(f"{what}: give one or more column names, got {value!r}")
    return names


# --------------------------------------------------------------------- DataFrame


def frame_arrays(
    df, state, action, next_state
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...], tuple[str, ...]]:
    """The state, action and next-state arrays of a DataFrame, and the column names.

    Raises
    ------
    InputError
        A named column is missing, appears twice, or is not numeric (object, string,
        categorical, datetime); the numbers of state and next-state columns differ; a
        state or next-state column is constant (see
        :func:`kdrc.io.tables.read_transitions`).
    """
    columns = getattr(df, "columns", None)
    if columns is None or not hasattr(df, "__getitem__"):
        raise InputError(f"expected a pandas DataFrame, got {type(df).__name__}")
    pd = require("pandas", "pandas", "Transitions.from_dataframe")
    st = column_names(state, "state columns")
    ac = column_names(action, "action columns")
    nx = column_names(next_state, "next-state columns")
    if len(st) != len(nx):
        raise InputError(
            f"{len(st)} state column(s) {list(st)} but {len(nx)} next-state column(s) {list(nx)}"
        )
    have = list(columns)

    def column(name) -> np.ndarray:
        hits = sum(1 for c in have if c == name)
        if hits == 0:
            raise InputError(f"the DataFrame has no column named {name!r}; its columns are {have}")
        if hits > 1:
            raise InputError(f"the DataFrame has {hits} columns named {name!r}")
        s = df[name]
        dtype = s.dtype
        if pd.api.types.is_bool_dtype(dtype) or (
            pd.api.types.is_numeric_dtype(dtype) and not pd.api.types.is_complex_dtype(dtype)
        ):
            return np.asarray(s.to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64)
        raise InputError(
            f"the DataFrame's column {name!r} has dtype {dtype}, expected numbers "
            "(int, float or bool); convert it, e.g. df[col].astype(float)"
        )

    X = np.column_stack([column(n) for n in st])
    A = np.column_stack([column(n) for n in ac])
    Xn = np.column_stack([column(n) for n in nx])
    if X.shape[0] == 0:
        raise InputError("the DataFrame has no rows")
    for j, name in enumerate(st):
        _finite_column(X[:, j], name, df)
        check_spread(X[:, j], f"state column {name!r}", "state")
    for j, name in enumerate(ac):
        _finite_column(A[:, j], name, df)
    for j, name in enumerate(nx):
        _finite_column(Xn[:, j], name, df)
        check_spread(Xn[:, j], f"next-state column {name!r}", "next state")
    return X, A, Xn, tuple(str(n) for n in st), tuple(str(n) for n in ac)


def _finite_column(col: np.ndarray, name, df) -> None:
    bad = np.flatnonzero(~np.isfinite(col))
    if bad.size:
        label = df.index[int(bad[0])]
        label = label.item() if isinstance(label, np.generic) else label
        what = "a missing value" if np.isnan(col[bad[0]]) else f"the value {col[bad[0]]}"
        raise InputError(
            f"the DataFrame's column {name!r} has {what} at index {label!r} "
            f"({bad.size} non-finite value(s) in the column)"
        )


# ---------------------------------------------------------------------- episodes


def _episode_list(x, what: str) -> list:
    """A list of per-episode arrays: a 2-D array is one episode, a 3-D array or a
    sequence holds one entry per episode."""
    if isinstance(x, np.ndarray):
        if x.ndim == 2:
            return [x]
        if x.ndim == 3:
            return list(x)
        raise ShapeError(
            f"{what}: a single array must be one episode (T, d) or several (E, T, d), "
            f"got shape {x.shape}; or pass a list with one array per episode"
        )
    if isinstance(x, str | bytes) or not isinstance(x, Sequence):
        raise InputError(
            f"{what}: expected a list with one array per episode, got {type(x).__name__}"
        )
    return list(x)


def _rows(x, what: str, e: int) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"episode {e}: {what} are not numeric arrays") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    elif arr.ndim > 2:
        arr = arr.reshape(arr.shape[0], -1)
    elif arr.ndim == 0:
        raise ShapeError(f"episode {e}: {what} must be an array with one row per step")
    return arr


def episodes_arrays(
    observations, actions, terminations=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Concatenated (states, actions, next states) of a list of episodes.

    Episode ``e`` with observations ``o_0..o_T`` and actions ``a_0..a_{T-1}`` gives the
    transitions ``(o_t, a_t, o_{t+1})``, t < T; with ``terminations`` (T booleans per
    episode, ``terminations[t]``: the step from ``o_t`` ended in a terminal state
    ``o_{t+1}``) only the transitions up to and including the first termination are
    kept.  Returns the arrays and the number of transitions kept per episode.

    Raises
    ------
    ShapeError
        The numbers of episodes differ, an episode's observation rows are not its action
        rows plus one, the dimensions differ between episodes, or a termination flag
        list has the wrong length.
    """
    obs = _episode_list(observations, "observations")
    act = _episode_list(actions, "actions")
    if len(obs) != len(act):
        raise ShapeError(f"{len(obs)} episode(s) of observations but {len(act)} of actions")
    terms = None if terminations is None else _episode_list(terminations, "terminations")
    if terms is not None and len(terms) != len(obs):
        raise ShapeError(f"{len(obs)} episode(s) of observations but {len(terms)} of terminations")
    if not obs:
        raise ShapeError("no episodes")
    X, A, Xn, kept = [], [], [], []
    d = p = None
    for e, (o, a) in enumerate(zip(obs, act, strict=True)):
        O = _rows(o, "observations", e)
        U = _rows(a, "actions", e)
        if O.shape[0] != U.shape[0] + 1:
            raise ShapeError(
                f"episode {e}: {O.shape[0]} observation row(s) and {U.shape[0]} action row(s); "
                "an episode of T steps has T + 1 observations and T actions"
            )
        if d is None:
            d, p = O.shape[1], U.shape[1]
        elif O.shape[1] != d or U.shape[1] != p:
            raise ShapeError(
                f"episode {e}: observations of dimension {O.shape[1]} and actions of "
                f"dimension {U.shape[1]}; episode 0 has {d} and {p}"
            )
        T = U.shape[0]
        if terms is not None:
            flags = np.asarray(terms[e]).reshape(-1)
            if flags.shape[0] != T:
                raise ShapeError(
                    f"episode {e}: {flags.shape[0]} termination flag(s) for {T} step(s)"
                )
            hit = np.flatnonzero(flags.astype(bool))
            if hit.size:
                T = int(hit[0]) + 1  # the step into the terminal state is kept
        X.append(O[:T])
        A.append(U[:T])
        Xn.append(O[1 : T + 1])
        kept.append(T)
    return np.concatenate(X), np.concatenate(A), np.concatenate(Xn), kept


# ------------------------------------------------------------------------ spaces


def space_kind(space, role: str) -> str:
    """``"box"`` or ``"discrete"`` for a gymnasium space kdrc can use, else an error.

    Observations must be a ``Box``; actions a ``Box`` or a ``Discrete``.  The space is
    recognised by its class name and attributes (gymnasium is not imported).

    Raises
    ------
    InputError
        Naming the space and what is supported.
    """
    name = type(space).__name__
    if name == "Box" and hasattr(space, "low") and hasattr(space, "shape"):
        return "box"
    if role == "action" and name == "Discrete" and hasattr(space, "n"):
        return "discrete"
    wanted = "a Box" if role == "observation" else "a Box or a Discrete"
    raise InputError(
        f"unsupported {role} space {space!r} ({name}): kdrc needs {wanted} {role} space"
    )
