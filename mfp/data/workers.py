"""A fail-fast process pool for preprocessing: a dead worker is an error naming its job.

`multiprocessing.Pool.imap_unordered` never notices a worker killed by a signal (the OOM
killer sends SIGKILL): it waits forever for the lost result. `ProcessPoolExecutor` notices, but
its `BrokenProcessPool` cannot say which job the dead worker held. Here each worker has a pipe
of its own and is handed one job at a time; the parent waits on the pipes and the processes'
sentinels together, so a death is seen as it happens and the job it took down is known.

No worker outlives the parent. Workers ignore SIGINT (Ctrl-C reaches the whole process group;
the parent handles it and stops them) and ask the kernel to SIGKILL them when the parent dies
(`PR_SET_PDEATHSIG` on Linux; elsewhere a thread that watches the parent id), which covers a
parent ended by SIGTERM or SIGKILL, where no Python code of the parent runs. The pool's exit
kills whatever still runs when the parent stops early for any reason.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import wait

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class WorkerFailed(RuntimeError):
    """A worker died (killed, or crashed in C) or let an exception escape while running a job.

    Attributes:
        position: index of the job in the list given to `imap_unordered` (None: the worker was
            idle when it died).
        exitcode: the process's exit status (negative: the signal that ended it), None when
            the job raised instead.
    """

    def __init__(self, position: int | None, exitcode: int | None, cause: BaseException | None = None):
        self.position, self.exitcode = position, exitcode
        if cause is not None:
            what = f"raised {type(cause).__name__}: {cause}"
        elif exitcode is not None and exitcode < 0:
            name = signal.Signals(-exitcode).name if -exitcode in signal.valid_signals() else -exitcode
            what = f"was killed by {name}" + (" (the out-of-memory killer sends SIGKILL)"
                                              if exitcode == -signal.SIGKILL else "")
        else:
            what = f"exited with status {exitcode}"
        super().__init__(f"a preprocessing worker {what}")


def _die_with_parent(parent: int) -> None:
    """Arrange for this worker to end when the process that started it ends."""
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if not armed:
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.2)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)


def _worker(conn, fn: Callable, parent: int) -> None:
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not a handler the parent installed
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        position, job = message
        try:
            reply = (position, True, fn(job))
        except BaseException as err:  # noqa: BLE001 - sent to the parent, which raises it
            reply = (position, False, err)
        try:
            conn.send(reply)
        except Exception as err:  # noqa: BLE001 - a result or an exception that does not pickle
            conn.send((position, False, RuntimeError(
                f"the worker's reply could not be sent to the parent ({type(err).__name__}: {err}): "
                f"{reply[2]!r}"[:2000])))


class WorkerPool:
    """`num_workers` processes running `fn(job)` for a list of jobs, results in completion order.

    Use as a context manager; `imap_unordered(jobs)` yields `(position, fn(jobs[position]))`
    and raises `WorkerFailed` at the first worker that dies or raises (the remaining workers are
    stopped by the `with` block's exit, and jobs not yet handed out are never started).
    `fn` must be importable by name when the start method is not "fork".
    """

    def __init__(self, fn: Callable, num_workers: int, start_method: str | None = None):
        if start_method is None:
            start_method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        self.ctx = mp.get_context(start_method)
        self.fn, self.num_workers = fn, int(num_workers)
        self.procs: list = []
        self.conns: list = []

    def __enter__(self) -> WorkerPool:
        for _ in range(self.num_workers):
            parent_end, child_end = self.ctx.Pipe(duplex=True)
            proc = self.ctx.Process(target=_worker, args=(child_end, self.fn, os.getpid()),
                                    daemon=True, name="mfp-preprocess")
            proc.start()
            child_end.close()
            self.procs.append(proc)
            self.conns.append(parent_end)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            for conn in self.conns:
                try:
                    conn.send(None)
                except OSError:
                    pass
            for proc in self.procs:
                proc.join(timeout=10)
        for proc in self.procs:  # stopped early, or a worker that did not exit when asked
            if proc.is_alive():
                proc.kill()
        for proc in self.procs:
            proc.join(timeout=10)
        for conn in self.conns:
            conn.close()

    def imap_unordered(self, jobs: Sequence) -> Iterator[tuple[int, object]]:
        pending = deque(enumerate(jobs))
        busy: dict[int, int] = {}  # worker -> position of the job it holds

        def hand_out(w: int) -> None:
            position, job = pending.popleft()
            try:
                self.conns[w].send((position, job))
            except OSError:  # the worker died since its last reply
                self.procs[w].join(timeout=5)
                raise WorkerFailed(None, self.procs[w].exitcode) from None
            busy[w] = position

        for w in range(len(self.procs)):
            if pending:
                hand_out(w)
        while busy:
            # Every worker's sentinel is watched, not only the busy ones': a worker exits only
            # when told to (at the pool's exit), so any death here is a failure.
            ready = set(wait([self.conns[w] for w in busy] + [p.sentinel for p in self.procs]))
            for w, proc in enumerate(self.procs):
                if self.conns[w] in ready or (proc.sentinel in ready and self.conns[w].poll()):
                    try:
                        position, ok, value = self.conns[w].recv()
                    except (EOFError, OSError):  # died while replying: the job is lost
                        proc.join(timeout=5)
                        raise WorkerFailed(busy.get(w), proc.exitcode) from None
                    busy.pop(w, None)
                    if not ok:
                        raise WorkerFailed(position, None, value) from value
                    if pending:
                        hand_out(w)
                    yield position, value
                elif proc.sentinel in ready:
                    proc.join(timeout=5)
                    raise WorkerFailed(busy.get(w), proc.exitcode)
