"""Output edge: files and figures written from results (never imported by the numerical core).

This package's ``__init__`` holds only the atomic file writer (standard
library); :mod:`jaxmm.report.figures` imports matplotlib and is loaded only
by the CLI/report code that draws.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def _default_mode() -> int:
    """0o666 less the process umask: the mode an ordinary ``open(path, "w")`` would give."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Write a file so that it appears complete under its final name, or not at all.

    ``write(f)`` fills a binary file object opened on a temporary name in the
    same directory (``.NAME.XXXX.tmp``); the data is flushed and fsynced, then
    the file is moved over ``path`` with :func:`os.replace` (atomic on POSIX
    and Windows for one filesystem). Any exception (KeyboardInterrupt
    included) removes the temporary file and leaves an existing ``path``
    untouched. Returns ``path`` as a Path.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _default_mode())  # mkstemp creates 0o600
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """:func:`write_atomic` for UTF-8 text."""
    return write_atomic(path, lambda f: f.write(text.encode("utf-8")))


__all__ = ["write_atomic", "write_text_atomic"]
