"""Policy files: a solved policy as a standalone ``.npz`` a controller can load.

:meth:`DPResult.export_policy <kdrc.control.result.DPResult.export_policy>` (and
``kdrc export``) writes the file; :func:`load_policy` reads it back as a callable
``policy(stage, states) -> actions``.  The format (documented in
``docs/policy-format.md``) is a NumPy ``.npz`` archive of plain arrays, no pickles:

``format``, ``format_version``
    ``"kdrc-policy"`` and :data:`FORMAT_VERSION`; another version is refused.
``kdrc_version``
    The version of kdrc that wrote it.
``rule``
    ``"nearest"`` or ``"multilinear"``: how a state between grid points gets its action.
``axis_0``, ..., ``axis_{d-1}``
    The grid: strictly increasing coordinates along each state dimension.
``table``
    (N, n_0, ..., n_{d-1}) integers: at stage k and grid point (i_0, ..., i_{d-1}), the
    row of ``actions`` the policy takes.
``actions``
    (K, p) floats: the action values.
``state_names``, ``action_names``, ``radius``
    What the columns are, and the ambiguity radius the policy was solved for.
``checksum``
    SHA-256 (hex) of every other array: for each name in sorted order, the name, the
    dtype string, ``repr`` of the shape and the raw bytes.  A truncated, damaged or
    edited file is refused, never misread.

Loading needs numpy only (kdrc's error types aside) and takes about a millisecond for
a table of thousands of points.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import os
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kdrc._version import __version__
from kdrc.core.errors import InputError, ResultError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RULES",
    "Policy",
    "checksum",
    "grid_axes",
    "load_policy",
    "write_policy",
]

FORMAT = "kdrc-policy"
FORMAT_VERSION = 1
RULES = ("nearest", "multilinear")


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """The SHA-256 (hex) of a policy file's arrays other than ``checksum`` (see above)."""
    h = hashlib.sha256()
    for name in sorted(set(arrays) - {"checksum"}):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode() + a.dtype.str.encode() + repr(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def grid_axes(points: np.ndarray) -> tuple[list[np.ndarray], np.ndarray] | None:
    """The axes of a tensor-product grid and each point's multi-index, or None.

    ``points`` (G, d) form a tensor grid when the distinct values along each dimension,
    ``n_0, ..., n_{d-1}`` of them, multiply to G and every combination occurs once.

    Returns
    -------
    (axes, index) or None
        ``axes``: d sorted 1-D arrays; ``index``: (G, d) integers, the position of each
        point on each axis.
    """
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[0] == 0:
        return None
    axes, cols = [], []
    for j in range(P.shape[1]):
        ax, inv = np.unique(P[:, j], return_inverse=True)
        axes.append(ax)
        cols.append(inv.reshape(-1))
    shape = tuple(len(a) for a in axes)
    if int(np.prod(shape)) != P.shape[0]:
        return None
    index = np.column_stack(cols)
    flat = np.ravel_multi_index(tuple(index.T), shape)
    if np.unique(flat).size != P.shape[0]:
        return None
    return axes, index


def check_axes(grid, d: int) -> list[np.ndarray]:
    """A user's grid as d strictly increasing finite axes (a 1-D array for d = 1)."""
    if isinstance(grid, np.ndarray) and grid.ndim == 1 and d == 1:
        grid = [grid]
    try:
        axes = [np.asarray(a, dtype=float).reshape(-1) for a in grid]
    except (TypeError, ValueError):
        raise InputError("grid: give one 1-D array of coordinates per state dimension") from None
    if len(axes) != d:
        raise InputError(f"grid: {len(axes)} axes for {d} state dimension(s)")
    for j, a in enumerate(axes):
        if a.size == 0 or not np.all(np.isfinite(a)):
            raise InputError(f"grid axis {j}: expected finite coordinates, got {a!r}")
        if a.size > 1 and not np.all(np.diff(a) > 0):
            raise InputError(f"grid axis {j}: coordinates must be strictly increasing")
    return axes


def write_policy(
    path: str | os.PathLike,
    axes: Sequence[np.ndarray],
    table: np.ndarray,
    actions: np.ndarray,
    *,
    rule: str,
    state_names: Sequence[str],
    action_names: Sequence[str],
    radius: float,
    force: bool = False,
) -> Path:
    """Write a policy file atomically (see the module docstring for the format).

    Parameters
    ----------
    path : path-like
    axes : d 1-D arrays
    table : (N, n_0, ..., n_{d-1}) int array
        Rows of ``actions``.
    actions : (K, p) array
    rule : {"nearest", "multilinear"}
    state_names, action_names : sequence of str
    radius : float
    force : bool
        Replace an existing file; without it an existing file is an error.

    Raises
    ------
    ResultError
        ``path`` exists (without ``force``), is a folder, or cannot be written.
    InputError
        A rule other than those of :data:`RULES`, or arrays that do not fit together.
    """
    from kdrc.io.tables import atomic_write_bytes

    path = Path(path)
    if rule not in RULES:
        raise InputError(f"rule must be one of {list(RULES)}, got {rule!r}")
    if path.is_dir():
        raise ResultError(f"{path}: is a directory, expected a policy file name")
    if path.exists() and not force:
        raise ResultError(f"{path}: exists; use --force (force=True) to replace it")
    acts = np.asarray(actions, dtype=np.float64)
    tab = np.asarray(table)
    if tab.ndim != len(axes) + 1 or tab.shape[1:] != tuple(len(a) for a in axes):
        raise InputError(f"table of shape {tab.shape} does not fit the grid axes")
    if tab.size and not 0 <= tab.min() <= tab.max() < acts.shape[0]:
        raise InputError("table entries must index the action values")
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "kdrc_version": np.array(__version__),
        "rule": np.array(rule),
        "table": tab.astype(np.int64),
        "actions": acts,
        "state_names": np.array(list(state_names), dtype=str),
        "action_names": np.array(list(action_names), dtype=str),
        "radius": np.array(float(radius)),
    }
    for j, a in enumerate(axes):
        arrays[f"axis_{j}"] = np.asarray(a, dtype=np.float64)
    arrays["checksum"] = np.array(checksum(arrays))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError)


