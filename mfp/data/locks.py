"""An exclusive inter-process file lock (fcntl), shared by cache builds and archive unpacking, and
the removal of temporary files that dead processes left next to what the lock guards."""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import shutil
from pathlib import Path

log = logging.getLogger(__name__)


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


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine (a zombie counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def temporary_name(path: str | Path) -> Path:
    """`<path>.tmp-<pid>`: where this process writes `path` before renaming it into place."""
    path = Path(path)
    return path.with_name(f"{path.name}.tmp-{os.getpid()}")


def remove_dead_temporaries(folder: Path, name: str = "*") -> int:
    """Remove `folder/<name>.tmp-<pid>` files and folders whose writer is gone; returns how many.
    `name` may be a glob pattern ("*": the temporaries of everything in `folder`).

    Call it under the lock that guards `name`: every writer of `name` holds that lock, so a
    temporary of another live process can only come from a lock that does not work on this file
    system, and is left alone. This process's own leftovers (an attempt that raised) go too.
    """
    removed = 0
    for tmp in folder.glob(f"{name}.tmp-*") if folder.is_dir() else []:
        suffix = tmp.name.rsplit(".tmp-", 1)[1]
        pid = int(suffix) if suffix.isdigit() else None
        if pid is not None and pid != os.getpid() and pid_alive(pid):
            continue
        log.info("removing %s, left by a killed process", tmp)
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        removed += 1
    return removed
