"""One work unit's shard: its scenes packed into the cache's arrays and written atomically as an
`.npz` (or an `.empty` marker), by a preprocessing worker; and the check that a shard left by an
interrupted build is whole, so the next build reuses it."""

from __future__ import annotations

import errno
import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mfp.data.batch import Scene
from mfp.data.cache.manifest import CacheError
from mfp.data.locks import temporary_name

log = logging.getLogger(__name__)

DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def pack_scenes(scenes: Sequence[Scene], with_future: bool) -> dict[str, np.ndarray]:
    """Concatenate scenes into the cache's contiguous arrays (see the layout in `mfp.data.cache`)."""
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


def no_space_error(folder: Path, needed: int, err: OSError) -> CacheError:
    """The error for a full disk, naming the folder, the bytes needed and the fix."""
    free = shutil.disk_usage(folder).free
    return CacheError(
        f"not enough space in {folder} to build the cache: it needs {needed:,} bytes "
        f"({needed / 2**30:.2f} GiB) and {free:,} are free ({err.strerror}). Free space there, or "
        "point data.cache_dir (paths.cache_dir) at a folder with room.")


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    # No fsync: a shard is an intermediate file. The rename makes it whole or absent after a
    # crash of the process; after a power loss `shard_done` reads every member (zip CRCs) and
    # redoes a shard whose data did not reach the disk. Only the final cache is fsynced
    # (`mfp.data.cache.assemble`). One fsync per shard was ~8 % of an Argoverse build.
    tmp = temporary_name(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.errno in DISK_FULL:
            raise no_space_error(path.parent, sum(a.nbytes for a in arrays.values()), err) from err
        raise
    os.replace(tmp, path)


def shard_done(path: str) -> bool:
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


def build_unit(args) -> tuple[int, int, BaseException | None]:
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
            write_shard(Path(shard_path), pack_scenes(scenes, with_future))
        else:  # an empty unit (e.g. every file of it skipped) still marks itself done
            Path(shard_path + ".empty").touch()
        return index, len(scenes), None
    except Exception as err:  # noqa: BLE001 - reported by the parent with the unit named
        return index, 0, err
