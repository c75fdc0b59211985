"""Scattered output points: the file ``[output] points = "..."`` names."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kdrc.core.errors import DataError

__all__ = ["read_points"]


def read_points(
    path: str | os.PathLike, names: tuple[str, ...] | list[str], where: str = "output.points"
) -> np.ndarray:
    """Read scattered states from a CSV file (header row) or an ``.npz`` file.

    Parameters
    ----------
    path : path-like
        ``*.npz``: one 1-D array (or (G, 1) array) per name; anything else: a
        CSV with a header row holding ``names`` (other columns are ignored).
    names : sequence of str
        The state column names, in order.
    where : str
        Appended to error messages (the key that named the file).

    Returns
    -------
    (G, n) array

    Raises
    ------
    DataError
        The file does not exist, lacks a named column, has a ragged row or a
        cell that is not a finite number; the message names the file, the line
        and the column, as the data reader's do.
    """
    from kdrc.io.tables import _read_csv, _read_npz

    path = Path(path)
    names = tuple(names)
    if not path.exists():
        raise DataError(f"{path}: points file does not exist ({where})")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a points file ({where})")
    try:
        cols = _read_npz(path, names) if path.suffix.lower() == ".npz" else _read_csv(path, names)
    except DataError as exc:
        raise DataError(f"{exc} ({where})") from None
    for n in names:
        if cols[n].shape[1] != 1:
            raise DataError(
                f"{path}: array {n!r} has {cols[n].shape[1]} columns, expected one ({where})"
            )
    return np.column_stack([cols[n] for n in names])