@dataclass(frozen=True, eq=False)
class Policy:
    """A loaded policy file: call it as ``policy(stage, states) -> actions``.

    Attributes
    ----------
    axes : tuple of 1-D arrays
        The grid.
    table : (N, n_0, ..., n_{d-1}) int array
    actions : (K, p) array
    rule : {"nearest", "multilinear"}
    state_names, action_names : tuple of str
    radius : float
    kdrc_version : str
        The version of kdrc that wrote the file.
    """

    axes: tuple[np.ndarray, ...]
    table: np.ndarray
    actions: np.ndarray
    rule: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    radius: float
    kdrc_version: str

    @property
    def horizon(self) -> int:
        """Number of decision stages N (stages 0..N-1)."""
        return int(self.table.shape[0])

    @property
    def state_dim(self) -> int:
        return len(self.axes)

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    def __repr__(self) -> str:
        shape = "×".join(str(len(a)) for a in self.axes)
        return (
            f"Policy({self.rule}, {self.horizon} stage(s), grid {shape} over "
            f"{list(self.state_names)}, {self.actions.shape[0]} action value(s) of "
            f"{list(self.action_names)}, radius {self.radius:g})"
        )

    def __call__(self, stage: int, states) -> np.ndarray:
        """Actions at ``stage`` for ``states``.

        Parameters
        ----------
        stage : int
            0..N-1.
        states : (n, d) array
            A 1-D array is n states of a 1-D system, or one state of a d-D system.
            States outside the grid's box get the action at its nearest face.

        Returns
        -------
        (n, p) array
            ``nearest``: the action at the nearest grid point (per axis; a state exactly
            halfway takes the lower one).  ``multilinear``: the multilinear interpolation
            of the action values at the corners of the grid cell that holds the state.
        """
        if isinstance(stage, bool) or not isinstance(stage, int | np.integer):
            raise InputError(f"stage must be an integer in 0..{self.horizon - 1}, got {stage!r}")
        if not 0 <= stage < self.horizon:
            raise InputError(f"stage must be an integer in 0..{self.horizon - 1}, got {stage}")
        d = self.state_dim
        X = np.asarray(states, dtype=np.float64)
        if X.ndim == 1:
            X = X.reshape(1, -1) if (d > 1 and X.size == d) else X.reshape(-1, 1)
        if X.ndim != 2 or X.shape[1] != d:
            raise InputError(f"states: expected shape (n, {d}), got {np.shape(states)}")
        if not np.all(np.isfinite(X)):
            raise InputError("states: non-finite value")
        return lookup(self.axes, self.table[stage], self.actions, self.rule, X)


