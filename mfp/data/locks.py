"""An exclusive inter-process file lock (fcntl), shared by cache builds and archive unpacking."""

from __future__ import annotations

import contextlib
import fcntl
from pathlib import Path


@contextlib.contextmanager
def file_lock(path: str | Path):
    """Hold an exclusive lock on `path` (created if missing) for the duration of the block.

    Serialises builders across processes and DDP ranks on one machine: the second process
    waits, then finds the finished result.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
