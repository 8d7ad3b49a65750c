"""Atomic file writes: every file the project writes appears whole or not at all.

A temporary file is written in the destination's folder (same file system), flushed and
fsynced, given the usual umask mode (mkstemp's 0600 would make it private), then moved into
place with `os.replace`; on any error the temporary file is removed and the destination is
left as it was.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def replacing(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[str]:
    """Yields a temporary path beside `path`; whatever was written there replaces `path`
    when the block ends without error. For writers that want a file name (h5py, savefig)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _fsync_dir(directory: Path) -> None:
    """Persists the rename itself (best effort: not every file system fsyncs a folder)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with replacing(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    with replacing(path) as tmp:
        with open(tmp, "w", newline="") as f:
            f.write(text)


def write_json(path: str | os.PathLike, obj: Any, indent: int = 2, **kw) -> None:
    write_text(path, json.dumps(obj, indent=indent, sort_keys=True, **kw) + "\n")
