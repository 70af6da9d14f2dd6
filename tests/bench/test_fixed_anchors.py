"""benchmarks/fixed_anchors.py: the scene-independent floor that a model ignoring its input sits at."""

import importlib.util
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "fixed_anchors.py"
spec = importlib.util.spec_from_file_location("fixed_anchors", SCRIPT)
fixed_anchors = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fixed_anchors)


def test_kmeans_finds_well_separated_centres_and_beats_any_single_start():
    g = torch.Generator().manual_seed(0)
    true = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = torch.cat([c + 0.1 * torch.randn(50, 2, generator=g) for c in true])
    centres = fixed_anchors.kmeans(x, 3, restarts=5)
    err = torch.cdist(true, centres).min(1).values
    assert bool((err < 0.1).all())
    # the restarts keep the lowest cost: never worse than one start
    one = fixed_anchors.kmeans(x, 3, restarts=1)

    def cost(c):
        return float(torch.cdist(x, c).min(1).values.mean())

    assert cost(centres) <= cost(one) + 1e-6


def test_offsets_are_the_future_minus_the_constant_velocity_extrapolation():
    class Batch:  # the SceneBatch fields cv_offsets reads: one target at 2 m/s along x
        hist = torch.zeros(1, 1, 20, 4)
        hist[..., 2] = 2.0
        hist_mask = torch.ones(1, 1, 20, dtype=torch.bool)
        fut = torch.zeros(1, 1, 30, 2)
        fut[..., 0] = 0.2 * torch.arange(1, 31) + 1.0  # CV plus a constant 1 m lead
        fut_mask = torch.ones(1, 1, 30, dtype=torch.bool)

    offsets, mask = fixed_anchors.cv_offsets([Batch()], window=5, dt=0.1)
    assert offsets.shape == (1, 30, 2) and bool(mask.all())
    assert torch.allclose(offsets[0, :, 0], torch.ones(30), atol=1e-5)
    assert torch.allclose(offsets[0, :, 1], torch.zeros(30))
