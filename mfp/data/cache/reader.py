"""The reader of a finished cache: its arrays memory-mapped, scenes read one by one or gathered
into a padded `SceneBatch` for a whole batch of indices at once (what the DataLoader uses)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mfp.data.batch import Scene, SceneBatch
from mfp.data.cache.manifest import CacheError, cache_dir, check_cache
from mfp.data.sources.base import SceneSource


class CachedScenes(torch.utils.data.Dataset):
    """A finished cache, memory-mapped. `ds[i]` is a `Scene`; `ds.__getitems__(idx)` a padded
    `SceneBatch` built with vectorised gathers (what the DataLoader uses)."""

    def __init__(self, path: str | os.PathLike, verify: str = "size"):
        self.path = Path(path)
        problem = check_cache(self.path, verify=verify)
        if problem is not None:
            raise CacheError(f"cannot open cache {self.path}: {problem}. Delete it or rerun "
                             "prepare_data to rebuild it.")
        self.manifest = json.loads((self.path / "manifest.json").read_text())
        self._open()

    def _open(self) -> None:
        self.arrays = {p.stem: np.load(p, mmap_mode="r", allow_pickle=False)
                       for p in self.path.glob("*.npy")}
        self.offsets = np.asarray(self.arrays["offsets"])
        self.has_future = "fut" in self.arrays

    # Memmaps would be pickled by value when a spawned worker receives the dataset: reopen instead.
    def __getstate__(self):
        return {"path": self.path, "manifest": self.manifest}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._open()

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.offsets)

    def scene_ids(self) -> list[str]:
        """The dataset identifiers of every scene, in cache order."""
        return [s.decode() for s in self.arrays["scene_id"]]

    def future_std(self, floor: float = 1e-3) -> tuple[float, float] | None:
        """Per-axis std (x, y) of the targets' valid future positions, at least `floor`; None
        for a split without futures. The patch loss's `scale: auto` (mfp/losses.py)."""
        if not self.has_future:
            return None
        rows = self.offsets[:-1]  # the target is the first agent of each scene
        fut = np.asarray(self.arrays["fut"][rows], np.float64)
        mask = np.asarray(self.arrays["fut_mask"][rows], bool)
        std = fut[mask].std(axis=0)
        return float(max(std[0], floor)), float(max(std[1], floor))

    def __getitem__(self, i: int) -> Scene:
        if not -len(self) <= i < len(self):
            raise IndexError(f"scene {i} out of range for a cache of {len(self)} scenes")
        i = i % len(self)
        a, b = self.offsets[i], self.offsets[i + 1]
        arr = self.arrays
        return Scene(
            hist=np.array(arr["hist"][a:b]), hist_mask=np.array(arr["hist_mask"][a:b]),
            agent_type=np.array(arr["agent_type"][a:b]), origin=np.array(arr["origin"][i]),
            heading=float(arr["heading"][i]), scene_id=arr["scene_id"][i].decode(),
            fut=np.array(arr["fut"][a:b]) if self.has_future else None,
            fut_mask=np.array(arr["fut_mask"][a:b]) if self.has_future else None,
            maneuver=int(arr["maneuver"][i]),
        )

    def __getitems__(self, indices: Sequence[int]) -> SceneBatch:
        idx = np.asarray(indices, np.int64)
        start, count = self.offsets[idx], self.offsets[idx + 1] - self.offsets[idx]
        a_max = int(count.max())
        slot = np.arange(a_max)
        mask = slot[None] < count[:, None]  # [B, A]
        rows = (start[:, None] + slot[None])[mask]  # the real agents' rows, scene by scene
        arr = self.arrays
        b = len(idx)

        def gather(name: str, dtype) -> torch.Tensor:
            src = arr[name]
            out = np.zeros((b, a_max) + src.shape[1:], dtype)
            out[mask] = src[rows]
            return torch.from_numpy(out)

        return SceneBatch(
            hist=gather("hist", np.float32),
            hist_mask=gather("hist_mask", bool),
            agent_mask=torch.from_numpy(mask),
            agent_type=gather("agent_type", np.int64),
            origin=torch.from_numpy(np.asarray(arr["origin"][idx], np.float64)),
            heading=torch.from_numpy(np.asarray(arr["heading"][idx], np.float64)),
            scene_id=[s.decode() for s in arr["scene_id"][idx]],
            maneuver=torch.from_numpy(np.asarray(arr["maneuver"][idx], np.int64)),
            fut=gather("fut", np.float32) if self.has_future else None,
            fut_mask=gather("fut_mask", bool) if self.has_future else None,
        )


def open_cache(source: SceneSource, split: str, root: str | os.PathLike) -> CachedScenes:
    """Open the finished cache for (source, split); raise `CacheError` if it is not built."""
    path, key = cache_dir(root, source, split)
    problem = check_cache(path, key, verify="size")
    if problem is not None:
        raise CacheError(f"cache for {source.name}/{split} at {path} is not ready ({problem}); "
                         "call prepare_data() (or build_cache) first")
    return CachedScenes(path)
