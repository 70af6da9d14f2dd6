"""Fixtures of the experiments/ tests: the paper's numbers and a tree of fake run directories."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # `experiments.results` lives at the repository root
    sys.path.insert(0, str(ROOT))

from fake_runs import make_logs  # noqa: E402

from experiments.results.paper_tables import PAPER_RESULTS, load_paper  # noqa: E402


@pytest.fixture(scope="session")
def paper() -> dict:
    return load_paper(PAPER_RESULTS)


@pytest.fixture
def logs(tmp_path) -> Path:
    """See fake_runs.make_logs: 17 job directories, 4 failed."""
    return make_logs(tmp_path)
