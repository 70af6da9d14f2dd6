"""What every data source provides to the cache: work units, scenes, and a fingerprint.

A source turns raw material (procedural seeds, CSV files, JSON tables) into `Scene`s. The cache
never looks inside: it asks for the split's work units (picklable, e.g. a chunk index or a file
path), hands them to worker processes one by one, and keys the result by `fingerprint(split)`,
which must change whenever anything that changes the scenes changes (config values, input files).
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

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


def file_list_fingerprint(paths: Sequence[str | os.PathLike]) -> list[list]:
    """[[name, size, mtime_ns], ...] for input files, so an edited or replaced file changes the key."""
    out = []
    for p in paths:
        st = Path(p).stat()
        out.append([str(p), st.st_size, st.st_mtime_ns])
    return out
