"""Helpers of the reliability tests: runs in a subprocess that the test kills, random kill points.

The kill delays are random on purpose (a fault can strike anywhere); each test names the seed
it drew them from (`MFP_FAULT_SEED=<seed>` replays a failure).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tasks.conftest import cache_dir, compose_cfg, run_cli, tiny  # noqa: F401 - shared fixtures

REPO = Path(__file__).resolve().parents[2]


def pytest_configure(config):
    """Hypothesis example counts: modest in the default run, ten times more in `make test-full`
    (which selects `-m "slow or not slow"`), or whatever HYPOTHESIS_PROFILE names."""
    from hypothesis import HealthCheck, settings

    quiet = [HealthCheck.too_slow]
    settings.register_profile("default", max_examples=30, deadline=None, suppress_health_check=quiet)
    settings.register_profile("full", max_examples=300, deadline=None, suppress_health_check=quiet)
    full = (config.getoption("markexpr", "") or "").replace(" ", "") != "notslow"
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("full" if full else "default"))


@pytest.fixture
def fault_rng(request) -> random.Random:
    seed = int(os.environ.get("MFP_FAULT_SEED") or random.SystemRandom().randrange(2**31))
    print(f"fault seed: MFP_FAULT_SEED={seed}")
    request.node.user_properties.append(("fault_seed", seed))
    return random.Random(seed)


def spawn(argv: list[str], cwd: Path) -> subprocess.Popen:
    """Start `python ARGV` with the repository importable; output goes to files in cwd."""
    env = dict(os.environ, WANDB_MODE="offline", PYTHONPATH=str(REPO))
    out = open(cwd / f"proc-{time.monotonic_ns()}.log", "wb")  # noqa: SIM115 - closed by the OS
    return subprocess.Popen([sys.executable, *argv], cwd=cwd, env=env, stdout=out,
                            stderr=subprocess.STDOUT)


def kill_when(proc: subprocess.Popen, ready, delay: float, timeout: float = 240) -> bool:
    """SIGKILL `proc` `delay` seconds after `ready()` first holds. False if it ended before."""
    deadline = time.monotonic() + timeout
    while not ready():
        if proc.poll() is not None:
            return False
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("the process never reached the point to kill it at")
        time.sleep(0.01)
    end = time.monotonic() + delay
    while time.monotonic() < end:
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return proc.returncode == -signal.SIGKILL
