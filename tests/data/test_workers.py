"""The preprocessing worker pool: every job's result once, and a dead worker is an error naming
its job within seconds, never a hang (what `multiprocessing.Pool.imap_unordered` does)."""

from __future__ import annotations

import os
import signal
import time

import pytest

from mfp.data.workers import WorkerFailed, WorkerPool


def square(x):
    return x * x


def die_at_three(x):
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # what the OOM killer does
    time.sleep(0.05)
    return x


def exit_at_three(x):
    if x == 3:
        raise SystemExit(7)  # escapes `except Exception` in the job
    return x


def pid_of_worker(x):
    time.sleep(0.05)
    return os.getpid()


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_every_job_runs_once_and_results_name_their_job(start_method, deadline):
    with deadline(60), WorkerPool(square, 3, start_method) as pool:
        got = dict(pool.imap_unordered(list(range(20))))
    assert got == {i: i * i for i in range(20)}


def test_jobs_spread_over_the_workers_and_the_workers_end_with_the_pool(deadline):
    with deadline(30), WorkerPool(pid_of_worker, 2) as pool:
        pids = {pid for _, pid in pool.imap_unordered(list(range(12)))}
        procs = list(pool.procs)
    assert len(pids) == 2 and os.getpid() not in pids
    assert not any(p.is_alive() for p in procs)


def test_a_killed_worker_fails_fast_naming_its_job(deadline):
    started = time.monotonic()
    with deadline(30), pytest.raises(WorkerFailed, match="killed by SIGKILL") as err:
        with WorkerPool(die_at_three, 2) as pool:
            procs = list(pool.procs)
            for _ in pool.imap_unordered(list(range(40))):
                pass
    assert err.value.position == 3 and err.value.exitcode == -signal.SIGKILL
    assert time.monotonic() - started < 10
    assert not any(p.is_alive() for p in procs)  # the other worker was stopped too


def test_an_exception_escaping_the_job_names_the_job(deadline):
    with deadline(30), pytest.raises(WorkerFailed, match="raised SystemExit: 7") as err:
        with WorkerPool(exit_at_three, 2) as pool:
            list(pool.imap_unordered(list(range(8))))
    assert err.value.position == 3 and err.value.exitcode is None


def test_stopping_early_stops_the_workers(deadline):
    with deadline(30):
        with WorkerPool(pid_of_worker, 2) as pool:
            procs = list(pool.procs)
            for _ in pool.imap_unordered(list(range(100))):
                break
    assert not any(p.is_alive() for p in procs)
