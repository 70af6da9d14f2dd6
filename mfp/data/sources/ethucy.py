"""ETH/UCY pedestrians: the Social-GAN leave-one-out splits -> one scene per target pedestrian.

`root/<fold>/{train,val,test}/*.txt`, tab-separated `frame ped_id x y` (metres), frames 10
apart = 0.4 s (2.5 Hz). Folds: eth, hotel, univ, zara1, zara2 (`data.fold`); each holds the
test scene(s) of its name and the train/val files of the others.

Windows follow Social-GAN's `TrajectoryDataset` (the protocol the literature reports ADE/FDE
best-of-20 on): a window is 20 consecutive *distinct frames of the file* (8 observed + 12
future, stride 1), so recording gaps are bridged by order, not by frame arithmetic; a pedestrian
present at all 20 frames is "considered"; a window counts when it has more than `min_ped` = 1
considered pedestrians (Social-GAN's default), and then every considered pedestrian is a target
scene. Its neighbours are every other pedestrian observed at the current (8th) frame, nearest
first (optionally limited by `radius` / `max_neighbors`), with their partial tracks masked; Social-GAN
keeps only full-window pedestrians, but they are only inputs here, so partial ones add context
without changing the set of targets or the metric.

Heading: from motion with `heading_min_dist` = 0.2 m (a pedestrian walks ~0.5 m per 0.4 s step;
0.5 m would leave slow walkers on the fallback heading 0).

Scene id: `<file stem>/<current frame>/<ped id>`.
"""

from __future__ import annotations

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
)
from mfp.data.sources.base import SceneSource, Timing, file_list_fingerprint
from mfp.data.tracks import scenes_from_tracks

FOLDS = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
_PED = AGENT_TYPES.index("pedestrian")
READER_VERSION = 2  # 2: scenes carry heading-change manoeuvre labels (mfp.data.tracks)


def _fix(path) -> str:
    return (f"Fix or remove {Path(path).name}, or set data.source.on_error=skip to leave such files "
            "out (they are listed in the skip report)")


