"""Versioned, memory-mapped caches of scenes: build once, verify, open everywhere.

The public entry point; the parts live beside it: `manifest` (format version, key, folder name,
the check of a finished cache), `builder` (the lock / reuse / resume protocol of `build_cache`),
`shards` (one work unit preprocessed and written by a worker), `assemble` (shards -> the final
arrays and manifest) and `reader` (`CachedScenes`, the memory-mapped data set).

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

from mfp.data.cache.builder import build_cache
from mfp.data.cache.manifest import (
    AGENT_ARRAYS,
    FORMAT_CHANGES,
    FORMAT_VERSION,
    SCENE_ARRAYS,
    CacheError,
    cache_dir,
    cache_key,
    check_cache,
)
from mfp.data.cache.reader import CachedScenes, open_cache
from mfp.data.cache.shards import pack_scenes

__all__ = [
    "AGENT_ARRAYS", "FORMAT_CHANGES", "FORMAT_VERSION", "SCENE_ARRAYS", "CacheError", "CachedScenes",
    "build_cache", "cache_dir", "cache_key", "check_cache", "open_cache", "pack_scenes",
]
