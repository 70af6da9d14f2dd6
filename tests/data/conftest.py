"""Helpers of the data tests: a hard time limit for tests that run worker processes (so a hang
fails), and a folder of real Argoverse 1 CSVs."""

from __future__ import annotations

import contextlib
import shutil
import signal
from pathlib import Path

import pytest


@contextlib.contextmanager
def _deadline(seconds: float):
    def expire(signum, frame):
        raise TimeoutError(f"still running after {seconds} s: a hang")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@pytest.fixture
def deadline():
    """`with deadline(30): ...` raises TimeoutError in the block after 30 s (main thread only)."""
    return _deadline


SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def shared_data(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test saying what is missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent: these tests read the real data in ../shared/data")
    return path


def av1_csv_folder(root: Path) -> Path:
    """root/train/data/ with six real Argoverse 1 CSVs in the official layout: the five files of
    the official forecasting sample and the first of them once more as 9999.csv. Returns root."""
    source = shared_data("argoverse1_forecasting_sample", "forecasting_sample", "data")
    data = root / "train" / "data"
    data.mkdir(parents=True)
    for f in sorted(source.glob("*.csv")):
        shutil.copy2(f, data / f.name)
    shutil.copy2(source / "2645.csv", data / "9999.csv")
    return root


@pytest.fixture
def av1_root(tmp_path) -> Path:
    return av1_csv_folder(tmp_path / "av1")


@pytest.fixture
def shared():
    """`shared("eth_ucy_sgan_splits")`: a folder of ../shared/data (skips where it is absent)."""
    return shared_data
