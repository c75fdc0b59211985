"""Folders written atomically, and the JSON kdrc writes into them.

:class:`Staging` builds a folder next to its destination under a temporary name
and renames (or, into an existing folder with ``force``, merges) it into place,
manifests last, so an interrupted write leaves nothing a reader accepts as
complete.  The result store (:mod:`kdrc.control.store`), the experiments and
the command line write through it.

One writer at a time per destination: a :class:`Staging` holds an exclusive
``flock`` on ``.NAME.kdrc-lock`` next to the destination ``NAME`` from before
its temporary folder is made until it is committed or removed, and a second
writer of the same folder fails at once with a one-line :class:`ResultError`
(so two concurrent writes never merge their files into one folder).  The lock
is released by the kernel when its process dies, so a killed writer never
blocks the next one; and, holding the lock, a writer removes the temporary
folders a killed writer of the same destination left (exactly the names
``.NAME.kdrc-tmp-XXXXXXXX``, next to the destination and inside it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kdrc.core.errors import ResultError
from kdrc.io.tables import _umask

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no lock, one writer is assumed
    fcntl = None  # type: ignore[assignment]

__all__ = ["MANIFEST", "Staging", "check_output_dir", "json_text", "jsonable"]

#: The file a complete folder lists its files and their hashes in; written last.
MANIFEST = "manifest.json"
_TMP_MARK = ".kdrc-tmp-"
_LOCK_MARK = ".kdrc-lock"
#: The random part of :func:`tempfile.mkdtemp`'s names.
_TMP_RANDOM = r"[a-z0-9_]{8}"


def _tmp_name(final: Path) -> re.Pattern[str]:
    """The names of :class:`Staging`'s temporary folders for the destination ``final``."""
    return re.compile(re.escape(f".{final.name}{_TMP_MARK}") + _TMP_RANDOM)


def _remove_stale(final: Path) -> None:
    """Remove temporary folders of ``final`` left by killed writers (the lock is held, so
    none of them is in use): only real folders whose names match :func:`_tmp_name`."""
    pattern = _tmp_name(final)
    for where in (final.parent, final):
        try:
            entries = list(os.scandir(where))
        except OSError:  # final does not exist (yet), or cannot be listed
            continue
        for e in entries:
            if pattern.fullmatch(e.name) and e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path, ignore_errors=True)


class _Lock:
    """An exclusive, non-blocking ``flock`` on ``.NAME.kdrc-lock`` next to ``final``.

    The file is removed on release.  Whoever locks a file checks that it is still the
    one at the path (not one a releasing writer just unlinked), and otherwise tries
    again, so two writers never both hold "the" lock.
    """

    def __init__(self, final: Path):
        self.final = final
        self.path = final.parent / f".{final.name}{_LOCK_MARK}"
        self.fd: int | None = None

    def acquire(self) -> None:
        if fcntl is None:  # pragma: no cover
            return
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise ResultError(
                    f"{self.final}: another kdrc is writing this folder now; "
                    "nothing was written (run again when it has finished)"
                ) from None
            except OSError:
                os.close(fd)
                raise
            try:
                current = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                current = False
            if current:
                self.fd = fd
                return
            os.close(fd)  # the lock of a writer that has just finished: take the next one
        raise ResultError(f"{self.final}: cannot lock {self.path}")  # pragma: no cover

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        os.close(self.fd)
        self.fd = None


