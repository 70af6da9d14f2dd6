"""Versioned, memory-mapped caches of scenes: build once, verify, open everywhere.

Layout of one cache (one source split) under the cache root:

    <source>-<split>-<key16>/        the finished cache; exists only once complete
        manifest.json                key, fingerprint, format version, counts, per-file sha256
        hist.npy [N_agents, T_h, F] float32     hist_mask.npy [N_agents, T_h] bool
        fut.npy  [N_agents, T_f, 2] float32     fut_mask.npy  [N_agents, T_f] bool   (if futures)
        agent_type.npy [N_agents] int8          offsets.npy [N + 1] int64 (scene i = rows o[i]:o[i+1])
        origin.npy [N, 2] float64  heading.npy [N] float64  maneuver.npy [N] int16  scene_id.npy [N] bytes
    .build-<source>-<split>-<key16>/  an unfinished build: units.json (the hash of its work-unit
                                      list) and one shard per finished unit (reused by the next
                                      build of the same units)
    <source>-<split>-<key16>.lock     serialises builders across processes and DDP ranks

All arrays are plain `.npy` files (no pickles) opened with `mmap_mode="r"`, so DataLoader workers
share the page cache instead of each holding a copy. The key is the sha256 of the source's
fingerprint (its config, including what shapes the work units, and its input files by relative
path, size and content hash: see `mfp.data.sources.base`) and `FORMAT_VERSION`, so a copied or
moved data set finds its caches.

Atomicity: shards are written to a temporary name and renamed; the final cache is assembled in
a temporary directory that is renamed into place after its manifest is written. A killed build
therefore leaves either nothing loadable or a complete cache. A cache whose manifest is missing,
whose key disagrees or whose files fail their size or checksum is rebuilt, with a log line
saying why. Shards are reused only by a build of the same work-unit list (a shard is known by
its number alone, so shards cut at another `files_per_unit` would drop and repeat scenes).

Faults: preprocessing workers run in `mfp.data.workers.WorkerPool`, so a worker killed by the
OOM killer fails the build at once with the unit it held named, and no worker outlives an
interrupted build. The final arrays' space is reserved (`posix_fallocate`) before they are
written through memory maps: a full disk is an error naming the folder and the bytes needed,
not a SIGBUS. Temporaries of dead builders (`*.tmp-<pid>`) are removed under the lock.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mfp.data.batch import Scene, SceneBatch
from mfp.data.locks import file_lock, remove_dead_temporaries, temporary_name
from mfp.data.sources.base import SceneSource
from mfp.data.workers import WorkerFailed, WorkerPool

log = logging.getLogger(__name__)

FORMAT_VERSION = 2
FORMAT_CHANGES = {
    2: "inputs are identified by relative path, size and content hash instead of absolute path "
       "and mtime, and the key holds every setting that shapes the work units",
}
"""Why each format version differs from the one before (logged when an older cache is replaced)."""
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


_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def _no_space(folder: Path, needed: int, err: OSError) -> CacheError:
    free = shutil.disk_usage(folder).free
    return CacheError(
        f"not enough space in {folder} to build the cache: it needs {needed:,} bytes "
        f"({needed / 2**30:.2f} GiB) and {free:,} are free ({err.strerror}). Free space there, or "
        "point data.cache_dir (paths.cache_dir) at a folder with room.")


def _write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    # No fsync: a shard is an intermediate file. The rename makes it whole or absent after a
    # crash of the process; after a power loss `_shard_done` reads every member (zip CRCs) and
    # redoes a shard whose data did not reach the disk. Only the final cache is fsynced
    # (`_assemble`). One fsync per shard was ~8 % of an Argoverse build.
    tmp = temporary_name(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.errno in _DISK_FULL:
            raise _no_space(path.parent, sum(a.nbytes for a in arrays.values()), err) from err
        raise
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
    `num_workers` > 1 preprocesses work units in that many processes. Raises `CacheError` when
    the build fails, and the source's error (`SkipLimitError`) when more of the split's inputs
    were skipped than it allows, for a new cache and a reused one alike.
    """
    final, key = cache_dir(root, source, split)
    with file_lock(final.with_name(final.name + ".lock")):
        _remove_leftovers(final)
        problem = check_cache(final, key, verify=verify)
        if problem is None:
            shutil.rmtree(final.with_name(".build-" + final.name), ignore_errors=True)
        else:
            if final.exists():
                log.warning("cache %s is unusable (%s); rebuilding it", final, problem)
                shutil.rmtree(final)
            else:
                _log_why_new(final, source, split, key)
            _build(source, split, final, key, num_workers, progress)
        skipped = json.loads((final / "manifest.json").read_text()).get("skipped")
    if skipped is not None:
        source.check_skips(split, skipped)
    return final


