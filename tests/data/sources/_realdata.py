"""Shared helpers for the real-data source tests: the shared data folder and config loading."""

from pathlib import Path

import hydra
import pytest
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[3]
SHARED = REPO.parent / "shared" / "data"
FIXTURES = REPO / "tests" / "fixtures"
CONF = REPO / "conf" / "data"


def shared(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test saying what is missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent: these tests read the real data in ../shared/data beside the "
                    "clone (CI lays it there)")
    return path


def datamodule_from_config(name: str, cache_dir: Path, **data_overrides):
    """Instantiate conf/data/<name>.yaml as run.py does, with a temporary cache directory."""
    cfg = OmegaConf.merge({"paths": {"cache_dir": str(cache_dir)}, "seed": 0},
                          {"data": OmegaConf.load(CONF / f"{name}.yaml")},
                          {"data": data_overrides})
    return hydra.utils.instantiate(cfg.data, progress=False, _recursive_=True)
