"""Atomic output files: write to a temporary file in the same folder, then ``os.replace`` it.

A failure (an exception, Ctrl-C, a full disk) while writing leaves neither a partial file
nor a damaged previous version: the target is either untouched or the complete new file.
``os.replace`` is atomic on POSIX and Windows when source and target share a file system,
which a temporary file in the target's own folder guarantees.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO


_UMASK: list[int] = []
_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    # The process umask, read once: reading it means setting it (os.umask), which is process-wide,
    # so two threads writing files at once could otherwise leave it at 0 for the whole process.
    with _UMASK_LOCK:
        if not _UMASK:
            u = os.umask(0)
            os.umask(u)
            _UMASK.append(u)
        return _UMASK[0]


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", *, newline: str | None = None,
                 encoding: str | None = None) -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on success rename it onto ``path``.

    **Arguments:** ``path`` the target; ``mode`` ``"w"`` (text) or ``"wb"`` (bytes);
    ``newline``, ``encoding`` as for :func:`open` (text mode). The parent folder is created
    if missing. On any exception the temporary file is removed and ``path`` is untouched.
    The new file gets the permissions a plain ``open`` would give (umask), not mkstemp's 0600.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        kw = {} if mode == "wb" else {"newline": newline, "encoding": encoding}
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def write_text_atomic(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, "w", encoding=encoding) as fh:
        fh.write(text)


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two paths name the same file (resolving links; an absent file compares by path)."""
    pa, pb = Path(a), Path(b)
    try:
        if pa.exists() and pb.exists():
            return os.path.samefile(pa, pb)
    except OSError:
        pass
    return pa.resolve() == pb.resolve()


def check_output_not_input(out: str | os.PathLike, inputs, *, out_name: str = "--out") -> None:
    """Raise ``ValueError`` if the output path ``out`` names one of the input files.

    ``inputs``: ``(name, path)`` pairs (``path`` may be None: skipped), e.g.
    ``[("--params", args.params)]``; the message names both options and the path.
    """
    for name, p in inputs:
        if p is not None and same_file(out, p):
            raise ValueError(f"{out_name} {out} is the input file {name} {p}: refusing to overwrite an input "
                             "(choose another output path)")
