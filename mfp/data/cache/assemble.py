"""The last step of a build: the finished shards concatenated into the cache's contiguous arrays
and its manifest, in a temporary folder renamed into place once everything is durable.

Memory stays bounded by the largest shard array (arrays are streamed through memory maps), and a
full disk is a `CacheError` before any data is written (space is reserved with
`posix_fallocate`), not a SIGBUS.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from mfp.data.cache.manifest import (
    AGENT_ARRAYS,
    FORMAT_VERSION,
    SCENE_ARRAYS,
    CacheError,
    file_sha256,
)
from mfp.data.cache.shards import DISK_FULL, no_space_error
from mfp.data.locks import temporary_name


def assemble(work: Path, shards: list[str], final: Path, key: str, source, split: str,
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
    files = {p.name: {"bytes": p.stat().st_size, "sha256": file_sha256(p)}
             for p in sorted(tmp.glob("*.npy"))}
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
            if err.errno in DISK_FULL:
                raise no_space_error(folder, needed, err) from err
            if err.errno in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                return
            raise
        finally:
            os.close(fd)
