"""What every result records about the run that made it."""

from __future__ import annotations

import platform
import sys
from datetime import UTC, datetime
from typing import Any

from kdrc._version import __version__

__all__ = ["run_metadata"]


def run_metadata(**extra: Any) -> dict[str, Any]:
    """The provenance stamp of a result: package versions, time and platform.

    Parameters
    ----------
    **extra
        Further entries (a command line, run times, ...); they win over the
        stamp's own keys.

    Returns
    -------
    dict
        ``kdrc_version``, ``created`` (UTC, ISO 8601 to the second),
        ``python``, ``numpy``, ``platform``, then ``extra``.
    """
    import numpy as np

    return {
        "kdrc_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "platform": platform.platform(terse=True),
        **extra,
    }
