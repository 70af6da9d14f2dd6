"""Fixtures of the bench tests: real synthetic scenes, tiny networks, and the `bench` config
group as Hydra composes it (run_bench has no defaults of its own)."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from mfp.build import compose_config
from mfp.data.sources.synthetic import SyntheticSource
from mfp.model import MFPNet

SMALL = dict(hidden=16, heads=2, gate_hidden=8, ffn_mult=2, dropout=0.0)
# iterations, batch sizes and agents small enough for seconds on 2 cores
TINY = ["bench.warmup=1", "bench.iters=3", "bench.batch_sizes=[1,4]", "bench.agents=5",
        "bench.threads=1"]


@pytest.fixture(scope="session")
def scenes():
    """48 validation scenes of the embedded synthetic source (Argoverse timing)."""
    return SyntheticSource(num_scenes={"val": 48}).load_unit("val", 0)[:48]


@pytest.fixture
def small_net():
    """A freshly seeded tiny MFPNet; keyword arguments override its settings."""
    def make(**overrides) -> MFPNet:
        torch.manual_seed(0)
        return MFPNet(**{**SMALL, **overrides}).eval()
    return make


@pytest.fixture(scope="session")
def bench_cfg():
    """`bench_cfg(*overrides)`: the composed `bench` group with TINY and the overrides
    (`"iters=2"` means `bench.iters=2`), as the plain dict task=bench passes."""
    def compose(*overrides: str) -> dict:
        cfg = compose_config(TINY + [f"bench.{o}" for o in overrides])
        return OmegaConf.to_container(cfg.bench, resolve=True)
    return compose
