"""One run at a time per run directory.

Hydra names a run directory by the second it started and the run name
(`<time>_<run_name>`), so two runs of one experiment started within the same second get the
same directory. They would then write one CSV log, one set of checkpoints and one metrics.json,
and corrupt each other (Lightning's CSV logger fails on the other run's columns; checkpoints
and metrics are silently overwritten). Sequential reuse is a feature: resuming with
`hydra.run.dir=<run> ckpt_path=last`.

`holding(out)` (`claim`, then `release`) therefore takes a lock file in the directory for the
duration of the run: the process id, host and start time of the run that holds it. A second run
that finds the lock held by a live process stops at once with `RunDirectoryInUse` (before it
writes anything), naming the directory, the holder and the fix. A lock left by a run that died
without releasing it (its process no longer exists on this host, is a zombie, or its pid now
belongs to a later process) is taken over. Only the process that writes the run's results
(global rank 0) claims: the other DDP ranks of the same run share the directory.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOCK_NAME = ".mfp-run.lock"


class RunDirectoryInUse(RuntimeError):
    """Another live run holds this run directory."""


def _start_ticks(pid: int) -> int | None:
    """The process's start time (clock ticks since boot, /proc/<pid>/stat), or None where /proc
    cannot tell (no such process, a zombie, or not Linux)."""
    try:
        rest = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if rest[0] == "Z" else int(rest[19])


def _alive(holder: dict) -> bool:
    """Whether the lock's process still runs: its pid exists and, where /proc tells, it is the
    same process (not a zombie, not a later process that reused the pid)."""
    pid = holder["pid"]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        pass
    if Path("/proc/self/stat").exists():
        ticks = _start_ticks(pid)
        return ticks is not None and holder.get("started") in (None, ticks)
    return True


def _me() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "started": _start_ticks(os.getpid())}


def _holder(lock: Path) -> dict | None:
    """The lock's {pid, host, started}, or None if it is unreadable (being written, or damaged)."""
    try:
        info = json.loads(lock.read_text())
        return info if isinstance(info, dict) and isinstance(info.get("pid"), int) else None
    except (OSError, ValueError):
        return None


def _write_new(lock: Path, info: dict) -> bool:
    """Create the lock with `info` if it does not exist; False if it does."""
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(info))
    return True


def claim(out: Path) -> Path:
    """Take `out`'s lock for this process (see the module docstring); returns the lock path."""
    lock = Path(out) / LOCK_NAME
    me = _me()
    for _ in range(3):  # a stale lock is replaced at most a couple of times under a race
        if _write_new(lock, me):
            return lock
        holder = _holder(lock)
        if holder == me:
            return lock
        if holder is not None and (holder.get("host") != me["host"] or _alive(holder)):
            where = (f"process {holder['pid']} on {holder.get('host')}"
                     if holder.get("host") != me["host"] else f"process {holder['pid']}")
            raise RunDirectoryInUse(
                f"run directory {out} is in use by another run ({where}, lock file {lock}). "
                "Two runs started in the same second with the same run_name get the same "
                "directory: start them a second apart, give each its own run_name, or set "
                "hydra.run.dir per run. If that run is no longer running, delete the lock file.")
        if holder is None:  # being written by a racing process: read it again shortly
            time.sleep(0.05)
        else:  # its run died without releasing it
            lock.unlink(missing_ok=True)
    raise RunDirectoryInUse(f"could not take the lock {lock} of run directory {out}: another "
                            "process keeps replacing it; run one process per directory")


def release(lock: Path) -> None:
    """Remove the lock if this process still holds it."""
    if _holder(lock) == _me():
        lock.unlink(missing_ok=True)


@contextmanager
def holding(out: Path) -> Iterator[Path]:
    """`out`'s lock for the duration of the block: `claim`, then `release` however it ends."""
    lock = claim(out)
    try:
        yield lock
    finally:
        release(lock)
