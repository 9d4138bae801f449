"""Atomic file writes: a file is replaced all at once, never left half written."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: int | None = None) -> Iterator[Path]:
    """Write ``path`` all at once: yields a temporary path in the same folder, which is
    fsynced and renamed onto ``path`` (``os.replace``, atomic on POSIX) when the block ends
    without an exception, and removed otherwise. An interrupted write leaves either the old
    file or the complete new one, never a torn one. ``mode``: the file's permissions (default
    0666 less the umask)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    # mkstemp's 0600 would hide results from the user's group; a private cache asks for it
    os.fchmod(fd, 0o666 & ~_umask() if mode is None else mode)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # the rename itself durable; not every FS allows it
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def _umask() -> int:
    """The process's umask (read by setting it, so set back at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_bytes(data: bytes, path: str | Path) -> None:
    with atomic_write(path) as tmp:
        tmp.write_bytes(data)
