"""TrajectoryDataModule: caches built in `prepare_data`, memory-mapped splits, batched loading.

`prepare_data` runs once per node (Lightning calls it on local rank 0 only) and builds every
configured split's cache under a file lock, so DDP ranks never race and a second process that
arrives while a build runs waits for it and then reuses it. `setup` only opens caches.

Batches are assembled by `CachedScenes.__getitems__` (one vectorised gather per field per batch),
so the collate step is a pass-through. Optional augmentation rotates whole training scenes by a
random angle about the target (positions, velocities and futures together); evaluation splits
are never augmented.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader

from mfp.data.batch import SceneBatch, collate_scenes
from mfp.data.cache import CachedScenes, build_cache, cache_dir, check_cache
from mfp.data.sources.base import SceneSource

log = logging.getLogger(__name__)

STAGE_SPLITS = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("predict",)}


def rotate_batch(batch: SceneBatch, angle: torch.Tensor) -> SceneBatch:
    """Rotate every scene i of the batch by angle[i] about the frame origin.

    Rotates x, y and vx, vy of `hist` and the future positions; masks stay as they are.
    The frame (origin/heading) is updated so predictions still map back to the global frame.
    """
    c, s = torch.cos(angle).to(batch.hist.dtype), torch.sin(angle).to(batch.hist.dtype)

    def rot(xy: torch.Tensor) -> torch.Tensor:
        shape = (-1,) + (1,) * (xy.dim() - 2)
        cc, ss = c.view(shape), s.view(shape)
        return torch.stack([cc * xy[..., 0] - ss * xy[..., 1], ss * xy[..., 0] + cc * xy[..., 1]], -1)

    hist = batch.hist.clone()
    hist[..., 0:2] = rot(batch.hist[..., 0:2])
    if hist.shape[-1] >= 4:
        hist[..., 2:4] = rot(batch.hist[..., 2:4])
    fut = None if batch.fut is None else rot(batch.fut)
    # a point q in the new frame is R(angle) p: global = R(heading) p + o = R(heading - angle) q + o
    return batch.replace(hist=hist, fut=fut, heading=batch.heading - angle.to(torch.float64))


class RandomRotation:
    """Collate wrapper that rotates each training scene by a uniform random angle."""

    def __init__(self, max_angle: float = math.pi):
        self.max_angle = float(max_angle)

    def __call__(self, items) -> SceneBatch:
        batch = collate_scenes(items)
        angle = (torch.rand(batch.batch_size, dtype=torch.float64) * 2 - 1) * self.max_angle
        return rotate_batch(batch, angle)


class TrajectoryDataModule(L.LightningDataModule):
    """Serves train/val/test/predict splits of one `SceneSource` from its caches.

    Args:
        source: the data source (instantiated by Hydra from `conf/data/*.yaml`).
        cache_dir: root directory of the caches.
        batch_size: scenes per batch per device.
        eval_batch_size: batch size for val/test/predict (defaults to batch_size).
        num_workers: DataLoader worker processes; also used for preprocessing.
        preprocess_workers: processes for building caches (defaults to num_workers).
        augment_rotation: rotate training scenes by a random angle (off by default).
        splits: split name per stage role, e.g. {"train": "train", "val": "val", "test": "test",
            "predict": "test"} to predict on the test split.
        pin_memory: pin batches (useful with a GPU).
        verify: cache verification on prepare ("full" checksum or "size").
    """

    def __init__(self, source: SceneSource, cache_dir: str | os.PathLike = "data/cache",
                 batch_size: int = 64, eval_batch_size: int | None = None, num_workers: int = 0,
                 preprocess_workers: int | None = None, augment_rotation: bool = False,
                 splits: dict | None = None, pin_memory: bool = False, verify: str = "full",
                 persistent_workers: bool = True, progress: bool = True):
        super().__init__()
        self.source = source
        self.cache_root = Path(cache_dir)
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.preprocess_workers = int(num_workers if preprocess_workers is None else preprocess_workers)
        self.augment_rotation = bool(augment_rotation)
        self.splits = {"train": "train", "val": "val", "test": "test", "predict": "test"}
        self.splits.update(dict(splits or {}))
        self.pin_memory = bool(pin_memory)
        self.verify = verify
        self.persistent_workers = bool(persistent_workers)
        self.progress = bool(progress)
        self.datasets: dict[str, CachedScenes] = {}

    @property
    def timing(self):
        return self.source.timing

    def _configured(self) -> list[str]:
        """Distinct source splits that this data module serves and the source defines."""
        available = getattr(self.source, "configs", None)
        names = []
        for split in self.splits.values():
            if split is None or split in names:
                continue
            if available is not None and split not in available:
                continue
            names.append(split)
        return names

    def prepare_data(self) -> None:
        for split in self._configured():
            build_cache(self.source, split, self.cache_root, num_workers=self.preprocess_workers,
                        progress=self.progress, verify=self.verify)

    def setup(self, stage: str | None = None) -> None:
        roles = ("train", "val", "test", "predict") if stage is None else STAGE_SPLITS[stage]
        for role in roles:
            split = self.splits.get(role)
            if split is None or role in self.datasets:
                continue
            path, key = cache_dir(self.cache_root, self.source, split)
            problem = check_cache(path, key, verify="size")
            if problem is not None:
                if self.trainer is not None and self.trainer.world_size > 1:
                    raise RuntimeError(f"cache for split {split!r} missing at {path} ({problem}); "
                                       "prepare_data should have built it on rank 0")
                # outside a distributed run, build on demand (also under the lock)
                build_cache(self.source, split, self.cache_root, num_workers=self.preprocess_workers,
                            progress=self.progress, verify=self.verify)
            self.datasets[role] = CachedScenes(path)

    def _loader(self, role: str, shuffle: bool) -> DataLoader:
        if role not in self.datasets:
            self.setup(None if role == "train" else {"val": "validate"}.get(role, role))
        train = role == "train"
        collate = RandomRotation() if (train and self.augment_rotation) else collate_scenes
        return DataLoader(
            self.datasets[role],
            batch_size=self.batch_size if train else self.eval_batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            collate_fn=collate,
            pin_memory=self.pin_memory,
            drop_last=False,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("predict", shuffle=False)

    def transfer_batch_to_device(self, batch, device, dataloader_idx: int):
        if isinstance(batch, SceneBatch):
            return batch.to(device, non_blocking=self.pin_memory)
        return super().transfer_batch_to_device(batch, device, dataloader_idx)
