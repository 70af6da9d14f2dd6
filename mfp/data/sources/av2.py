"""Argoverse 2 motion forecasting: scenario parquet files -> focal-track-centric scenes.

One parquet per scenario (`root/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet`),
read with pyarrow; 110 timesteps at 10 Hz, 50 observed + 60 future (test scenarios have only the
50 observed). The focal track is the target.

Choices the format leaves open and how we resolved them:
- Time grid: the `timestep` column (0..109) is the step index; rows at or beyond 50 + 60 are
  ignored, and in unlabelled splits everything from step 50 on is.
- Neighbours: as for Argoverse 1, tracks observed at the current step (49) within `radius` of
  the target, nearest first, at most `max_neighbors`; the track "AV" is the "ego". Classes:
  vehicle/bus -> vehicle, pedestrian -> pedestrian, cyclist/motorcyclist/riderless_bicycle ->
  cyclist, static/background/construction/unknown -> other.
- Heading: estimated from motion like every source; a stationary focal track falls back to the
  scenario's own `heading` at the current step (AV2 supplies yaw).
- Scene id: `<scenario_id>/<focal_track_id>`, the two keys an AV2 submission is indexed by.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from mfp.data.batch import AGENT_TYPES, Scene
from mfp.data.frames import heading_fingerprint
from mfp.data.sources._inputs import (
    InputError,
    SkipReporting,
    check_coordinates,
    check_on_error,
    check_skip_fraction,
    chunks,
    select_neighbours,
)
from mfp.data.sources.base import SceneSource, Timing, file_list_fingerprint
from mfp.data.tracks import scenes_from_tracks

COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading",
           "scenario_id", "focal_track_id")
_T = {name: i for i, name in enumerate(AGENT_TYPES)}
TYPE_MAP = {"vehicle": _T["vehicle"], "bus": _T["vehicle"], "pedestrian": _T["pedestrian"],
            "cyclist": _T["cyclist"], "motorcyclist": _T["cyclist"],
            "riderless_bicycle": _T["cyclist"]}
AV_TRACK = "AV"
READER_VERSION = 2  # 2: scenes carry heading-change manoeuvre labels (mfp.data.tracks)


def _is_number(t) -> bool:
    import pyarrow as pa  # loaded by the AV2 reader only: a slow import for the other sources

    return pa.types.is_floating(t) or pa.types.is_integer(t)


def _fix(path) -> str:
    return (f"Fix or remove {Path(path).name}, or set data.source.on_error=skip to leave such files "
            "out (they are listed in the skip report)")


def read_scenario(path: str | os.PathLike, timing: Timing, labeled: bool, radius: float | None,
                  max_neighbors: int | None, heading_min_dist: float = 0.5) -> Scene:
    """One scenario parquet -> the focal track's scene; `InputError` on bad input."""
    import pyarrow as pa  # loaded by the AV2 reader only (see _is_number)
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    path = str(path)
    try:
        schema = pq.read_schema(path)
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, f"is not a readable parquet file ({err})", _fix(path)) from err
    for name in COLUMNS:
        if name not in schema.names:
            raise InputError(path, "is missing", f"An AV2 scenario parquet has the columns "
                             f"{', '.join(COLUMNS)} (and more); is data.root pointing at Argoverse 2 "
                             "motion forecasting data?", field=name)
    kinds = {"timestep": pa.types.is_integer, "position_x": _is_number,
             "position_y": _is_number, "heading": _is_number}
    for name, ok in kinds.items():
        if not ok(schema.field(name).type):
            raise InputError(path, f"has type {schema.field(name).type}, expected a number",
                             _fix(path), field=name)
    try:
        table = pq.read_table(path, columns=list(COLUMNS))
    except (OSError, pa.ArrowException) as err:  # a footer that reads but a damaged body
        raise InputError(path, f"is not a readable parquet file ({err})", _fix(path)) from err
    if table.num_rows == 0:
        raise InputError(path, "has no rows", _fix(path))
    for name in ("timestep", "position_x", "position_y", "track_id"):
        if table.column(name).null_count:
            row = int(np.flatnonzero(table.column(name).is_null().to_numpy(zero_copy_only=False))[0])
            raise InputError(path, f"is null in row {row}", _fix(path), field=name)
    t_h = timing.t_hist
    t_total = t_h + (timing.t_fut if labeled else 0)
    step = table.column("timestep").to_numpy().astype(np.int64)
    xy = np.stack([table.column("position_x").to_numpy(), table.column("position_y").to_numpy()], -1)
    bad = ~np.isfinite(xy).all(-1)
    if bad.any():
        raise InputError(path, f"is not finite in row {int(np.flatnonzero(bad)[0])}", _fix(path),
                         field="position_x/position_y")
    check_coordinates(path, xy, ("position_x", "position_y"), _fix(path), row_of=lambda r: r)
    if (step < 0).any():
        raise InputError(path, f"is negative in row {int(np.flatnonzero(step < 0)[0])}", _fix(path),
                         field="timestep")
    enc = pc.dictionary_encode(table.column("track_id")).combine_chunks()
    track = enc.indices.to_numpy().astype(np.int64)
    names = enc.dictionary.to_pylist()
    n = len(names)
    # duplicates by sorting, not bincount: a timestep of 10**15 must not allocate petabytes
    key = np.stack([track, step], -1)
    order = np.lexsort((step, track))
    dup = np.flatnonzero((key[order][1:] == key[order][:-1]).all(-1))
    if len(dup):
        r = int(order[dup[0] + 1])
        raise InputError(path, f"repeats timestep {int(step[r])} for track {names[track[r]]!r} "
                         f"(row {r})", _fix(path), field="timestep")
    focal_ids = pc.unique(table.column("focal_track_id")).to_pylist()
    if len(focal_ids) != 1 or focal_ids[0] not in names:
        raise InputError(path, f"names {focal_ids} as focal track; expected one track id that has "
                         "rows", _fix(path), field="focal_track_id")
    focal = names.index(focal_ids[0])
    types = table.column("object_type").to_pylist()
    track_type = np.zeros(n, np.int64)
    track_type[track] = [TYPE_MAP.get(t, _T["other"]) for t in types]
    if AV_TRACK in names:
        track_type[names.index(AV_TRACK)] = _T["ego"]
    keep = step < t_total
    pos = np.zeros((n, t_total, 2))
    valid = np.zeros((n, t_total), bool)
    pos[track[keep], step[keep]] = xy[keep]
    valid[track[keep], step[keep]] = True
    if not valid[focal, t_h - 1]:
        raise InputError(path, f"the focal track {focal_ids[0]!r} has no row at the current timestep "
                         f"{t_h - 1}", _fix(path), field="timestep")
    if labeled and not valid[focal, t_total - 1]:
        raise InputError(path, f"the focal track has no row at the last future timestep "
                         f"{t_total - 1}; a test scenario in a labelled split?",
                         "List unlabelled splits in data.source.unlabeled_splits; otherwise "
                         + _fix(path), field="timestep")
    cur = np.flatnonzero((track == focal) & (step == t_h - 1))[0]
    fallback = table.column("heading")[int(cur)].as_py()
    fallback = float(fallback) if fallback is not None else math.nan
    nb = select_neighbours(pos[:, t_h - 1], valid[:, t_h - 1], focal, radius, max_neighbors)
    order = np.concatenate([[focal], nb])
    scenario = table.column("scenario_id")[0].as_py()
    return scenes_from_tracks(
        pos[order][None], valid[order][None], np.array([len(order)]), track_type[order][None],
        t_hist=t_h, dt=timing.dt, scene_ids=[f"{scenario}/{focal_ids[0]}"], has_future=labeled,
        heading_min_dist=heading_min_dist,
        heading_fallback=fallback if np.isfinite(fallback) else 0.0,
    )[0]


