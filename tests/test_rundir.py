"""mfp.rundir: one live run per run directory, sequential reuse (resume) allowed."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sample_run import mfp_run

from mfp.rundir import LOCK_NAME, RunDirectoryInUse, claim, release


@pytest.fixture
def live_pid():
    """The pid of a process that stays alive for the test."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    yield proc.pid
    proc.kill()
    proc.wait()


def _hold(directory, pid: int, host: str | None = None) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": host or socket.gethostname()}))


def test_claim_then_release_leaves_the_directory_free_for_a_resume(tmp_path):
    lock = claim(tmp_path)
    assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert claim(tmp_path) == lock  # the holder itself may claim again
    release(lock)
    assert not lock.exists()
    release(claim(tmp_path))  # and the next run of the directory takes it afresh


def test_a_live_holder_refuses_a_second_run(tmp_path, live_pid):
    _hold(tmp_path, live_pid)
    with pytest.raises(RunDirectoryInUse, match=rf"in use by another run \(process {live_pid}"):
        claim(tmp_path)
    with pytest.raises(RunDirectoryInUse, match="other-host"):
        _hold(tmp_path, os.getpid(), host="other-host")  # another host: its pid is not checkable
        claim(tmp_path)


def test_a_dead_holders_lock_is_taken_over(tmp_path, live_pid):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _hold(tmp_path, dead.pid)
    lock = claim(tmp_path)
    assert json.loads(lock.read_text())["pid"] == os.getpid()
    release(lock)
    _hold(tmp_path, live_pid)
    release(tmp_path / LOCK_NAME)  # not ours: left alone
    assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == live_pid


def test_a_reused_pid_or_a_zombie_does_not_hold_the_lock(tmp_path, live_pid):
    (tmp_path / LOCK_NAME).write_text(json.dumps(
        {"pid": live_pid, "host": socket.gethostname(), "started": 1}))  # not that process's start
    release(claim(tmp_path))
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 30
    while Path(f"/proc/{zombie.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
        assert time.monotonic() < deadline
        time.sleep(0.05)  # exited, not yet reaped
    _hold(tmp_path, zombie.pid)
    release(claim(tmp_path))
    zombie.wait()


def test_mfp_run_into_a_directory_a_live_run_holds_stops_before_writing(tmp_path, live_pid):
    run_dir = tmp_path / "run"
    _hold(run_dir, live_pid)
    proc = mfp_run(["task=eval", "+experiment=baseline_cv", f"hydra.run.dir={run_dir}",
                    f"paths.cache_dir={tmp_path / 'cache'}", "logger=csv"], cwd=tmp_path, ok=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert f"run directory {run_dir} is in use by another run" in proc.stderr
    assert not (run_dir / "metrics.json").exists()  # the holder's results are not touched
    assert json.loads((run_dir / LOCK_NAME).read_text())["pid"] == live_pid
