"""Small input checks shared by the public functions."""

from __future__ import annotations

import numpy as np

from kdrc.core.errors import InputError, NotFittedError, ShapeError

#: Largest magnitude accepted in recorded transitions.  Kernels work with
#: squared distances; values beyond 1e150 bring them within a factor 1e8 of
#: float64's overflow (1.8e308), where a sum over dimensions or a variance
#: overflows and numpy prints a RuntimeWarning.
MAX_MAGNITUDE = 1e150

#: Smallest spread (max - min) of a varying data column: below it the squared
#: distances between its values (< 1e-300) underflow towards float64's
#: subnormal range and no kernel bandwidth can resolve them.
MIN_SPREAD = 1e-150


def as_matrix(x, name: str, dim: int | None = None) -> np.ndarray:
    """Return ``x`` as a finite float64 array of shape (n, d).

    A 1-D input is read as n points of dimension 1 when ``dim`` is 1 or None,
    and as a single point when its length equals ``dim`` > 1.
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected a numeric array, got {type(x).__name__}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = (
            arr.reshape(1, -1)
            if (dim is not None and dim > 1 and arr.size == dim)
            else arr[:, None]
        )
    elif arr.ndim != 2:
        raise ShapeError(f"{name}: expected a 2-D array (n, d), got shape {arr.shape}")
    if dim is not None and arr.shape[1] != dim:
        raise ShapeError(
            f"{name}: expected dimension {dim}, got {arr.shape[1]} (shape {arr.shape})"
        )
    check_finite(arr, name)
    return arr


def check_finite(arr: np.ndarray, name: str) -> None:
    """Raise :class:`InputError` naming the first non-finite entry of ``arr``."""
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        where = ", ".join(str(int(i)) for i in bad)
        raise InputError(f"{name}: non-finite value {arr[tuple(bad)]} at index ({where})")


def check_magnitude(arr: np.ndarray, name: str, columns: tuple[str, ...] = ()) -> None:
    """Raise :class:`InputError` at the first entry of ``arr`` beyond :data:`MAX_MAGNITUDE`.

    Parameters
    ----------
    arr : (n, d) finite array
    name : str
        What the rows are (``"states"``), used in the message.
    columns : tuple of str, optional
        The column names; the message names the column of the bad entry.

    Raises
    ------
    InputError
        Naming the column, the row (counting from 0), the value and the limit.
    """
    big = np.abs(arr) > MAX_MAGNITUDE
    if not big.any():
        return
    i, j = (int(v) for v in np.argwhere(big)[0])
    col = f"column {columns[j]!r}" if j < len(columns) else f"column {j}"
    raise InputError(
        f"{name} {col}, row {i} (counting from 0): value {arr[i, j]:.6g} is too large in "
        f"magnitude: kdrc accepts |value| <= {MAX_MAGNITUDE:.0e}, beyond which squared "
        "distances overflow float64; rescale the column (other units)"
    )


def check_spread(values: np.ndarray, name: str, what: str) -> None:
    """Raise :class:`InputError` if a data column is constant or varies too little.

    Parameters
    ----------
    values : (n,) finite array
        One column of the data.
    name : str
        The column, as the user knows it (``"state column 'temp'"``).
    what : str
        What a value of the column is, for the message (``"state"``).

    Raises
    ------
    InputError
        Every value is the same (zero variance: a length scale of a multiple of
        its standard deviation would be 0), or the spread ``max - min`` is
        below :data:`MIN_SPREAD` (squared distances underflow).
    """
    lo, hi = float(np.min(values)), float(np.max(values))
    if lo == hi:
        raise InputError(
            f"{name} is constant: every {what} is {lo!r} (zero variance, so a kernel length "
            "scale of 0.1 × its std would be 0, and the data say nothing about how the "
            "transitions depend on it); drop this coordinate from the state and next-state "
            "columns, or record data where it varies"
        )
    spread = hi - lo
    if spread < MIN_SPREAD:
        raise InputError(
            f"{name} varies only by {spread:.3g} (from {lo:.6g} to {hi:.6g}): below "
            f"{MIN_SPREAD:.0e} squared distances underflow float64 and no kernel can tell "
            "the values apart; rescale the column (other units)"
        )


def check_rows(**arrays: np.ndarray) -> int:
    """Check that every array has the same number of rows; return it."""
    rows = {k: v.shape[0] for k, v in arrays.items()}
    if len(set(rows.values())) > 1:
        desc = ", ".join(f"{k} has {n}" for k, n in rows.items())
        raise ShapeError(f"mismatched numbers of rows: {desc}")
    return next(iter(rows.values()))


def positive(value: float, name: str) -> float:
    """Return ``value`` as float after checking it is finite and > 0."""
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def nonnegative(value: float, name: str) -> float:
    """Return ``value`` as float after checking it is finite and >= 0."""
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def check_is_fitted(estimator, attributes: str | list[str] | tuple[str, ...] | None = None) -> None:
    """Raise :class:`~kdrc.core.errors.NotFittedError` unless ``estimator`` is fitted.

    The rule of scikit-learn's ``check_is_fitted``: an estimator with a
    ``__sklearn_is_fitted__`` method is fitted when it returns True; otherwise
    it is fitted when it has every attribute named in ``attributes`` or, with
    ``attributes=None``, any public attribute whose name ends in ``"_"`` (what
    ``fit`` sets).

    Parameters
    ----------
    estimator : object with a ``fit`` method
    attributes : str or sequence of str, optional
        Fitted attributes that must exist.

    Raises
    ------
    InputError
        ``estimator`` is a class, or has no ``fit`` method.
    NotFittedError
        It is not fitted; the message names its class and says to call ``fit``.
    """
    if isinstance(estimator, type) or not callable(getattr(estimator, "fit", None)):
        what = estimator.__name__ if isinstance(estimator, type) else type(estimator).__name__
        raise InputError(f"expected an estimator instance (with a fit method), got {what}")
    if attributes is not None:
        names = [attributes] if isinstance(attributes, str) else list(attributes)
        fitted = all(hasattr(estimator, a) for a in names)
    elif callable(getattr(estimator, "__sklearn_is_fitted__", None)):
        fitted = bool(estimator.__sklearn_is_fitted__())
    else:
        fitted = any(k.endswith("_") and not k.startswith("__") for k in vars(estimator))
    if not fitted:
        raise NotFittedError(
            f"this {type(estimator).__name__} is not fitted yet: call fit(...) before using it"
        )
