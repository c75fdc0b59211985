"""Typed exceptions raised by kdrc.

Every error kdrc raises on bad input derives from :class:`KdrcError`, so a
caller (and the command-line tool) can catch one family and print one line.
"""

from __future__ import annotations


class KdrcError(Exception):
    """Base class of every error kdrc raises deliberately."""


class InputError(KdrcError, ValueError):
    """An array, parameter or specification is invalid (NaN, wrong shape, out of range)."""


class ShapeError(InputError):
    """Arrays have inconsistent numbers of rows or columns."""


class ConfigError(KdrcError, ValueError):
    """A problem file or configuration is invalid (unknown key, wrong type, bad value)."""


class DataError(KdrcError, ValueError):
    """A data file cannot be read or holds invalid values."""


class NumericalError(KdrcError, ArithmeticError):
    """A numerical step failed (e.g. a Cholesky factorisation of a non-SPD matrix)."""


class ResultError(KdrcError):
    """A result directory is missing, incomplete, or would overwrite user files."""


class NotFittedError(KdrcError, AttributeError):
    """An estimator was used before ``fit``."""


class ResourceError(KdrcError, MemoryError):
    """A run would need more memory than is available (see :mod:`kdrc.core.resources`)."""


class KdrcWarning(UserWarning):
    """Base class of the warnings kdrc issues deliberately."""


class KdrcResourceWarning(KdrcWarning):
    """A run will take long (an order-of-magnitude estimate, see :mod:`kdrc.core.resources`).

    Not a subclass of the built-in ``ResourceWarning``, which Python hides by default.
    """


class KdrcSupportWarning(KdrcWarning):
    """Output points lie outside the data's support: their weights' effective sample size
    is below a threshold (see :func:`kdrc.solve` and
    :data:`kdrc.control.dp.MIN_EFFECTIVE_SAMPLES`), so their values rest on very few
    transitions and extrapolate."""
