"""Shared fixtures: small synthetic sources and temporary cache roots."""

import os

import pytest

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def small_source():
    from mfp.data.sources.synthetic import SyntheticSource

    return SyntheticSource(num_scenes={"train": 300, "val": 64, "test": 64}, seed=7, chunk_size=128)