def _log_why_new(final: Path, source: SceneSource, split: str, key: str) -> None:
    """Say why a cache is built when caches of the same source and split exist under other keys."""
    pattern = re.compile(rf"{re.escape(source.name)}-{re.escape(split)}-[0-9a-f]{{16}}")
    others = sorted(p for p in final.parent.glob(f"{source.name}-{split}-*")
                    if p.is_dir() and p != final and pattern.fullmatch(p.name))
    if not others:
        return
    older = {}
    for p in others:
        try:
            version = json.loads((p / "manifest.json").read_text()).get("format_version")
        except (OSError, ValueError):
            continue
        if isinstance(version, int) and version < FORMAT_VERSION:
            older[p.name] = version
    if older:
        log.info("%s/%s: building the cache anew (key %s): %s were built by an older cache format "
                 "(%s; now %d: %s). They are not used any more and can be deleted.", source.name,
                 split, key[:16], ", ".join(older), ", ".join(map(str, sorted(set(older.values())))),
                 FORMAT_VERSION, FORMAT_CHANGES.get(FORMAT_VERSION, "see mfp/data/cache.py"))
    else:
        log.info("config or inputs changed for %s/%s (key %s differs from %s): building a new cache",
                 source.name, split, key[:16], ", ".join(p.name for p in others))


def _remove_leftovers(final: Path) -> None:
    """Remove what killed builders left: half-assembled caches and half-written shards.

    Runs under the cache's lock, so no live builder owns them. Finished shards stay (reused).
    """
    remove_dead_temporaries(final.parent, final.name)
    work = final.with_name(".build-" + final.name)
    remove_dead_temporaries(work)


def _work_folder(final: Path, units: list) -> Path:
    """The unfinished build's folder, holding shards of exactly this work-unit list.

    Shards are numbered by unit, so shards cut from another list (the same inputs chunked at
    another `files_per_unit`, from a source whose key leaves that out) would drop and repeat
    scenes: a folder whose recorded list differs is emptied first, with a log line.
    """
    work = final.with_name(".build-" + final.name)
    record = work / "units.json"
    units_hash = hashlib.sha256(repr(units).encode()).hexdigest()
    try:
        saved = json.loads(record.read_text()).get("units_hash")
    except (OSError, ValueError, AttributeError):
        saved = None
    if work.exists() and saved != units_hash:
        shards = len(list(work.glob("shard-*")))
        if shards:
            log.warning("discarding %d shards of an interrupted build of %s: they were made for "
                        "another list of work units (%s, now %d units %s)", shards, final.name,
                        "unrecorded" if saved is None else saved[:16], len(units), units_hash[:16])
        shutil.rmtree(work)
    if not record.exists():
        work.mkdir(parents=True, exist_ok=True)
        tmp = temporary_name(record)
        tmp.write_text(json.dumps({"units_hash": units_hash, "num_units": len(units)}))
        os.replace(tmp, record)
    return work


def _build(source, split, final: Path, key: str, num_workers: int, progress: bool) -> None:
    started = time.perf_counter()
    with_future = source.has_future(split)
    units = list(source.work_units(split))
    work = _work_folder(final, units)
    shard = [str(work / f"shard-{i:06d}.npz") for i in range(len(units))]
    todo = [i for i in range(len(units)) if not _shard_done(shard[i])]
    if len(todo) < len(units):
        log.info("reusing %d finished shards of an interrupted build of %s", len(units) - len(todo),
                 final.name)
    jobs = [(source, split, i, units[i], shard[i], with_future) for i in todo]
    bar = _progress(len(units), len(units) - len(todo), f"cache {source.name}/{split}", progress)
    failed: list[tuple[int, BaseException]] = []
    try:
        if num_workers > 1 and len(jobs) > 1:  # a pool of one only adds a fork and the IPC
            with WorkerPool(_build_unit, min(num_workers, len(jobs))) as pool:
                for _, (index, _, err) in pool.imap_unordered(jobs):
                    bar.update(1)
                    if err is not None:
                        failed.append((index, err))
        else:
            for job in jobs:
                index, _, err = _build_unit(job)
                bar.update(1)
                if err is not None:
                    failed.append((index, err))
    except WorkerFailed as err:
        held = "" if err.position is None else f" while building unit {units[todo[err.position]]!r}"
        raise CacheError(
            f"building {final.name} failed: {err}{held}. The finished units' shards are kept and "
            "reused when you rerun; if memory ran out, lower data.preprocess_workers or make the "
            "work units smaller (data.source.files_per_unit).") from err
    finally:
        bar.close()
    if failed:
        index, err = min(failed, key=lambda f: f[0])
        raise CacheError(
            f"building {final.name} failed in {len(failed)} of {len(units)} work units; the first, "
            f"unit {units[index]!r}: {type(err).__name__}: {err}. The other units' shards are kept "
            "and reused when you rerun after fixing the cause.") from err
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
    parts = _open_shards(shards, final)
    tmp = temporary_name(final)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        n_scenes, n_agents = _write_arrays(tmp, parts, final, with_future)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk gets its space back at once
        raise
    finally:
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
    # Inputs a reader skipped (data.on_error=skip): counted against the split's inputs and listed
    # with their reasons, so nothing is dropped silently (`build_cache` enforces the source's
    # max_skip_fraction); the report also logs a one-line summary at the end of the build.
    manifest["skipped"] = source.skip_summary(split)
    with open(tmp / "manifest.json", "w") as f:
        json.dump(manifest, f, indent=1, default=str)
        f.flush()
        os.fsync(f.fileno())
    for p in tmp.iterdir():  # make the data durable before the rename publishes it
        with open(p, "rb") as f:
            os.fsync(f.fileno())
    os.replace(tmp, final)


