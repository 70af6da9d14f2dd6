"""Mirror augmentation: an involution that keeps masks, frames and every distance, and training
collate order."""

import pytest
import torch

from mfp.data.augment import RandomMirror, TrainingCollate, mirror_batch
from mfp.data.datamodule import TrajectoryDataModule


@pytest.fixture
def batch(small_source, tmp_path):
    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=8, progress=False)
    dm.prepare_data()
    dm.setup("fit")
    return dm.datasets["train"].__getitems__(list(range(8)))


def test_mirroring_twice_is_the_identity(batch):
    flip = torch.tensor([True, False] * 4)
    twice = mirror_batch(mirror_batch(batch, flip), flip)
    assert torch.equal(twice.hist, batch.hist) and torch.equal(twice.fut, batch.fut)


def test_mirror_negates_y_of_every_agent_and_keeps_the_rest(batch):
    flip = torch.tensor([True, False] * 4)
    out = mirror_batch(batch, flip)
    for name in ("hist_mask", "fut_mask", "agent_mask", "agent_type", "origin", "heading", "maneuver"):
        assert torch.equal(getattr(out, name), getattr(batch, name)), name
    assert torch.equal(out.hist[flip][..., [1, 3]], -batch.hist[flip][..., [1, 3]])
    assert torch.equal(out.hist[flip][..., [0, 2]], batch.hist[flip][..., [0, 2]])
    assert torch.equal(out.fut[flip][..., 1], -batch.fut[flip][..., 1])
    assert torch.equal(out.hist[~flip], batch.hist[~flip]) and torch.equal(out.fut[~flip], batch.fut[~flip])
    # the target stays at the origin and the scene's geometry (distances, speeds) is unchanged
    assert out.hist[:, 0, -1, :2].abs().max() < 1e-5
    d0 = torch.cdist(batch.hist[:, :, -1, :2], batch.hist[:, :, -1, :2])
    d1 = torch.cdist(out.hist[:, :, -1, :2], out.hist[:, :, -1, :2])
    assert torch.allclose(d0, d1)
    # padding stays zero
    assert not out.hist[~batch.agent_mask].any()


def test_random_mirror_probability_bounds(batch):
    assert torch.equal(RandomMirror(0.0)(batch).hist, batch.hist)
    assert torch.equal(RandomMirror(1.0)(batch).hist[..., 1], -batch.hist[..., 1])
    with pytest.raises(ValueError, match="augment_mirror"):
        RandomMirror(1.5)


def test_training_collate_applies_the_transforms_in_order(batch):
    calls = []

    def step(name):
        def transform(b):
            calls.append(name)
            return b
        return transform

    out = TrainingCollate([step("a"), step("b")])(batch)
    assert calls == ["a", "b"] and out is batch


def test_training_loader_mirrors_and_evaluation_does_not(small_source, tmp_path):
    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=8, progress=False,
                              augment_mirror=1.0)
    dm.prepare_data()
    dm.setup("fit")
    idx = next(iter(dm.train_dataloader().batch_sampler))  # a fresh loader serves epoch 0 again
    got = next(iter(dm.train_dataloader()))
    ref = dm.datasets["train"].__getitems__(idx)
    assert torch.equal(got.hist[..., 1], -ref.hist[..., 1])
    val = dm.val_dataloader()
    vidx = next(iter(val.batch_sampler))
    assert torch.equal(next(iter(val)).hist, dm.datasets["val"].__getitems__(vidx).hist)