class Av2Source(SkipReporting, SceneSource):
    """Argoverse 2 motion forecasting scenarios.

    Args:
        root: the data set folder (`root/<split>/<scenario_id>/scenario_*.parquet`).
        splits: split -> folder under root; every `scenario_*.parquet` below it is one scene.
        unlabeled_splits: splits with only the observed steps (the official test).
        radius, max_neighbors: neighbour selection at the current step (None: no limit).
        files_per_unit, on_error, skip_report_dir, max_skip_fraction: as for `ArgoverseSource`.
    """

    name = "av2"
    reader_version = READER_VERSION
    timing = Timing(dt=0.1, t_hist=50, t_fut=60)

    def __init__(self, root: str | os.PathLike | None = None, splits: dict | None = None,
                 unlabeled_splits=("test",), radius: float | None = 50.0,
                 max_neighbors: int | None = 64, heading_min_dist: float = 0.5,
                 files_per_unit: int = 64, on_error: str = "raise",
                 skip_report_dir: str | None = None, max_skip_fraction: float = 0.05):
        self.root = None if root is None else str(root)
        self.split_dirs = dict(splits or {"train": "train", "val": "val", "test": "test"})
        self.unlabeled = tuple(unlabeled_splits or ())
        self.radius = None if radius is None else float(radius)
        self.max_neighbors = None if max_neighbors is None else int(max_neighbors)
        self.heading_min_dist = float(heading_min_dist)
        self.files_per_unit = int(files_per_unit)
        self.on_error = check_on_error(on_error)
        self.skip_report_dir = skip_report_dir
        self.max_skip_fraction = check_skip_fraction(max_skip_fraction)
        self._files: dict[str, list[Path]] = {}

    def __getstate__(self):
        return {**self.__dict__, "_files": {}}

    @property
    def configs(self) -> dict[str, str]:
        return dict(self.split_dirs)

    def split_files(self, split: str) -> list[Path]:
        if split in self._files:
            return self._files[split]
        layout = ("root/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet")
        if self.root is None:
            raise FileNotFoundError(f"data.root is not set: point it at the Argoverse 2 motion "
                                    f"forecasting folder ({layout}), e.g. data.root=/data/av2")
        if split not in self.split_dirs:
            raise KeyError(f"AV2 split {split!r} is not configured; data.source.splits has "
                           f"{sorted(self.split_dirs)}")
        folder = Path(self.root).expanduser() / self.split_dirs[split]
        files = sorted(folder.rglob("scenario_*.parquet")) if folder.is_dir() else []
        if not files:
            raise FileNotFoundError(f"no scenario_*.parquet files under {folder} for split {split!r}: "
                                    f"data.root={self.root} should have the layout {layout} (or set "
                                    "data.source.splits to the folders you have)")
        self._files[split] = files
        return files

    def input_count(self, split: str) -> int:
        return len(self.split_files(split))

    def has_future(self, split: str) -> bool:
        return split not in self.unlabeled

    def work_units(self, split: str) -> list[tuple[str, ...]]:
        files = [str(f) for f in self.split_files(split)]
        self._start_report(split)
        return chunks(files, self.files_per_unit)

    def load_unit(self, split: str, unit) -> list[Scene]:
        labeled = self.has_future(split)
        rec = self._recorder(split)
        scenes: list[Scene] = []
        for path in unit:
            scenes.extend(rec.run(path, lambda p=path: [read_scenario(
                p, self.timing, labeled, self.radius, self.max_neighbors, self.heading_min_dist)]))
        rec.flush(unit[0])
        return scenes

    def fingerprint(self, split: str) -> dict:
        return {
            "source": self.name, "reader_version": READER_VERSION, "split": split,
            "labeled": self.has_future(split), "radius": self.radius,
            "max_neighbors": self.max_neighbors, **heading_fingerprint(self.heading_min_dist),
            "on_error": self.on_error, "files_per_unit": self.files_per_unit,
            "timing": [self.timing.dt, self.timing.t_hist, self.timing.t_fut],
            "files": file_list_fingerprint(self.split_files(split), self.input_root()),
        }