def _open_shards(shards: list[str], final: Path) -> list:
    """The non-empty shards, opened (lazily read `NpzFile`s); a damaged one is removed and named."""
    parts = []
    for path in shards:
        if Path(path + ".empty").exists():
            continue
        try:
            z = np.load(path, allow_pickle=False)
            z["offsets"]  # noqa: B018 - touch one member so a damaged archive fails here
        except Exception as err:  # noqa: BLE001 - a damaged shard: drop it so the rerun redoes it
            for opened in parts:
                opened.close()
            Path(path).unlink(missing_ok=True)
            raise CacheError(f"shard {path} of {final.name} is damaged ({err}); it was removed, "
                             "rerun to rebuild it") from err
        parts.append(z)
    if not parts:
        raise CacheError(
            f"{final.name} produced no scenes: check data.root and the split definition "
            "(every input was empty or skipped)")
    return parts


def _write_arrays(tmp: Path, parts: list, final: Path, with_future: bool) -> tuple[int, int]:
    """Write the cache's arrays into `tmp` from the shards; returns (scenes, agents).

    Every file is created at its full size and its blocks reserved before any data is written.
    """
    names = list(AGENT_ARRAYS if with_future else AGENT_ARRAYS[:2] + AGENT_ARRAYS[4:]) + list(SCENE_ARRAYS)
    counts = np.concatenate([np.diff(z["offsets"]) for z in parts])
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    n_scenes, n_agents = len(counts), int(offsets[-1])
    maps = {"offsets": np.lib.format.open_memmap(tmp / "offsets.npy", mode="w+", dtype=np.int64,
                                                 shape=offsets.shape)}
    for name in names:
        if name == "offsets":
            continue
        first = parts[0][name]
        dtype = first.dtype
        if name == "scene_id":
            dtype = np.dtype(f"S{max(z['scene_id'].dtype.itemsize for z in parts)}")
        rows = n_scenes if name in SCENE_ARRAYS else n_agents
        maps[name] = np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=dtype,
                                               shape=(rows,) + first.shape[1:])
    _reserve(final.parent, [tmp / f"{name}.npy" for name in maps])
    mm = maps.pop("offsets")
    mm[:] = offsets
    mm.flush()
    for name, mm in maps.items():
        at = 0
        for z in parts:
            block = z[name]
            mm[at:at + len(block)] = block
            at += len(block)
            del block
        if at != len(mm):
            raise CacheError(f"shards of {final.name} disagree on the length of {name}")
        mm.flush()
    maps.clear()  # unmaps
    return n_scenes, n_agents


def _reserve(folder: Path, files: list[Path]) -> None:
    """Allocate the files' blocks now (they were created sparse, at full length).

    A memory-mapped write into a sparse file on a full disk has no way to report the error:
    the kernel sends SIGBUS and the process dies without a message. Reserving first turns that
    into a `CacheError` naming the folder and the bytes needed. File systems that cannot
    reserve space (posix_fallocate unsupported) keep the old behaviour.
    """
    fallocate = getattr(os, "posix_fallocate", None)
    if fallocate is None:  # macOS
        return
    needed = sum(p.stat().st_size for p in files)
    for p in files:
        fd = os.open(p, os.O_RDWR)
        try:
            fallocate(fd, 0, os.fstat(fd).st_size)
        except OSError as err:
            if err.errno in _DISK_FULL:
                raise _no_space(folder, needed, err) from err
            if err.errno in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                return
            raise
        finally:
            os.close(fd)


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