def _nearest_existing(p: Path) -> Path:
    q = p
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def check_output_dir(directory: str | os.PathLike, force: bool = False) -> Path:
    """Check that a result can be written to ``directory``; return it as an absolute path.

    Raises
    ------
    ResultError
        ``directory`` exists and is not a folder, or is a non-empty folder
        and ``force`` is False, or it cannot be created or written.
    """
    p = Path(os.path.abspath(os.path.expanduser(directory)))
    if p.exists():
        if not p.is_dir():
            raise ResultError(f"{directory}: exists and is not a folder")
        if any(p.iterdir()) and not force:
            raise ResultError(
                f"{directory}: folder exists and is not empty; use --force (force=True) to "
                "write kdrc's files there (nothing else is deleted or changed)"
            )
        probe = p
    else:
        probe = _nearest_existing(p.parent)
        if not probe.is_dir():
            raise ResultError(f"{directory}: cannot create it: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ResultError(f"{directory}: cannot write there: {probe} is not writable")
    return p


class Staging:
    """A temporary folder next to a destination, renamed (or merged) into it at the end.

    Use as a context manager::

        with Staging(directory, force) as tmp:
            ...write files into tmp...
        # committed here; on an exception the temporary folder is removed

    Manifests (``manifest.json``) are moved last, and any manifest of a
    result being replaced is removed first, so an interrupted commit leaves
    no folder that :func:`load_result` accepts.
    """

    def __init__(self, directory: str | os.PathLike, force: bool = False):
        self.final = check_output_dir(directory, force)
        self.force = force
        self.path: Path | None = None
        self._lock = _Lock(self.final)

    def __enter__(self) -> Path:
        # next to the destination, or inside it when it exists (same file system either way)
        try:
            self.final.parent.mkdir(parents=True, exist_ok=True)
            self._lock.acquire()
        except OSError as exc:
            raise ResultError(f"{self.final}: cannot write there: {exc.strerror or exc}") from None
        try:
            _remove_stale(self.final)
            parent = self.final if self.final.is_dir() else self.final.parent
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name}{_TMP_MARK}", dir=parent))
            os.chmod(self.path, 0o777 & ~_umask())  # mkdtemp makes 0700
        except OSError as exc:
            self.abort()
            raise ResultError(f"{self.final}: cannot write there: {exc.strerror or exc}") from None
        except BaseException:
            self.abort()
            raise
        return self.path

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        try:
            self.commit()
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Remove the temporary folder and release the destination."""
        try:
            if self.path is not None and self.path.exists():
                shutil.rmtree(self.path, ignore_errors=True)
            self.path = None
        finally:
            self._lock.release()

    def commit(self) -> Path:
        """Move the temporary folder's files into place (manifests last); release."""
        tmp, final = self.path, self.final
        assert tmp is not None
        try:
            if not final.exists():
                os.rename(tmp, final)
                self.path = None
                self._lock.release()
                return final
            # an existing folder (empty, or non-empty with force) is kept, so that its
            # permissions, and a shell sitting in it, stay as they are; files move in
            if any(p != tmp for p in final.iterdir()) and not self.force:  # filled meanwhile
                raise ResultError(f"{final}: folder exists and is not empty; use --force")
            _check_merge(tmp, final)
            _merge(tmp, final)
        except OSError as exc:
            raise ResultError(f"{final}: cannot write: {exc.strerror or exc}") from None
        shutil.rmtree(tmp, ignore_errors=True)
        self.path = None
        self._lock.release()
        return final


def _walk(src: Path) -> Iterator[Path]:
    for p in sorted(src.rglob("*")):
        yield p.relative_to(src)


def _check_merge(src: Path, dst: Path) -> None:
    for rel in _walk(src):
        s, d = src / rel, dst / rel
        if d.exists() and s.is_dir() != d.is_dir():
            kind = "a folder" if d.is_dir() else "a file"
            raise ResultError(f"{d}: is {kind} of yours; kdrc would replace it, so it stops here")


def _merge(src: Path, dst: Path) -> None:
    rels = list(_walk(src))
    manifests = [r for r in rels if r.name == MANIFEST]
    for r in manifests:  # invalidate what is being replaced first
        with contextlib.suppress(FileNotFoundError):
            os.unlink(dst / r)
    for r in rels:
        s, d = src / r, dst / r
        if s.is_dir():
            d.mkdir(exist_ok=True)
        elif r.name != MANIFEST:
            os.replace(s, d)
    for r in manifests:
        os.replace(src / r, dst / r)


# ---------------------------------------------------------------- JSON


def jsonable(v: Any) -> Any:
    """``v`` as plain JSON values: arrays as lists, dataclasses as dicts, non-finite floats
    as strings ('inf', 'nan'), anything else unknown by its repr."""
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, np.bool_ | bool):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating | float):
        f = float(v)
        return f if math.isfinite(f) else str(f)
    if isinstance(v, Path):
        return str(v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return jsonable(dataclasses.asdict(v))
    if v is None or isinstance(v, str | int):
        return v
    return repr(v)


def json_text(obj: Any) -> str:
    """``obj`` as indented JSON text (see :func:`jsonable`), ending with a newline."""
    return json.dumps(jsonable(obj), indent=2, ensure_ascii=False) + "\n"