def lookup(axes, table, actions, rule: str, X: np.ndarray) -> np.ndarray:
    """The actions of one stage's ``table`` (n_0, ..., n_{d-1}) at states ``X`` (n, d)."""
    if rule == "nearest":
        idx = tuple(np.searchsorted((ax[1:] + ax[:-1]) / 2, X[:, j]) for j, ax in enumerate(axes))
        return actions[table[idx]]
    A = actions[table]  # (n_0, ..., n_{d-1}, p)
    lo, hi, t = [], [], []
    for j, ax in enumerate(axes):
        i = np.clip(np.searchsorted(ax, X[:, j]) - 1, 0, max(len(ax) - 2, 0))
        k = np.minimum(i + 1, len(ax) - 1)
        width = np.where(k > i, ax[k] - ax[i], 1.0)
        lo.append(i)
        hi.append(k)
        t.append(np.clip((X[:, j] - ax[i]) / width, 0.0, 1.0))
    out = np.zeros((X.shape[0], actions.shape[1]))
    for corner in itertools.product((0, 1), repeat=len(axes)):
        w = np.ones(X.shape[0])
        for j, c in enumerate(corner):
            w = w * (t[j] if c else 1.0 - t[j])
        out += w[:, None] * A[tuple(hi[j] if c else lo[j] for j, c in enumerate(corner))]
    return out


def load_policy(path: str | os.PathLike) -> Policy:
    """Load a policy file written by :meth:`DPResult.export_policy` or ``kdrc export``.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    Policy
        Callable as ``policy(stage, states) -> actions`` (see :meth:`Policy.__call__`).

    Raises
    ------
    ResultError
        The file is missing, truncated, damaged or edited (its checksum does not match),
        not a kdrc policy file, or of another format version; never misread.
    """
    path = Path(path)
    if not path.is_file():
        raise ResultError(f"{path}: no such policy file")
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ResultError(f"{path}: not a kdrc policy file (a single array)")
        with archive:
            arrays = {k: archive[k] for k in archive.files}
    except _READ_ERRORS as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ResultError(
            f"{path}: cannot read as a policy file (truncated or damaged): {reason}"
        ) from None
    if "format" not in arrays or str(arrays["format"]) != FORMAT:
        raise ResultError(f"{path}: not a kdrc policy file (no format {FORMAT!r})")
    version = arrays.get("format_version")
    if version is None or version.shape != () or version.dtype.kind not in "iu":
        raise ResultError(f"{path}: a kdrc policy file without a format version")
    if int(version) != FORMAT_VERSION:
        raise ResultError(
            f"{path}: policy format version {int(version)}; this kdrc ({__version__}) reads "
            f"version {FORMAT_VERSION} only"
        )
    if "checksum" not in arrays or str(arrays["checksum"]) != checksum(arrays):
        raise ResultError(
            f"{path}: the checksum does not match the contents: the file was damaged or "
            "edited after kdrc wrote it"
        )
    try:
        table = arrays["table"]
        d = table.ndim - 1
        axes = tuple(arrays[f"axis_{j}"] for j in range(d))
        acts = arrays["actions"]
        rule = str(arrays["rule"])
        ok = (
            d >= 1
            and rule in RULES
            and acts.ndim == 2
            and table.shape[1:] == tuple(len(a) for a in axes)
            and (table.size == 0 or 0 <= table.min() <= table.max() < acts.shape[0])
        )
        pol = Policy(
            axes=axes,
            table=table,
            actions=acts,
            rule=rule,
            state_names=tuple(str(s) for s in arrays["state_names"]),
            action_names=tuple(str(s) for s in arrays["action_names"]),
            radius=float(arrays["radius"]),
            kdrc_version=str(arrays["kdrc_version"]),
        )
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise ResultError(f"{path}: a kdrc policy file whose arrays do not fit together")
    return pol
