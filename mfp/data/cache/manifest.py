"""What identifies and vouches for a cache: its format version, its key, its folder name and the
check of a finished cache against its manifest (see the layout in `mfp.data.cache`)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from mfp.data.sources.base import SceneSource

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


def cache_key(fingerprint: dict) -> str:
    payload = json.dumps({"format_version": FORMAT_VERSION, "fingerprint": fingerprint},
                         sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()


def cache_dir(root: str | os.PathLike, source: SceneSource, split: str) -> tuple[Path, str]:
    key = cache_key(source.fingerprint(split))
    return Path(root) / f"{source.name}-{split}-{key[:16]}", key


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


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
        if verify == "full" and file_sha256(p) != info["sha256"]:
            return f"{name} fails its checksum"
    return None
