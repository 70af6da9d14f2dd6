import math
import multiprocessing as mp
from pathlib import Path

import numpy as np
import pytest
import torch

from mfp.data.augment import rotate_batch
from mfp.data.batch import Scene, SceneBatch
from mfp.data.datamodule import TrajectoryDataModule
from mfp.data.frames import to_global_frame_batch
from mfp.data.sources.base import SceneSource, Timing
from mfp.data.sources.synthetic import SyntheticSource


class ListSource(SceneSource):
    """Scenes with given agent counts, one work unit per scene."""

    name = "list"
    timing = Timing(0.1, 20, 30)

    def __init__(self, counts):
        self.counts = list(counts)

    def work_units(self, split):
        return list(range(len(self.counts)))

    def load_unit(self, split, unit):
        a = self.counts[unit]
        rng = np.random.default_rng(unit)
        return [Scene(hist=rng.normal(size=(a, 20, 4)).astype(np.float32),
                      hist_mask=np.ones((a, 20), bool), agent_type=np.ones(a, np.int8),
                      origin=np.zeros(2), heading=0.0, scene_id=f"{split}-{unit}",
                      fut=rng.normal(size=(a, 30, 2)).astype(np.float32),
                      fut_mask=np.ones((a, 30), bool))]

    def fingerprint(self, split):
        return {"counts": self.counts, "split": split}


def test_batches_match_the_contract(tmp_path, small_source):
    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=32, progress=False)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, SceneBatch)
    b, a = batch.agent_mask.shape
    assert b <= 32 and batch.hist.shape == (b, a, 20, 4) and batch.fut.shape == (b, a, 30, 2)
    assert sum(len(x) for x in dm.train_dataloader()) == 300
    assert batch.hist.dtype == torch.float32 and batch.hist_mask.dtype == torch.bool
    assert batch.agent_type.dtype == torch.long and batch.origin.dtype == torch.float64
    assert batch.agent_mask[:, 0].all() and batch.hist_mask[:, 0, -1].all()
    batch.validate()
    val = list(dm.val_dataloader())
    assert sum(len(v) for v in val) == 64
    dm.setup("test")
    assert sum(len(v) for v in dm.test_dataloader()) == 64


def test_padding_masks_for_one_and_sixty_agents(tmp_path):
    dm = TrajectoryDataModule(ListSource([1, 61, 7]), cache_dir=tmp_path, batch_size=3,
                              splits={"train": "train", "val": None, "test": None, "predict": None},
                              progress=False)
    dm.prepare_data()
    dm.setup("fit")
    dl = torch.utils.data.DataLoader(dm.datasets["train"], batch_size=3, collate_fn=lambda x: x)
    batch = next(iter(dl))
    assert batch.agent_mask.sum(1).tolist() == [1, 61, 7]
    assert batch.hist.shape[1] == 61
    assert not batch.hist_mask[0, 1:].any() and (batch.hist[0, 1:] == 0).all()
    assert not batch.fut_mask[2, 7:].any() and (batch.fut[2, 7:] == 0).all()
    assert batch.hist_mask[1].all()


class CountingSource(SyntheticSource):
    """Appends a line to a file for every work unit it generates."""

    def __init__(self, counter, **kw):
        super().__init__(**kw)
        self.counter = counter

    def load_unit(self, split, unit):
        with open(self.counter, "a") as f:
            f.write(f"{split} {unit}\n")
        return super().load_unit(split, unit)


def _rank(rank, root, counter, queue):
    src = CountingSource(counter, num_scenes={"train": 256, "val": 64, "test": 64}, seed=1,
                         chunk_size=64)
    dm = TrajectoryDataModule(src, cache_dir=root, batch_size=16, progress=False)
    if rank == 0:
        dm.prepare_data()  # Lightning calls this on local rank 0 only
    dm.setup("fit")  # every rank
    queue.put((rank, len(dm.datasets["train"]), len(dm.datasets["val"])))


def test_two_ranks_build_each_cache_once(tmp_path):
    counter = tmp_path / "units.txt"
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_rank, args=(r, tmp_path / "cache", counter, q)) for r in (0, 1)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    results = sorted(q.get(timeout=5) for _ in procs)
    assert results == [(0, 256, 64), (1, 256, 64)]
    lines = Path(counter).read_text().split()
    # every unit generated exactly once across both processes: 4 train, 1 val, 1 test
    units = list(zip(lines[::2], lines[1::2]))
    assert len(units) == len(set(units)) == 6


def test_rotation_augmentation_keeps_the_global_scene(tmp_path, small_source):
    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=8, augment_rotation=True,
                              progress=False)
    dm.prepare_data()
    dm.setup("fit")
    batch = dm.datasets["train"].__getitems__(list(range(8)))
    angle = torch.linspace(-math.pi, math.pi, 8, dtype=torch.float64)
    rot = rotate_batch(batch, angle)
    # distances between agents are unchanged; speeds too
    d0 = torch.cdist(batch.hist[:, :, -1, :2], batch.hist[:, :, -1, :2])
    d1 = torch.cdist(rot.hist[:, :, -1, :2], rot.hist[:, :, -1, :2])
    assert torch.allclose(d0, d1, atol=1e-3)
    assert torch.allclose(batch.hist[..., 2:].norm(dim=-1), rot.hist[..., 2:].norm(dim=-1), atol=1e-4)
    # mapping back with the updated frame gives the same global future
    g0 = to_global_frame_batch(batch.fut[:, 0], batch.origin, batch.heading)
    g1 = to_global_frame_batch(rot.fut[:, 0], rot.origin, rot.heading)
    assert (g0 - g1).abs().max() < 1e-3
    # the training loader really augments, evaluation loaders never do
    train = next(iter(dm.train_dataloader()))
    assert not torch.allclose(train.hist[:, 0, 0, 1], torch.zeros(train.batch_size), atol=0.5)
    loader = dm.val_dataloader()
    idx = next(iter(loader.batch_sampler))
    ref = dm.datasets["val"].__getitems__(idx)
    assert torch.equal(next(iter(loader)).hist, ref.hist)


