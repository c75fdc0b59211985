"""Small input checks shared by the public functions."""

from __future__ import annotations

import numpy as np

from kdrc.core.errors import InputError, NotFittedError, ShapeError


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
