"""Output files written whole or not at all."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def replaced(path: Path, mode: str = "w", file_mode: int = 0o644) -> Iterator[IO[Any]]:
    """A file (text ``"w"`` or binary ``"wb"``) that becomes ``path`` when the block ends,
    or leaves nothing behind if it raises: a temporary file beside ``path``, flushed to disk
    and renamed over it; permissions ``file_mode`` (0644: a file others read; 0600 for a
    secret). An OSError names ``path`` (a failed write, a full disk, names no file of its
    own)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"replaced: mode must be 'w' or 'wb', got {mode!r}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    except OSError as e:
        raise _naming(e, path) from e
    try:
        os.fchmod(fd, file_mode)  # (mkstemp makes 0600)
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise _naming(e, path) from e
        raise


def _naming(e: OSError, path: Path) -> OSError:
    if e.filename is not None:
        return e
    return OSError(e.errno, e.strerror or str(e), str(path))
