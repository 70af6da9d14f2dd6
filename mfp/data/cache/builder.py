"""The build protocol of a cache: one builder at a time under a file lock, a finished cache
reused after its check, the leftovers of killed builders removed, the shards of an interrupted
build of the same work units reused, the missing units preprocessed (in a `WorkerPool` when
asked), then the shards assembled (`mfp.data.cache.assemble`)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import time
from pathlib import Path

from mfp.data.cache.assemble import assemble
from mfp.data.cache.manifest import (
    FORMAT_CHANGES,
    FORMAT_VERSION,
    CacheError,
    cache_dir,
    check_cache,
)
from mfp.data.cache.shards import build_unit, shard_done
from mfp.data.locks import file_lock, remove_dead_temporaries, temporary_name
from mfp.data.sources.base import SceneSource
from mfp.data.workers import WorkerFailed, WorkerPool

log = logging.getLogger(__name__)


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
                 FORMAT_VERSION, FORMAT_CHANGES.get(FORMAT_VERSION, "see mfp/data/cache/manifest.py"))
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
    todo = [i for i in range(len(units)) if not shard_done(shard[i])]
    if len(todo) < len(units):
        log.info("reusing %d finished shards of an interrupted build of %s", len(units) - len(todo),
                 final.name)
    jobs = [(source, split, i, units[i], shard[i], with_future) for i in todo]
    bar = _progress(len(units), len(units) - len(todo), f"cache {source.name}/{split}", progress)
    failed: list[tuple[int, BaseException]] = []
    try:
        if num_workers > 1 and len(jobs) > 1:  # a pool of one only adds a fork and the IPC
            with WorkerPool(build_unit, min(num_workers, len(jobs))) as pool:
                for _, (index, _, err) in pool.imap_unordered(jobs):
                    bar.update(1)
                    if err is not None:
                        failed.append((index, err))
        else:
            for job in jobs:
                index, _, err = build_unit(job)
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
    assemble(work, shard, final, key, source, split, with_future)
    shutil.rmtree(work, ignore_errors=True)
    log.info("built cache %s in %.1f s", final, time.perf_counter() - started)


def _progress(total: int, done: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm  # a progress bar only when one is shown

    return tqdm(total=total, initial=done, desc=desc, unit="unit", leave=False,
                disable=True if not enabled else None)  # None: off when not a terminal
