"""Versioned, memory-mapped caches of scenes: build once, verify, open everywhere.

Layout of one cache (one source split) under the cache root:

    <source>-<split>-<key16>/        the finished cache; exists only once complete
        manifest.json                key, fingerprint, format version, counts, per-file sha256
        hist.npy [N_agents, T_h, F] float32     hist_mask.npy [N_agents, T_h] bool
        fut.npy  [N_agents, T_f, 2] float32     fut_mask.npy  [N_agents, T_f] bool   (if futures)
        agent_type.npy [N_agents] int8          offsets.npy [N + 1] int64 (scene i = rows o[i]:o[i+1])
        origin.npy [N, 2] float64  heading.npy [N] float64  maneuver.npy [N] int16  scene_id.npy [N] bytes
    .build-<source>-<split>-<key16>/  shards of an unfinished build (reused by the next build)
    <source>-<split>-<key16>.lock     serialises builders across processes and DDP ranks

All arrays are plain `.npy` files (no pickles) opened with `mmap_mode="r"`, so DataLoader workers
share the page cache instead of each holding a copy. The key is the sha256 of the source's
fingerprint (its config and input files with sizes and mtimes) and `FORMAT_VERSION`.

Atomicity: shards are written to a temporary name and renamed; the final cache is assembled in
a temporary directory that is renamed into place after its manifest is written. A killed build
therefore leaves either nothing loadable or a complete cache. A cache whose manifest is missing,
whose key disagrees or whose files fail their size or checksum is rebuilt, with a log line
saying why.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mfp.data.batch import Scene, SceneBatch
from mfp.data.locks import file_lock
from mfp.data.sources.base import SceneSource

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
AGENT_ARRAYS = ("hist", "hist_mask", "fut", "fut_mask", "agent_type")
SCENE_ARRAYS = ("offsets", "origin", "heading", "maneuver", "scene_id")


class CacheError(RuntimeError):
    """A cache that cannot be used (missing, damaged, or built from a different config)."""


# ----------------------------------------------------------------------------- keys and paths
def cache_key(fingerprint: dict) -> str:
    payload = json.dumps({"format_version": FORMAT_VERSION, "fingerprint": fingerprint},
                         sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()


def cache_dir(root: str | os.PathLike, source: SceneSource, split: str) -> tuple[Path, str]:
    key = cache_key(source.fingerprint(split))
    return Path(root) / f"{source.name}-{split}-{key[:16]}", key


def _sha256(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------- packing
def pack_scenes(scenes: Sequence[Scene], with_future: bool) -> dict[str, np.ndarray]:
    """Concatenate scenes into the cache's contiguous arrays (see the module docstring)."""
    counts = np.array([s.num_agents for s in scenes], np.int64)
    offsets = np.zeros(len(scenes) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    arrays = {
        "hist": np.concatenate([s.hist for s in scenes]).astype(np.float32, copy=False),
        "hist_mask": np.concatenate([s.hist_mask for s in scenes]).astype(bool, copy=False),
        "agent_type": np.concatenate([s.agent_type for s in scenes]).astype(np.int8, copy=False),
        "offsets": offsets,
        "origin": np.stack([np.asarray(s.origin, np.float64) for s in scenes]),
        "heading": np.array([s.heading for s in scenes], np.float64),
        "maneuver": np.array([s.maneuver for s in scenes], np.int16),
        "scene_id": np.array([s.scene_id.encode() for s in scenes], dtype=np.bytes_),
    }
    if with_future:
        arrays["fut"] = np.concatenate([s.fut for s in scenes]).astype(np.float32, copy=False)
        arrays["fut_mask"] = np.concatenate([s.fut_mask for s in scenes]).astype(bool, copy=False)
    return arrays


def _write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    # No fsync: a shard is an intermediate file. The rename makes it whole or absent after a
    # crash of the process; after a power loss `_shard_done` reads every member (zip CRCs) and
    # redoes a shard whose data did not reach the disk. Only the final cache is fsynced
    # (`_assemble`). One fsync per shard was ~8 % of an Argoverse build.
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def _shard_done(path: str) -> bool:
    """True if the unit's shard exists and opens; a damaged shard is removed so it is redone."""
    if Path(path + ".empty").exists():
        return True
    if not Path(path).exists():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            for name in z.files:  # reading every member checks its CRC, not only the structure
                z[name]  # noqa: B018
        return True
    except Exception as err:  # noqa: BLE001 - any failure means: redo this unit
        log.warning("shard %s of an interrupted build is damaged (%s); redoing it", path, err)
        Path(path).unlink()
        return False


def _build_unit(args) -> tuple[int, int, BaseException | None]:
    """Worker: load one work unit, validate its scenes, write its shard.

    Returns (index, scene count, error). Errors are returned, not raised, so one bad unit does
    not kill the units running beside it: their shards are finished and reused by the rerun.
    """
    source, split, index, unit, shard_path, with_future = args
    try:
        scenes = source.load_unit(split, unit)
        for s in scenes:
            s.validate(source=f"{source.name}/{split} unit {unit!r}")
        if scenes:
            _write_shard(Path(shard_path), pack_scenes(scenes, with_future))
        else:  # an empty unit (e.g. every file of it skipped) still marks itself done
            Path(shard_path + ".empty").touch()
        return index, len(scenes), None
    except Exception as err:  # noqa: BLE001 - reported by the parent with the unit named
        return index, 0, err


# ----------------------------------------------------------------------------- build
def build_cache(source: SceneSource, split: str, root: str | os.PathLike, num_workers: int = 0,
                progress: bool = True, verify: str = "full") -> Path:
    """Build (or reuse) the cache of `source`'s `split` under `root`; returns its directory.

    Safe to call from several processes at once: one builds, the others wait and reuse it.
    `num_workers` > 0 preprocesses work units in that many processes.
    """
    final, key = cache_dir(root, source, split)
    with file_lock(final.with_name(final.name + ".lock")):
        _remove_leftovers(final)
        problem = check_cache(final, key, verify=verify)
        if problem is None:
            shutil.rmtree(final.with_name(".build-" + final.name), ignore_errors=True)
            return final
        if final.exists():
            log.warning("cache %s is unusable (%s); rebuilding it", final, problem)
            shutil.rmtree(final)
        else:
            stale = sorted(p.name for p in final.parent.glob(f"{source.name}-{split}-*")
                           if p.is_dir() and p != final)
            if stale:
                log.info("config or inputs changed for %s/%s (key %s differs from %s): building a "
                         "new cache", source.name, split, key[:16], ", ".join(stale))
        _build(source, split, final, key, num_workers, progress)
        return final


def _remove_leftovers(final: Path) -> None:
    """Remove what killed builders left: half-assembled caches and half-written shards.

    Runs under the cache's lock, so no live builder owns them. Finished shards stay (reused).
    """
    for tmp in final.parent.glob(final.name + ".tmp-*"):
        log.info("removing %s, left by a killed build", tmp)
        shutil.rmtree(tmp, ignore_errors=True)
    work = final.with_name(".build-" + final.name)
    for tmp in work.glob("*.tmp-*") if work.is_dir() else []:
        tmp.unlink(missing_ok=True)


def _build(source, split, final: Path, key: str, num_workers: int, progress: bool) -> None:
    started = time.perf_counter()
    with_future = source.has_future(split)
    units = list(source.work_units(split))
    work = final.with_name(".build-" + final.name)
    work.mkdir(parents=True, exist_ok=True)
    shard = [str(work / f"shard-{i:06d}.npz") for i in range(len(units))]
    todo = [i for i in range(len(units)) if not _shard_done(shard[i])]
    if len(todo) < len(units):
        log.info("reusing %d finished shards of an interrupted build of %s", len(units) - len(todo),
                 final.name)
    jobs = [(source, split, i, units[i], shard[i], with_future) for i in todo]
    bar = _progress(len(units), len(units) - len(todo), f"cache {source.name}/{split}", progress)
    failed: list[tuple[int, BaseException]] = []
    if num_workers > 1 and len(jobs) > 1:  # a pool of one only adds a fork and the IPC
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ctx.Pool(min(num_workers, len(jobs))) as pool:
            for index, _, err in pool.imap_unordered(_build_unit, jobs):
                bar.update(1)
                if err is not None:
                    failed.append((index, err))
    else:
        for job in jobs:
            index, _, err = _build_unit(job)
            bar.update(1)
            if err is not None:
                failed.append((index, err))
    if failed:
        bar.close()
        index, err = min(failed, key=lambda f: f[0])
        raise CacheError(
            f"building {final.name} failed in {len(failed)} of {len(units)} work units; the first, "
            f"unit {units[index]!r}: {type(err).__name__}: {err}. The other units' shards are kept "
            "and reused when you rerun after fixing the cause.") from err
    bar.close()
    _assemble(work, shard, final, key, source, split, with_future)
    shutil.rmtree(work, ignore_errors=True)
    log.info("built cache %s in %.1f s", final, time.perf_counter() - started)


def _progress(total: int, done: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm  # a progress bar only when one is shown

    return tqdm(total=total, initial=done, desc=desc, unit="unit", leave=False,
                disable=True if not enabled else None)  # None: off when not a terminal


def _assemble(work: Path, shards: list[str], final: Path, key: str, source, split: str,
              with_future: bool) -> None:
    """Concatenate the shards into the final contiguous arrays, atomically.

    Streams one array of one shard at a time, so assembling a cache never needs more memory
    than its largest shard array (a full Argoverse train split is gigabytes).
    """
    parts = []
    for path in shards:
        if Path(path + ".empty").exists():
            continue
        try:
            z = np.load(path, allow_pickle=False)
            z["offsets"]  # noqa: B018 - touch one member so a damaged archive fails here
        except Exception as err:  # noqa: BLE001 - a damaged shard: drop it so the rerun redoes it
            Path(path).unlink(missing_ok=True)
            raise CacheError(f"shard {path} of {final.name} is damaged ({err}); it was removed, "
                             "rerun to rebuild it") from err
        parts.append(z)
    if not parts:
        raise CacheError(
            f"{source.name}/{split} produced no scenes: check data.root and the split definition "
            "(every input was empty or skipped)")
    tmp = final.with_name(final.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    names = list(AGENT_ARRAYS if with_future else AGENT_ARRAYS[:2] + AGENT_ARRAYS[4:]) + list(SCENE_ARRAYS)
    counts = np.concatenate([np.diff(z["offsets"]) for z in parts])
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    n_scenes, n_agents = len(counts), int(offsets[-1])
    np.save(tmp / "offsets.npy", offsets)
    for name in names:
        if name == "offsets":
            continue
        per_scene = name in SCENE_ARRAYS
        first = parts[0][name]
        dtype = first.dtype
        if name == "scene_id":
            dtype = np.dtype(f"S{max(z['scene_id'].dtype.itemsize for z in parts)}")
        rows = n_scenes if per_scene else n_agents
        mm = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=dtype,
                                       shape=(rows,) + first.shape[1:])
        at = 0
        for z in parts:
            block = z[name]
            mm[at:at + len(block)] = block
            at += len(block)
            del block
        if at != rows:
            raise CacheError(f"shards of {final.name} disagree on the length of {name}")
        mm.flush()
        del mm
    for z in parts:
        z.close()
    files = {p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in sorted(tmp.glob("*.npy"))}
    t = source.timing
    manifest = {
        "format_version": FORMAT_VERSION,
        "key": key,
        "source": source.name,
        "split": split,
        "fingerprint": source.fingerprint(split),
        "num_scenes": int(n_scenes),
        "num_agents": int(n_agents),
        "has_future": bool(with_future),
        "timing": {"dt": t.dt, "t_hist": t.t_hist, "t_fut": t.t_fut},
        "files": files,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    # Inputs a reader skipped (data.on_error=skip): listed with their reasons so nothing is
    # dropped silently; `skip_report` also logs a one-line summary at the end of the build.
    skipped = source.skip_report(split)
    manifest["skipped"] = {"count": len(skipped), "files": skipped}
    with open(tmp / "manifest.json", "w") as f:
        json.dump(manifest, f, indent=1, default=str)
        f.flush()
        os.fsync(f.fileno())
    for p in tmp.iterdir():  # make the data durable before the rename publishes it
        with open(p, "rb") as f:
            os.fsync(f.fileno())
    os.replace(tmp, final)


# ----------------------------------------------------------------------------- verify / open
def check_cache(path: Path, key: str | None = None, verify: str = "full") -> str | None:
    """None if the cache at `path` is complete and intact, else a reason it is not.

    verify: "full" re-hashes every file against the manifest; "size" checks sizes only.
    """
    manifest_path = Path(path) / "manifest.json"
    if not manifest_path.exists():
        return "no cache" if not Path(path).exists() else "manifest missing (incomplete build)"
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as err:
        return f"manifest unreadable ({err})"
    if manifest.get("format_version") != FORMAT_VERSION:
        return f"format version {manifest.get('format_version')} != {FORMAT_VERSION}"
    if key is not None and manifest.get("key") != key:
        return f"key {str(manifest.get('key'))[:16]} != {key[:16]}"
    for name, info in manifest.get("files", {}).items():
        p = Path(path) / name
        if not p.exists():
            return f"{name} missing"
        if p.stat().st_size != info["bytes"]:
            return f"{name} has {p.stat().st_size} bytes, manifest says {info['bytes']}"
        if verify == "full" and _sha256(p) != info["sha256"]:
            return f"{name} fails its checksum"
    return None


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
