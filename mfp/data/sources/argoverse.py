"""Argoverse 1 motion forecasting: the official CSVs -> target-centric scenes.

One CSV per sequence, columns `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME` (any order; CITY_NAME
is not needed). 10 Hz, 20 observed + 30 future steps for the AGENT, which is the target.

Layouts (`data.root`):
- the official release: `root/{train,val,test_obs}/data/*.csv` (`splits` maps split -> folder);
- a flat folder of CSVs (`root`, `root/data` or `root/*/data`) plus `split_file`, a JSON
  `{split: [ids]}` listing `<id>.csv` per split (a bare name such as `av1_real` means the split
  file shipped in `mfp/data/sources/splits/`);
- either of these packed as a `.tar.xz` (or other tar) archive: it is unpacked once into
  `extract_dir` (the cache directory in the configs) and reused.

Choices the format leaves open and how we resolved them:
- Time grid: step k is the k-th distinct timestamp of the file (as argoverse-api's baselines do
  with `np.unique`), never `round((t - t0) / 0.1)`: about 5 % of real files have gaps, and the
  AGENT's rows are the file's timestamps. Velocities use the nominal 0.1 s.
- Neighbours: every other track observed at the current step (step 20), within `radius` metres
  of the target, nearest first, at most `max_neighbors`. The AV follows the same rule with type
  "ego"; OTHERS have no class in Argoverse 1 and get "other"; the AGENT is a "vehicle".
- Target checks: the AGENT must be observed at the current step and at >= `min_target_hist`
  history steps, and in labelled splits at the last future step (the endpoint every metric
  needs). Splits in `unlabeled_splits` (the official `test`) ignore any future rows and yield
  scenes without futures.
- Parsing: `mfp.data.sources.av1_csv` (a pyarrow fast path checked against a pure-Python
  reference tokeniser that names the line and column of bad input).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mfp.data.batch import Scene
from mfp.data.frames import heading_fingerprint
from mfp.data.sources._inputs import (
    InputError,
    SkipReporting,
    check_on_error,
    check_skip_fraction,
    chunks,
    find_csv_folder,
    is_archive,
    select_neighbours,
    unpack_once,
)
from mfp.data.sources.av1_csv import Av1Sequence, fix_for, pyarrow_csv, read_sequence
from mfp.data.sources.base import SceneSource, Timing, file_list_fingerprint
from mfp.data.tracks import scenes_from_tracks

OFFICIAL_SPLITS = {"train": "train/data", "val": "val/data", "test": "test_obs/data"}
SPLITS_DIR = Path(__file__).with_name("splits")
READER_VERSION = 2  # 2: scenes carry heading-change manoeuvre labels (mfp.data.tracks)

__all__ = ["ArgoverseSource", "Av1Sequence", "read_sequence", "sequence_to_scene"]


def sequence_to_scene(seq: Av1Sequence, timing: Timing, labeled: bool, radius: float | None,
                      max_neighbors: int | None, min_target_hist: int,
                      heading_min_dist: float) -> Scene:
    """Cut one parsed sequence into the AGENT-centric scene (see the module docstring)."""
    t_h = timing.t_hist
    t_total = t_h + (timing.t_fut if labeled else 0)
    n_steps = len(seq.timestamps)
    if n_steps < t_h:
        raise InputError(seq.path, f"has {n_steps} distinct timestamps, fewer than the {t_h} observed "
                         "steps a sequence needs", fix_for(seq.path), field="TIMESTAMP")
    xy, valid = seq.grid(t_total)
    a = seq.agent
    observed = int(valid[a, :t_h].sum())
    if not valid[a, t_h - 1] or observed < min_target_hist:
        raise InputError(seq.path, f"the AGENT is observed at {observed} of the {t_h} history steps "
                         f"({'including' if valid[a, t_h - 1] else 'not at'} the current step); "
                         f"at least {min_target_hist} and the current step are needed",
                         fix_for(seq.path), field="TRACK_ID")
    if labeled and not valid[a, t_total - 1]:
        raise InputError(seq.path, f"the AGENT has no position at the last future step ({t_total} "
                         f"steps needed, the file has {n_steps}); a test file in a labelled split?",
                         "List unlabelled splits in data.source.unlabeled_splits; otherwise "
                         + fix_for(seq.path), field="TIMESTAMP")
    nb = select_neighbours(xy[:, t_h - 1], valid[:, t_h - 1], a, radius, max_neighbors)
    order = np.concatenate([[a], nb])
    return scenes_from_tracks(
        xy[order][None], valid[order][None], np.array([len(order)]), seq.track_type[order][None],
        t_hist=t_h, dt=timing.dt, scene_ids=[Path(seq.path).stem], has_future=labeled,
        heading_min_dist=heading_min_dist,
    )[0]


class ArgoverseSource(SkipReporting, SceneSource):
    """Argoverse 1 motion forecasting CSVs (see the module docstring for layouts and choices).

    Args:
        root: the data set folder, or a tar archive of it (unpacked once into `extract_dir`).
        splits: split -> folder under root (official layout); ignored when `split_file` is set.
        split_file: JSON `{split: [ids]}` for a flat folder of `<id>.csv`; a bare name resolves
            to `mfp/data/sources/splits/<name>.json`.
        unlabeled_splits: splits whose files have only the 20 observed steps (no futures).
        radius, max_neighbors: neighbour selection at the current step (None: no limit).
        min_target_hist: history steps the AGENT must be observed at.
        files_per_unit: files per work unit (the unit of parallel preprocessing).
        on_error: `raise` or `skip` malformed files (see `mfp.data.sources._inputs`).
        skip_report_dir: where `skip` records what it left out.
        max_skip_fraction: the largest share of a split's files `skip` may leave out.
        extract_dir: where an archive root is unpacked.
    """

    name = "argoverse"
    reader_version = READER_VERSION
    timing = Timing(dt=0.1, t_hist=20, t_fut=30)

    def __init__(self, root: str | os.PathLike | None = None, splits: dict | None = None,
                 split_file: str | None = None, unlabeled_splits=("test",),
                 radius: float | None = 50.0, max_neighbors: int | None = 64,
                 min_target_hist: int = 20, heading_min_dist: float = 0.5,
                 files_per_unit: int = 64, on_error: str = "raise",
                 skip_report_dir: str | None = None, extract_dir: str | None = None,
                 max_skip_fraction: float = 0.05):
        self.root = None if root is None else str(root)
        self.split_dirs = dict(OFFICIAL_SPLITS if splits is None else splits)
        self.split_file = split_file
        self.unlabeled = tuple(unlabeled_splits or ())
        self.radius = None if radius is None else float(radius)
        self.max_neighbors = None if max_neighbors is None else int(max_neighbors)
        self.min_target_hist = int(min_target_hist)
        self.heading_min_dist = float(heading_min_dist)
        self.files_per_unit = int(files_per_unit)
        self.on_error = check_on_error(on_error)
        self.skip_report_dir = skip_report_dir
        self.max_skip_fraction = check_skip_fraction(max_skip_fraction)
        self.extract_dir = extract_dir
        if not 1 <= self.min_target_hist <= self.timing.t_hist:
            raise ValueError(f"min_target_hist must be within 1..{self.timing.t_hist}")
        self._files: dict[str, list[Path]] = {}
        self._data_root: Path | None = None

    # The file lists stay in the parent: workers get them through their units.
    def __getstate__(self):
        state = dict(self.__dict__)
        state["_files"] = {}
        return state

    # ----------------------------------------------------------------------------- layout
    def _root(self) -> Path:
        if self._data_root is not None:
            return self._data_root
        if self.root is None:
            raise FileNotFoundError(
                "data.root is not set: point it at the Argoverse 1 forecasting folder (the official "
                "layout root/{train,val,test_obs}/data/*.csv, or a flat folder of CSVs with "
                "data.source.split_file) or at a .tar.xz of it, e.g. data.root=/data/argoverse1")
        root = Path(self.root).expanduser()
        if is_archive(root):
            root = unpack_once(root, self.extract_dir, "data.source.extract_dir")
        elif not root.is_dir():
            raise FileNotFoundError(
                f"data.root={self.root} does not exist: set data.root to the Argoverse 1 forecasting "
                "folder (root/{train,val,test_obs}/data/*.csv, or a flat folder of CSVs with "
                "data.source.split_file) or to a .tar.xz of it")
        self._data_root = root
        return root

    def _split_ids(self) -> dict[str, list[str]]:
        path = Path(self.split_file)
        if not path.suffix and path.parent == Path("."):
            path = SPLITS_DIR / f"{self.split_file}.json"
        try:
            table = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise FileNotFoundError(f"data.source.split_file={self.split_file} cannot be read as a "
                                    f"JSON {{split: [ids]}} file ({err})") from err
        return {k: [str(v) for v in ids] for k, ids in table.items()}

    @property
    def configs(self) -> dict[str, str]:
        """The splits this source defines (the data module serves only these)."""
        if self.split_file is not None:
            return {k: "split_file" for k in self._split_ids()}
        return dict(self.split_dirs)

    def split_files(self, split: str) -> list[Path]:
        if split in self._files:
            return self._files[split]
        root = self._root()
        if self.split_file is not None:
            ids = self._split_ids()
            if split not in ids:
                raise KeyError(f"split {split!r} is not in data.source.split_file={self.split_file} "
                               f"(it has {sorted(ids)})")
            folder = find_csv_folder(root)
            if folder is None:
                raise FileNotFoundError(f"data.root={self.root} holds no CSV files (looked in root, "
                                        "root/data and root/*/data): set data.root to the folder of "
                                        "<id>.csv files that data.source.split_file lists")
            files = [folder / f"{i}.csv" for i in ids[split]]
            missing = [f for f in files if not f.is_file()]
            if missing:
                raise FileNotFoundError(
                    f"{len(missing)} of the {len(files)} files of split {split!r} listed in "
                    f"{self.split_file} are missing from {folder} (first: {missing[0].name}): "
                    "data.root points at a different copy, or the split file belongs to another set")
        else:
            if split not in self.split_dirs:
                raise KeyError(f"Argoverse split {split!r} is not configured; data.source.splits has "
                               f"{sorted(self.split_dirs)}")
            folder = root / self.split_dirs[split]
            files = sorted(folder.glob("*.csv")) if folder.is_dir() else []
            if not files:
                raise FileNotFoundError(
                    f"no CSV files in {folder} for split {split!r}: data.root={self.root} should "
                    "have the official layout root/{train,val,test_obs}/data/*.csv (set "
                    "data.source.splits to other folders, or data.source.split_file for a flat "
                    "folder of CSVs)")
            # numeric ids sort numerically, so work units follow the official numbering
            files.sort(key=lambda p: (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.stem))
        self._files[split] = files
        return files

    def input_root(self) -> Path:
        return self._root()  # the unpacked folder when data.root is an archive

    def input_count(self, split: str) -> int:
        return len(self.split_files(split))

    # ----------------------------------------------------------------------------- SceneSource
    def has_future(self, split: str) -> bool:
        return split not in self.unlabeled

    def work_units(self, split: str) -> list[tuple[str, tuple[str, ...]]]:
        files = self.split_files(split)
        pyarrow_csv()  # import pyarrow here, in the parent: forked workers inherit it (~0.2 s each)
        self._start_report(split)
        by_dir: dict[str, list[str]] = {}
        for f in files:
            by_dir.setdefault(str(f.parent), []).append(f.name)
        return [(d, names) for d, all_names in by_dir.items()
                for names in chunks(all_names, self.files_per_unit)]

    def load_unit(self, split: str, unit) -> list[Scene]:
        folder, names = unit
        labeled = self.has_future(split)
        rec = self._recorder(split)
        scenes: list[Scene] = []
        for name in names:
            path = os.path.join(folder, name)
            scenes.extend(rec.run(path, lambda p=path: [sequence_to_scene(
                read_sequence(p), self.timing, labeled, self.radius, self.max_neighbors,
                self.min_target_hist, self.heading_min_dist)]))
        rec.flush(f"{folder}/{names[0]}")
        return scenes

    def fingerprint(self, split: str) -> dict:
        return {
            "source": self.name, "reader_version": READER_VERSION, "split": split,
            "labeled": self.has_future(split), "radius": self.radius,
            "max_neighbors": self.max_neighbors, "min_target_hist": self.min_target_hist,
            **heading_fingerprint(self.heading_min_dist), "on_error": self.on_error,
            "files_per_unit": self.files_per_unit,
            "timing": [self.timing.dt, self.timing.t_hist, self.timing.t_fut],
            "files": file_list_fingerprint(self.split_files(split), self._root()),
        }
