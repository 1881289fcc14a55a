"""Writing files so that a crash leaves the old file or the new one, never half of either."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | Path, write: Callable[[Path], object], suffix: str = ".tmp") -> None:
    """`write(tmp)` to a temporary file beside `path`, fsync it, rename it over `path`, then fsync the
    directory so that the rename itself survives a power cut. `suffix` ends the temporary name (numpy's savez
    insists on `.npz`)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}{suffix}")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    commit(tmp, path)


def commit(tmp: Path, path: Path) -> None:
    """Rename a complete, fsynced temporary file over `path`, then fsync the directory (the rename's own record)."""
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