def read_tracks(path: str | os.PathLike):
    """One file -> (frames [F], ped_ids [P], xy [P, F, 2], present [P, F]); `InputError` if bad."""
    path = str(path)
    try:
        if not Path(path).read_bytes().strip():
            raise InputError(path, "is empty", _fix(path))
        raw = np.loadtxt(path, ndmin=2)
    except (ValueError, UnicodeError) as err:  # loadtxt names the line: keep its words
        raise InputError(path, f"has a row that is not 4 numbers ({err})", _fix(path)) from err
    except OSError as err:
        raise InputError(path, f"cannot be read ({err})", "Check data.root and data.fold") from err
    if raw.size == 0:
        raise InputError(path, "is empty", _fix(path))
    if raw.shape[1] != 4:
        raise InputError(path, f"has {raw.shape[1]} columns, expected 4 (frame, ped_id, x, y; "
                         "tab-separated)", _fix(path))
    bad = ~np.isfinite(raw).all(1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        col = ("frame", "ped_id", "x", "y")[int(np.flatnonzero(~np.isfinite(raw[r]))[0])]
        raise InputError(path, f"holds {raw[r].tolist()}", _fix(path), row=r + 1, field=col)
    check_coordinates(path, raw[:, 2:4], ("x", "y"), _fix(path))
    frames, f_idx = np.unique(raw[:, 0], return_inverse=True)
    peds, p_idx = np.unique(raw[:, 1], return_inverse=True)
    key = p_idx * len(frames) + f_idx
    if np.bincount(key).max() > 1:
        order = np.argsort(key, kind="stable")
        r = int(order[np.flatnonzero(key[order][1:] == key[order][:-1])[0] + 1])
        raise InputError(path, f"repeats frame {raw[r, 0]:g} for pedestrian {raw[r, 1]:g}",
                         _fix(path), row=r + 1, field="frame")
    xy = np.zeros((len(peds), len(frames), 2))
    present = np.zeros((len(peds), len(frames)), bool)
    xy[p_idx, f_idx] = raw[:, 2:4]
    present[p_idx, f_idx] = True
    return frames, peds, xy, present


def _ped_name(pid: float) -> str:
    return str(int(pid)) if float(pid).is_integer() else f"{pid:g}"


def window_scenes(path: str, tracks, windows: range, timing: Timing, min_ped: int,
                  radius: float | None, max_neighbors: int | None,
                  heading_min_dist: float) -> list[Scene]:
    """The target scenes of the given window starts (see the module docstring)."""
    frames, peds, xy, present = tracks
    t_h, seq = timing.t_hist, timing.t_hist + timing.t_fut
    stem = Path(path).stem
    scenes: list[Scene] = []
    for w in windows:
        if w + seq > len(frames):  # a file shorter than one window (or a planned window past
            continue               # its end, when a malformed first column misled the plan)
        win = present[:, w:w + seq]
        full = np.flatnonzero(win.all(1))
        if len(full) <= min_ped:
            continue
        cur = w + t_h - 1
        here = np.flatnonzero(present[:, cur])
        pos = xy[here, cur]
        rows = []
        for t in full:
            d = np.hypot(*(pos - xy[t, cur]).T)
            keep = here != t
            if radius is not None:
                keep &= d <= radius
            nb = here[keep][np.argsort(d[keep], kind="stable")]
            rows.append(np.concatenate([[t], nb if max_neighbors is None else nb[:max_neighbors]]))
        a = max(len(r) for r in rows)
        idx = np.zeros((len(rows), a), np.int64)
        n = np.array([len(r) for r in rows])
        for i, r in enumerate(rows):
            idx[i, :len(r)] = r
        real = np.arange(a)[None] < n[:, None]
        win_xy = xy[idx, w:w + seq] * real[..., None, None]
        win_valid = present[idx, w:w + seq] & real[..., None]
        ids = [f"{stem}/{frames[cur]:g}/{_ped_name(peds[t])}" for t in full]
        scenes.extend(scenes_from_tracks(
            win_xy, win_valid, n, np.full((len(rows), a), _PED), t_hist=t_h, dt=timing.dt,
            scene_ids=ids, heading_min_dist=heading_min_dist))
    return scenes


class EthUcySource(SkipReporting, SceneSource):
    """ETH/UCY leave-one-out folds (Social-GAN splits).

    Args:
        root: the folder holding `<fold>/{train,val,test}/*.txt`.
        fold: which scene is held out for test: eth, hotel, univ, zara1 or zara2.
        min_ped: a window counts only with more than this many full-window pedestrians.
        radius, max_neighbors: neighbour selection at the current frame (None: no limit).
        windows_per_unit: window starts per work unit (a file is split into several units).
        on_error, skip_report_dir, max_skip_fraction: as for `ArgoverseSource` (a skipped file
            skips all its units and counts once).
    """

    name = "ethucy"
    target_type = "pedestrian"
    reader_version = READER_VERSION
    timing = Timing(dt=0.4, t_hist=8, t_fut=12)

    def __init__(self, root: str | os.PathLike | None = None, fold: str = "eth", min_ped: int = 1,
                 radius: float | None = None, max_neighbors: int | None = 64,
                 heading_min_dist: float = 0.2, windows_per_unit: int = 256,
                 on_error: str = "raise", skip_report_dir: str | None = None,
                 max_skip_fraction: float = 0.05):
        if fold not in FOLDS:
            raise ValueError(f"data.fold={fold!r} is not an ETH/UCY fold; use one of {FOLDS}")
        self.root = None if root is None else str(root)
        self.fold = fold
        self.min_ped = int(min_ped)
        self.radius = None if radius is None else float(radius)
        self.max_neighbors = None if max_neighbors is None else int(max_neighbors)
        self.heading_min_dist = float(heading_min_dist)
        self.windows_per_unit = int(windows_per_unit)
        self.on_error = check_on_error(on_error)
        self.skip_report_dir = skip_report_dir
        self.max_skip_fraction = check_skip_fraction(max_skip_fraction)
        self.name = f"ethucy_{fold}"  # caches of different folds sit side by side

    @property
    def configs(self) -> dict[str, str]:
        return {s: f"{self.fold}/{s}" for s in SPLITS}

    def split_files(self, split: str) -> list[Path]:
        layout = "root/{eth,hotel,univ,zara1,zara2}/{train,val,test}/*.txt"
        if self.root is None:
            raise FileNotFoundError(f"data.root is not set: point it at the ETH/UCY Social-GAN splits "
                                    f"({layout}), e.g. data.root=/data/eth_ucy_sgan_splits")
        if split not in SPLITS:
            raise KeyError(f"ETH/UCY has the splits {SPLITS}, not {split!r}")
        folder = Path(self.root).expanduser() / self.fold / split
        files = sorted(folder.glob("*.txt")) if folder.is_dir() else []
        if not files:
            raise FileNotFoundError(f"no .txt files in {folder}: data.root={self.root} should hold "
                                    f"the Social-GAN folds ({layout}); data.fold={self.fold}")
        return files

    def input_count(self, split: str) -> int:
        return len(self.split_files(split))

    def work_units(self, split: str) -> list[tuple[str, int, int]]:
        self._start_report(split)
        units = []
        for f in self.split_files(split):
            n_frames = _count_frames(f)
            n_windows = max(n_frames - self.timing.t_hist - self.timing.t_fut + 1, 1)
            units += [(str(f), w, min(w + self.windows_per_unit, n_windows))
                      for w in range(0, n_windows, self.windows_per_unit)]
        return units

    def load_unit(self, split: str, unit) -> list[Scene]:
        path, w0, w1 = unit
        rec = self._recorder(split)

        def read() -> list[Scene]:
            return window_scenes(path, read_tracks(path), range(w0, w1), self.timing, self.min_ped,
                                 self.radius, self.max_neighbors, self.heading_min_dist)

        scenes = rec.run(path, read)
        if w0 == 0:  # one report per file, from its first unit
            rec.flush(path)
        return scenes

    def fingerprint(self, split: str) -> dict:
        return {
            "source": self.name, "reader_version": READER_VERSION, "split": split, "fold": self.fold,
            "min_ped": self.min_ped, "radius": self.radius, "max_neighbors": self.max_neighbors,
            **heading_fingerprint(self.heading_min_dist), "windows_per_unit": self.windows_per_unit,
            "on_error": self.on_error, "timing": [self.timing.dt, self.timing.t_hist, self.timing.t_fut],
            "files": file_list_fingerprint(self.split_files(split), self.input_root()),
        }


def _count_frames(path: Path) -> int:
    """Distinct frames of a file, read cheaply (the first column only) to plan work units."""
    try:
        with open(path, "rb") as f:
            first = [line.split(None, 1)[0] for line in f if line.strip()]
    except OSError as err:
        raise InputError(path, f"cannot be read ({err})", "Check data.root and data.fold") from err
    try:
        return len(set(map(float, first)))
    except ValueError:  # malformed: plan by line count; load_unit raises or skips with the line
        return len(first)
