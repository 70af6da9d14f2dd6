"""The data module under load. Many epochs over one cache with several worker processes:
memory stays flat and every scene is served exactly once per epoch (also when an epoch is
resumed in the middle)."""

from __future__ import annotations

import collections
import gc

import pytest

from mfp.data.datamodule import TrajectoryDataModule
from mfp.data.sources.synthetic import SyntheticSource


class FakeTrainer:
    """What the data module reads from a Lightning trainer."""

    global_rank, world_size, current_epoch = 0, 1, 0


def datamodule(tmp_path, scenes: int, workers: int) -> TrajectoryDataModule:
    dm = TrajectoryDataModule(SyntheticSource(num_scenes={"train": scenes, "val": 32}, seed=2),
                              cache_dir=tmp_path, batch_size=32, num_workers=workers,
                              preprocess_workers=0, progress=False, seed=4)
    dm.prepare_data()
    dm.setup("fit")
    return dm


def served_ids(loader) -> list[str]:
    return [sid for batch in loader for sid in batch.scene_id]


def rss_mb() -> float:
    import psutil

    me = psutil.Process()
    return sum(p.memory_info().rss for p in [me, *me.children(recursive=True)]) / 2**20


def test_every_scene_once_per_epoch_with_workers(tmp_path):
    dm = datamodule(tmp_path, 600, workers=2)
    loader = dm.train_dataloader()
    every = set(dm.datasets["train"].arrays["scene_id"].astype(str).tolist())
    orders = []
    for epoch in range(3):
        loader.batch_sampler.set_epoch(epoch)
        batches = [batch.scene_id for batch in loader]
        ids = [sid for b in batches for sid in b]
        assert collections.Counter(ids) == collections.Counter(every), f"epoch {epoch}"
        orders.append(batches)
    assert orders[0] != orders[1]  # reshuffled per epoch
    # a resumed epoch serves exactly the batches the interrupted one had not served yet
    dm.load_state_dict({"epoch": 1, "batches": 7, "batches_per_epoch": len(loader.batch_sampler),
                        "seed": dm.seed})
    dm.trainer = FakeTrainer()
    rest = served_ids(dm.train_dataloader())
    assert rest == [sid for b in orders[1][7:] for sid in b]


@pytest.mark.slow
def test_soak_many_epochs_with_worker_processes(tmp_path):
    dm = datamodule(tmp_path, 4000, workers=3)
    loader = dm.train_dataloader()
    every = collections.Counter(dm.datasets["train"].arrays["scene_id"].astype(str).tolist())
    memory = []
    for epoch in range(40):
        loader.batch_sampler.set_epoch(epoch)
        assert collections.Counter(served_ids(loader)) == every, f"epoch {epoch}"
        gc.collect()
        memory.append(rss_mb())
    warm = max(memory[2:5])  # after the workers and the page cache have settled
    assert max(memory[5:]) < warm + 40, f"memory grew: {memory}"
