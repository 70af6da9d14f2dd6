"""Scene builders shared by the model tests (real `Scene` / `collate_scenes`, no mocks)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mfp.data.batch import Scene


def count_saved(fn) -> int:
    """Elements autograd keeps for the backward pass of `fn()` (a forward with grad enabled)."""
    total = 0

    def pack(t):
        nonlocal total
        total += t.numel()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return total


def make_scene(
    num_agents: int,
    t_h: int,
    t_f: int,
    seed: int = 0,
    missing: int = 2,
    scene_id: str = "scene",
) -> Scene:
    """Agents on noisy constant-velocity tracks; neighbours miss their first `missing` steps."""
    rng = np.random.default_rng(seed)
    start = rng.normal(scale=10.0, size=(num_agents, 1, 2))
    vel = rng.normal(scale=3.0, size=(num_agents, 1, 2))
    steps = np.arange(-t_h + 1, t_f + 1)[None, :, None] * 0.1
    xy = start + vel * steps + rng.normal(scale=0.05, size=(num_agents, t_h + t_f, 2))
    xy -= xy[:1, t_h - 1 : t_h]  # target-centric: target at the origin at t = 0
    hist = np.concatenate([xy[:, :t_h], np.broadcast_to(vel, (num_agents, t_h, 2))], -1)
    hist_mask = np.ones((num_agents, t_h), bool)
    hist_mask[1:, : min(missing, t_h - 1)] = False
    return Scene(
        hist=hist.astype(np.float32),
        hist_mask=hist_mask,
        agent_type=rng.integers(0, 5, size=num_agents),
        origin=np.zeros(2),
        heading=0.0,
        scene_id=scene_id,
        fut=xy[:, t_h:].astype(np.float32),
        fut_mask=np.ones((num_agents, t_f), bool),
    ).validate()


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture
def scene():
    """The `make_scene` builder, as a fixture so tests need not import conftest."""
    return make_scene


@pytest.fixture
def saved_for_backward():
    """`count_saved(fn)`: elements autograd keeps for the backward pass of `fn()`."""
    return count_saved
