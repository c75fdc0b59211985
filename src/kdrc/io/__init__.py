"""Reading and writing: transition tables, atomic file writes, figures."""

from kdrc.io.tables import (
    atomic_write_bytes,
    atomic_write_text,
    file_sha256,
    read_transitions,
    write_table_csv,
    write_transitions_csv,
)

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "file_sha256",
    "read_transitions",
    "write_table_csv",
    "write_transitions_csv",
]
