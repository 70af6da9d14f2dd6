"""TrajectoryDataModule: caches built in `prepare_data`, memory-mapped splits, batched loading.

`prepare_data` runs once per node (Lightning calls it on local rank 0 only) and builds every
configured split's cache under a file lock, so DDP ranks never race and a second process that
arrives while a build runs waits for it and then reuses it. `setup` only opens caches.

Batches are assembled by `CachedScenes.__getitems__` (one vectorised gather per field per batch),
so the collate step is a pass-through. Optional augmentation rotates whole training scenes by a
random angle about the target (positions, velocities and futures together); evaluation splits
are never augmented.

Resuming: `state_dict` (saved by Lightning in every checkpoint) records the training order's
epoch and how many of its batches were trained on; after `load_state_dict` the next training
loader starts there, so a run killed mid-epoch and resumed trains on exactly the batches an
uninterrupted run would. Loaders draw from their own generator, never the global torch RNG, so
dropout's random stream does not depend on how often loaders were iterated. (With
`augment_rotation`, the one batch prefetched before the RNG state is restored gets another angle.)

Several processes (DDP): the loaders shard by the trainer's rank themselves (the trainer configs
set `use_distributed_sampler: false`), so that every rank runs the same number of batches per
epoch and validation/test count each scene once (`SizeBucketBatchSampler`); the predict split
is strided over the ranks and gathered back by `mfp.distributed.gather_predictions`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader

from mfp.data.augment import RandomMirror, RandomRotation, TrainingCollate
from mfp.data.batch import SceneBatch, collate_scenes
from mfp.data.cache import CachedScenes, build_cache, cache_dir, check_cache
from mfp.data.corruption import Corruption
from mfp.data.sampler import SizeBucketBatchSampler
from mfp.data.sources.base import SceneSource
from mfp.data.targets import TargetExpansion

log = logging.getLogger(__name__)

ROLES = ("train", "val", "test", "predict")
STAGE_SPLITS = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("predict",)}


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
        augment_mirror: probability of mirroring a training scene across the target's heading
            axis (`mfp.data.augment`; 0: off).
        extra_targets: every sufficiently observed neighbour of a training scene also as a
            target (`mfp.data.targets.TargetExpansion`; None: off). Never applied to val/test.
        splits: split name per stage role, e.g. {"train": "train", "val": "val", "test": "test",
            "predict": "test"} to predict on the test split.
        pin_memory: pin batches (useful with a GPU).
        verify: cache verification on prepare ("full" checksum or "size").
        convention: the data set's metric convention ("argoverse" or "nuscenes").
        ks: the K values metrics are reported for (e.g. [6], or [5, 10]).
        window_metrics: also report Social-GAN's per-window best-of-K beside the per-target one
            (ETH/UCY; `mfp.metrics.modules.WindowMinError`).
        num_modes: K the model predicts (at least max(ks)).
        main_metric: the metric checkpoints and sweeps select on, e.g. "val/minFDE_6".
        root: where a real data set lives on disk (`data.root=DIR`); the data configs hand it to
            their source as `${..root}`, the module only keeps it for logs.
        fold: the fold of a cross-validated data set (ETH/UCY's held-out scene, `data.fold=hotel`),
            handed to the source the same way.
        bucket_by_size: batch scenes of similar agent counts together (much less padding);
            off, the same sampler deals batches of random scenes.
        seed: seed of the training order.
        corruption: corrupts the histories of val/test/predict batches (`eval.corruption`);
            never applied to training batches.
        roles: the roles this module serves (train, val, test, predict; None: all four). A task
            passes the ones it uses, so only their splits are read and cached: predicting a
            test-only folder needs no train split, and evaluating builds no training cache.
    """

    def __init__(self, source: SceneSource, cache_dir: str | os.PathLike = "data/cache",
                 batch_size: int = 64, eval_batch_size: int | None = None, num_workers: int = 0,
                 preprocess_workers: int | None = None, augment_rotation: bool = False,
                 splits: dict | None = None, pin_memory: bool = False, verify: str = "full",
                 persistent_workers: bool = True, progress: bool = True,
                 convention: str = "argoverse", ks: tuple[int, ...] = (6,), num_modes: int | None = None,
                 main_metric: str | None = None, root: str | os.PathLike | None = None,
                 fold: str | None = None,
                 bucket_by_size: bool = True, seed: int = 0,
                 corruption: Corruption | None = None, roles: Sequence[str] | None = None,
                 augment_mirror: float = 0.0, extra_targets: TargetExpansion | None = None,
                 window_metrics: bool = False):
        super().__init__()
        self.augment_mirror = float(augment_mirror)
        self._mirror = RandomMirror(self.augment_mirror) if self.augment_mirror else None
        self.window_metrics = bool(window_metrics)
        self.extra_targets = None if extra_targets is None else extra_targets.follow(source)
        self.bucket_by_size = bool(bucket_by_size)
        self.seed = int(seed)
        self.root = None if root is None else str(root)
        self.fold = fold
        self.convention = str(convention)
        self.ks = [int(k) for k in ks]
        self.num_modes = int(num_modes if num_modes is not None else max(self.ks))
        if self.num_modes < max(self.ks):
            raise ValueError(f"num_modes={self.num_modes} is smaller than the largest reported K "
                             f"{max(self.ks)}; raise data.num_modes or lower data.ks")
        self.main_metric = main_metric or f"val/minFDE_{max(self.ks)}"
        self.source = source
        self.cache_root = Path(cache_dir)
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.preprocess_workers = int(num_workers if preprocess_workers is None else preprocess_workers)
        self.augment_rotation = bool(augment_rotation)
        self.splits = {"train": "train", "val": "val", "test": "test", "predict": "test"}
        self.splits.update(dict(splits or {}))
        if roles is not None:
            unknown = sorted(set(roles) - set(ROLES))
            if unknown:
                raise ValueError(f"roles {unknown} are not among {list(ROLES)}")
            self.splits = {r: s for r, s in self.splits.items() if r in roles}
        self.pin_memory = bool(pin_memory)
        self.verify = verify
        self.persistent_workers = bool(persistent_workers)
        self.progress = bool(progress)
        self.datasets: dict[str, CachedScenes] = {}
        self.train_sampler: SizeBucketBatchSampler | None = None
        self._resume: dict | None = None
        self.corruption = corruption if corruption is not None and corruption.active else None

    @property
    def timing(self):
        return self.source.timing

    def source_splits(self) -> list[str]:
        """Distinct source splits that this data module serves and the source defines."""
        available = self.source.splits()
        names = []
        for split in self.splits.values():
            if split is not None and split not in names and split in available:
                names.append(split)
        return names

    def input_spec(self) -> dict:
        """What shapes a network's input and output on this data: the source's spec
        (`SceneSource.input_spec`) and the number of modes predicted. Checkpoints record it;
        another data set with the same spec can be evaluated with them."""
        return {**self.source.input_spec(), "num_modes": self.num_modes}

    def cache_keys(self) -> dict[str, str]:
        """{split: cache key} of the splits it serves: what a checkpoint records of its data."""
        return {split: cache_dir(self.cache_root, self.source, split)[1]
                for split in self.source_splits()}

    def prepare_data(self) -> None:
        for split in self.source_splits():
            build_cache(self.source, split, self.cache_root, num_workers=self.preprocess_workers,
                        progress=self.progress, verify=self.verify)

    def setup(self, stage: str | None = None) -> None:
        roles = ROLES if stage is None else STAGE_SPLITS[stage]
        for role in roles:
            split = self.splits.get(role)
            if split is None or role in self.datasets:
                continue
            if stage is None and split not in self.source.splits():
                continue  # everything the source has; a stage asks for its splits by name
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

    def dataset(self, role: str) -> CachedScenes:
        """The opened cache serving `role` (train/val/test/predict), set up on first use."""
        if self.splits.get(role) is None:
            raise KeyError(f"this data module does not serve the {role!r} role (it serves "
                           f"{sorted(r for r, s in self.splits.items() if s is not None)}); set "
                           f"data.splits.{role}=<split name> or run a task that uses it")
        if role not in self.datasets:
            self.setup({"train": "fit", "val": "validate"}.get(role, role))
        return self.datasets[role]

    def _train_collate(self):
        """collate_scenes, then extra targets, mirror and rotation where configured."""
        steps = [self.extra_targets, self._mirror, RandomRotation() if self.augment_rotation else None]
        steps = [s for s in steps if s is not None]
        return TrainingCollate(steps) if steps else collate_scenes

    def _loader(self, role: str, shuffle: bool) -> DataLoader:
        self.dataset(role)
        train = role == "train"
        collate = self._train_collate() if train else collate_scenes
        if not train and self.corruption is not None:
            collate = self.corruption  # evaluation under corrupted histories (eval.corruption)
        ds = self.datasets[role]
        batch_size = self.batch_size if train else self.eval_batch_size
        common = dict(num_workers=self.num_workers, collate_fn=collate, pin_memory=self.pin_memory,
                      persistent_workers=self.persistent_workers and self.num_workers > 0)
        # A loader of its own generator: iterating it never draws from the global torch RNG, so
        # dropout's random stream is the same whether or not a run was interrupted and resumed
        # (DataLoader draws its workers' base seed from this generator at every iter()).
        common["generator"] = torch.Generator().manual_seed(self.seed)
        rank, world = self._ranks()
        if role == "predict":
            # the data set's order (Lightning rebuilds a predict loader's batch sampler anyway);
            # under DDP a strided share per rank, padded to equal counts with repeats that
            # mfp.distributed.gather_predictions drops again
            sampler = None if world == 1 else torch.utils.data.DistributedSampler(
                ds, num_replicas=world, rank=rank, shuffle=False)
            return DataLoader(ds, batch_size=batch_size, sampler=sampler, **common)
        # without bucketing all scenes share one size: the same sampler deals random batches
        counts = ds.counts if self.bucket_by_size else torch.zeros(len(ds), dtype=torch.long)
        sampler = SizeBucketBatchSampler(counts, batch_size, shuffle=shuffle, seed=self.seed,
                                         rank=rank, world_size=world)
        if self.trainer is not None and train:
            sampler.set_epoch(self.trainer.current_epoch)
            self._resume_sampler(sampler)
            self.train_sampler = sampler
        return DataLoader(ds, batch_sampler=sampler, **common)

    def _ranks(self) -> tuple[int, int]:
        """(global rank, world size) of the trainer's processes; (0, 1) without a trainer."""
        if self.trainer is None:
            return 0, 1
        return int(self.trainer.global_rank), int(self.trainer.world_size)

    # ----------------------------------------------------------------------------- resuming
    def state_dict(self) -> dict:
        """The training order's position, saved in every checkpoint (Lightning calls this).

        `epoch` is the epoch whose batches the training loader is serving and `batches` how many
        of them the fit loop has trained on when the checkpoint is written (mid-epoch
        checkpoints: `ModelCheckpoint(every_n_train_steps=...)`).
        """
        if self.trainer is None or self.train_sampler is None:
            return {}
        progress = self.trainer.fit_loop.epoch_loop.batch_progress.current
        return {"epoch": int(self.train_sampler.served_epoch), "batches": int(progress.processed),
                "batches_per_epoch": len(self.train_sampler), "seed": self.seed}

    def load_state_dict(self, state: dict) -> None:
        """Remember where the checkpoint's run stood; the next train loader starts there."""
        self._resume = dict(state) if state else None

    def _resume_sampler(self, sampler: SizeBucketBatchSampler) -> None:
        state, self._resume = self._resume, None
        if not state:
            return
        if state.get("batches_per_epoch") != len(sampler) or state.get("seed") != self.seed:
            log.warning("the checkpoint's training order (%s) does not fit this run's (%d batches "
                        "per epoch, seed %d): resuming at the start of epoch %d", state, len(sampler),
                        self.seed, self.trainer.current_epoch)
            return
        epoch, done = int(state["epoch"]), int(state["batches"])
        if done >= len(sampler):  # saved at the end of an epoch: the next one starts afresh
            epoch, done = epoch + 1, 0
        sampler.start_at(epoch, done)
        if done:
            log.info("resuming epoch %d at batch %d of %d", epoch, done, len(sampler))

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
