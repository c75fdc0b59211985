"""Reading and writing: transition tables, atomic file writes, policy files, figures.

The names below are loaded on first use (as in :mod:`kdrc`), so that
:func:`kdrc.load_policy` (:mod:`kdrc.io.policy`) imports neither the CSV reader nor
the folder machinery: a controller that loads a policy file pays for numpy only.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: public name -> the module that defines it
_EXPORTS = {
    **dict.fromkeys(
        (
            "atomic_write_bytes",
            "atomic_write_text",
            "file_sha256",
            "read_transitions",
            "write_table_csv",
            "write_transitions_csv",
        ),
        "kdrc.io.tables",
    ),
    **dict.fromkeys(("Policy", "load_policy"), "kdrc.io.policy"),
}

__all__ = [
    "Policy",
    "atomic_write_bytes",
    "atomic_write_text",
    "file_sha256",
    "load_policy",
    "read_transitions",
    "write_table_csv",
    "write_transitions_csv",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'kdrc.io' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


if TYPE_CHECKING:
    from kdrc.io.policy import Policy, load_policy
    from kdrc.io.tables import (
        atomic_write_bytes,
        atomic_write_text,
        file_sha256,
        read_transitions,
        write_table_csv,
        write_transitions_csv,
    )