def test_setup_without_prepare_builds_on_demand_single_process(tmp_path, small_source):
    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=16, progress=False)
    dm.setup("test")
    assert len(dm.datasets["test"]) == 64


@pytest.mark.parametrize("workers", [2])
def test_dataloader_workers_yield_the_same_batches(tmp_path, small_source, workers):
    dm0 = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=16, progress=False)
    dmw = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=16, num_workers=workers,
                               progress=False, persistent_workers=False)
    a = [b.hist for b in dm0.val_dataloader()]
    b = [b.hist for b in dmw.val_dataloader()]
    assert all(torch.equal(x, y) for x, y in zip(a, b)) and len(a) == len(b)


def test_size_buckets_cover_every_scene_once_with_less_padding(tmp_path, small_source):
    from mfp.data.sampler import SizeBucketBatchSampler

    dm = TrajectoryDataModule(small_source, cache_dir=tmp_path, batch_size=16, progress=False)
    dm.setup("fit")
    counts = torch.as_tensor(dm.datasets["train"].counts)
    sampler = SizeBucketBatchSampler(counts, 16, shuffle=True, seed=3)
    epoch1, epoch2 = list(sampler), list(sampler)
    for batches in (epoch1, epoch2):
        flat = sorted(i for b in batches for i in b)
        assert flat == list(range(len(counts)))
    assert epoch1 != epoch2  # reshuffled every epoch
    padded = sum(len(b) * int(counts[b].max()) for b in epoch1)
    g = torch.Generator().manual_seed(0)
    random_batches = torch.randperm(len(counts), generator=g).split(16)
    padded_random = sum(len(b) * int(counts[b].max()) for b in random_batches)
    assert padded < 0.75 * padded_random


def _ranks(counts, batch_size, world, **kw):
    from mfp.data.sampler import SizeBucketBatchSampler

    samplers = [SizeBucketBatchSampler(counts, batch_size, rank=r, world_size=world, **kw)
                for r in range(world)]
    return samplers, [list(s) for s in samplers]


@pytest.mark.parametrize(("n", "world"), [(2600, 4), (300, 2), (45, 2), (17, 3), (5, 4)])
def test_every_rank_trains_on_as_many_batches_padded_by_repeats(n, world):
    # 2,600 scenes / 64 on 4 ranks: 41 batches, which gave rank 0 an 11th step that waited forever
    counts = torch.randint(1, 60, (n,), generator=torch.Generator().manual_seed(n))
    batch_size = 64 if n > 1000 else 4
    samplers, epochs = _ranks(counts, batch_size, world, shuffle=True, seed=1)
    assert len({len(e) for e in epochs}) == 1
    assert all(len(s) == len(epochs[0]) for s in samplers)
    # the epoch's whole permutation, then as few of its first batches again as evens it out
    single = _ranks(counts, batch_size, 1, shuffle=True, seed=1)[1][0]
    repeats = len(epochs[0]) * world - len(single)
    assert 0 <= repeats < world or len(single) < world
    served = sorted(i for e in epochs for b in e for i in b)
    padded = single + (single * world)[:repeats]
    assert served == sorted(i for b in padded for i in b)
    assert set(served) == set(range(n))


@pytest.mark.parametrize(("n", "world"), [(2600, 4), (300, 2), (45, 2), (17, 3)])
def test_drop_last_trains_on_as_many_full_batches_without_repeats(n, world):
    counts = torch.randint(1, 60, (n,), generator=torch.Generator().manual_seed(n))
    samplers, epochs = _ranks(counts, 4, world, shuffle=True, seed=1, drop_last=True)
    assert len({len(e) for e in epochs}) == 1 and len(samplers[0]) == len(epochs[0])
    served = [i for e in epochs for b in e for i in b]
    assert len(served) == len(set(served)) and all(len(b) == 4 for e in epochs for b in e)
    assert len(served) > n - 4 * world - 4


@pytest.mark.parametrize(("n", "world"), [(201, 2), (45, 2), (48, 2), (7, 3), (400, 4), (3, 3)])
def test_evaluation_ranks_see_each_scene_once_in_as_many_batches(n, world):
    counts = torch.randint(1, 60, (n,), generator=torch.Generator().manual_seed(n))
    samplers, epochs = _ranks(counts, 16, world, shuffle=False)
    assert len({len(e) for e in epochs}) == 1 and len(samplers[0]) == len(epochs[0])
    served = sorted(i for e in epochs for b in e for i in b)
    assert served == list(range(n))
    assert all(1 <= len(b) <= 16 for e in epochs for b in e)


def test_evaluation_on_more_ranks_than_scenes_is_refused():
    from mfp.data.sampler import SizeBucketBatchSampler

    with pytest.raises(ValueError, match="trainer.devices"):
        list(SizeBucketBatchSampler(torch.ones(2), 16, shuffle=False, rank=0, world_size=3))


def test_rank_order_is_deterministic_and_resumes_mid_epoch():
    counts = torch.randint(1, 60, (300,), generator=torch.Generator().manual_seed(0))
    _, first = _ranks(counts, 16, 2, shuffle=True, seed=5)
    samplers, again = _ranks(counts, 16, 2, shuffle=True, seed=5)
    assert first == again
    second = [list(s) for s in samplers]  # epoch 1: another order, still even
    assert second != first and len(second[0]) == len(second[1])
    for rank, s in enumerate(samplers):
        s.start_at(1, 3)
        assert list(s) == second[rank][3:]
