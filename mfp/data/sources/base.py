"""What every data source provides to the cache: work units, scenes, and a fingerprint.

A source turns raw material (procedural seeds, CSV files, JSON tables) into `Scene`s. The cache
never looks inside: it asks for the split's work units (picklable, e.g. a chunk index or a file
path), hands them to worker processes one by one, and keys the result by `fingerprint(split)`,
which must change whenever anything that changes the scenes or the work units changes (config
values such as `files_per_unit`, input files).

Input files enter the fingerprint by content identity (`file_list_fingerprint`): path relative
to the data root, size and an xxh3-128 hash of the bytes. A data set copied with `cp -a`, freshly
extracted from its archive or mounted elsewhere has the same fingerprint, and so reuses its
caches; mtimes and absolute paths stay out. xxh3 rather than blake2b: the 2,600 files (233 MB)
of the Argoverse 1 dev set hash in ~0.06 s against ~0.37 s (cryptographic strength is not needed
to notice an edited file). Hashes are remembered per process while a file's stat is unchanged,
as the fingerprint is asked for several times per run.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass

import xxhash

from mfp.data.batch import Scene


@dataclass(frozen=True)
class Timing:
    """Sampling of a data set: seconds per step, history and future lengths (steps)."""

    dt: float
    t_hist: int
    t_fut: int


class SceneSource(ABC):
    """Base class of every data source (synthetic, argoverse, nuscenes, av2, ethucy)."""

    name: str = "source"
    timing: Timing
    # {split name: that split's settings or input files}; None: a source that serves the
    # standard splits and takes any split name
    configs: Mapping[str, object] | None = None
    # How raw tracks become a scene, for code that cuts scenes outside the reader (a deployed
    # `mfp.Predictor`): neighbours observed at the current step within `radius` of the target,
    # nearest first, at most `max_neighbors` (None: no limit); the target's heading from its
    # motion over at least `heading_min_dist` metres (inf: taken from annotations).
    radius: float | None = None
    max_neighbors: int | None = None
    heading_min_dist: float = 0.5
    # the target must be observed at this many history steps (None: the current step alone)
    min_target_hist: int | None = None
    # bumped when the reader's scenes change for the same input files
    reader_version: int = 1
    # the class of the agents the data set predicts (an AGENT_TYPES name)
    target_type: str = "vehicle"

    @abstractmethod
    def work_units(self, split: str) -> Sequence[Hashable]:
        """The independent pieces of work for `split`, in the order their scenes appear."""

    @abstractmethod
    def load_unit(self, split: str, unit: Hashable) -> list[Scene]:
        """The scenes of one work unit (runs in a worker process; must be deterministic)."""

    @abstractmethod
    def fingerprint(self, split: str) -> dict:
        """JSON-serialisable description of everything that determines the split's scenes."""

    def has_future(self, split: str) -> bool:
        """False for splits that ship without ground truth (benchmark test sets)."""
        return True

    def splits(self) -> tuple[str, ...]:
        """The split names this source defines (the data module serves only these of its
        `splits`): the keys of `configs`, or train, val and test."""
        return tuple(self.configs) if self.configs is not None else ("train", "val", "test")

    def input_spec(self) -> dict:
        """What shapes the scenes a network reads, whatever the files: the source kind, its
        reader's version, the time grid and the rules that cut tracks into scenes. A network
        trained on one source reads the scenes of another with the same spec."""
        tm = self.timing
        return {"source": self.name, "reader_version": self.reader_version, "dt": tm.dt,
                "t_hist": tm.t_hist, "t_fut": tm.t_fut, "radius": self.radius,
                "max_neighbors": self.max_neighbors, "min_target_hist": self.min_target_hist,
                "heading_min_dist": self.heading_min_dist}

    def skip_report(self, split: str) -> list[dict]:
        """The inputs a build of `split` left out (`on_error=skip`), one dict with the file and
        the reason per input; the cache manifest lists them. None by default."""
        return []

    def skip_summary(self, split: str) -> dict:
        """What the cache manifest records of the inputs left out of `split`:
        {count, files: [{file, reason}, ...]} (sources that read files add `inputs`)."""
        skipped = self.skip_report(split)
        return {"count": len(skipped), "files": skipped}

    def check_skips(self, split: str, summary: dict) -> None:
        """Raise if `summary` (from `skip_summary`) shows more skipping than the source allows."""
        return None


# (path, device, inode, size, mtime, ctime) -> content hash, in this process. The ctime is there
# because no one can set it back: an edit that restores size and mtime still misses the memo.
_HASHES: dict[tuple, str] = {}


def content_identity(path: str | os.PathLike, chunk: int = 1 << 22) -> tuple[int, str]:
    """(size, xxh3-128 of the bytes as hex), the hash remembered while the file's stat holds."""
    with open(path, "rb") as f:
        st = os.fstat(f.fileno())
        memo = (os.fspath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
        if memo not in _HASHES:
            if st.st_size <= chunk:  # one read of the known size: no chunk-sized buffers
                digest = xxhash.xxh3_128_hexdigest(f.read())
            else:
                h = xxhash.xxh3_128()
                while block := f.read(chunk):
                    h.update(block)
                digest = h.hexdigest()
            _HASHES[memo] = digest
    return st.st_size, _HASHES[memo]


def file_list_fingerprint(paths: Sequence[str | os.PathLike], root: str | os.PathLike) -> list[list]:
    """[[path relative to root, size, content hash], ...]: an edited, replaced, added or renamed
    file changes it; copying or moving the data set (`root` with it) does not."""
    base = os.path.abspath(root) + os.sep
    out = []
    for p in paths:
        full = os.path.abspath(p)
        rel = full[len(base):] if full.startswith(base) else os.path.relpath(full, base)
        out.append([rel.replace(os.sep, "/"), *content_identity(full)])
    return out
