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
- Parsing avoids pandas: pyarrow's CSV reader parses the body (`_arrow_parse`, ~1.7x faster than
  the tokeniser below) and returns only files it can vouch for. Any other file goes to the
  reference parse: split into tokens with bytes operations, numeric columns converted with `float`
  in one pass (~4x faster than pandas per file); only when that fails does a row-by-row pass run,
  to name the offending line and column. Both give the same values bit for bit.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mfp.data.batch import AGENT_TYPES, Scene
from mfp.data.sources._inputs import (
    MAX_ABS_COORD,
    InputError,
    SkipReporting,
    check_coordinates,
    check_on_error,
    check_skip_fraction,
    chunks,
    find_csv_folder,
    is_archive,
    select_neighbours,
    unpack_once,
)
from mfp.data.sources.base import SceneSource, Timing, file_list_fingerprint
from mfp.data.tracks import scenes_from_tracks

REQUIRED_COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y")
OBJECT_TYPES = {b"AV": AGENT_TYPES.index("ego"), b"AGENT": AGENT_TYPES.index("vehicle"),
                b"OTHERS": AGENT_TYPES.index("other")}
OFFICIAL_SPLITS = {"train": "train/data", "val": "val/data", "test": "test_obs/data"}
SPLITS_DIR = Path(__file__).with_name("splits")
READER_VERSION = 2  # 2: scenes carry heading-change manoeuvre labels (mfp.data.tracks)
_AGENT = b"AGENT"


@dataclass
class Av1Sequence:
    """One parsed CSV: rows in file order, tracks and steps as integer codes."""

    path: str
    timestamps: np.ndarray  # [T] distinct timestamps, sorted
    step: np.ndarray  # [R] index into timestamps
    track: np.ndarray  # [R] track code
    track_ids: list[bytes]  # [N] TRACK_ID per code
    track_type: np.ndarray  # [N] index into AGENT_TYPES
    agent: int  # code of the AGENT track
    xy: np.ndarray  # [R, 2] float64 city frame

    def grid(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Tracks on the time grid: positions [N, steps, 2] (zero where unobserved) and the
        observed mask [N, steps]; rows are track codes, steps past `steps` are dropped."""
        n = len(self.track_ids)
        xy = np.zeros((n * steps, 2))  # the [n, steps] grid, flat: one scatter instead of two
        valid = np.zeros(n * steps, bool)
        at = self.track * steps + self.step
        keep = self.step < steps
        if keep.all():
            xy[at] = self.xy
        else:
            at = at[keep]
            xy[at] = self.xy[keep]
        valid[at] = True
        return xy.reshape(n, steps, 2), valid.reshape(n, steps)


def _fix_for(path) -> str:
    return (f"Fix or remove {Path(path).name}, or set data.source.on_error=skip to leave such files "
            "out (they are listed in the skip report)")


def _slow_scan(path: str, lines: list[bytes], header: list[str], cols: dict[str, int]) -> InputError:
    """Row-by-row pass used only when the fast parse failed: the error naming line and column."""
    ncol = len(header)
    reader = csv.reader(line.decode("utf-8", "replace") for line in lines)
    for i, row in enumerate(reader):
        line = i + 2  # 1-based, after the header
        if len(row) != ncol:
            return InputError(path, f"has {len(row)} fields, the header has {ncol} "
                              f"({','.join(header)})", _fix_for(path), row=line)
        for name in ("TIMESTAMP", "X", "Y"):
            value = row[cols[name]]
            try:
                number = float(value)
            except ValueError:
                return InputError(path, f"holds {value!r}, not a number", _fix_for(path), row=line,
                                  field=name)
            if not math.isfinite(number):
                return InputError(path, f"holds {value!r}", _fix_for(path), row=line, field=name)
        if row[cols["OBJECT_TYPE"]].encode() not in OBJECT_TYPES:
            return InputError(path, f"holds {row[cols['OBJECT_TYPE']]!r}, expected one of AV, AGENT, "
                              "OTHERS", _fix_for(path), row=line, field="OBJECT_TYPE")
    return InputError(path, "could not be parsed", _fix_for(path))


def read_sequence(path: str | os.PathLike, fast: bool = True) -> Av1Sequence:
    """Parse one Argoverse 1 CSV; raise `InputError` naming the line and column on bad input.

    The body is parsed by pyarrow's CSV reader (`_arrow_parse`, ~1.7x faster); wherever that
    cannot vouch for the file, and always with `fast=False`, the pure-Python tokeniser
    (`_token_parse`, the reference) gives the result or the error.
    """
    path = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot be read ({err.strerror})",
                         "Check data.root and the split file") from err
    if b"\r" in data:
        data = data.replace(b"\r", b"")
    end = data.find(b"\n")
    header_line = data if end < 0 else data[:end]
    if not header_line.strip():
        raise InputError(path, "is empty (no header)", _fix_for(path))
    header = [h.strip() for h in header_line.decode("utf-8", "replace").split(",")]
    cols = {name: i for i, name in enumerate(header)}
    for name in REQUIRED_COLUMNS:
        if name not in cols:
            raise InputError(path, f"is missing from the header {','.join(header)}",
                             f"An Argoverse 1 CSV needs the columns {','.join(REQUIRED_COLUMNS)}; "
                             "is data.root pointing at Argoverse 1 (not Argoverse 2) data? "
                             + _fix_for(path), field=name)
    body = b"" if end < 0 else data[end + 1:]
    if fast:
        seq = _arrow_parse(path, body, header)
        if seq is not None:
            return seq
    return _token_parse(path, body, header, cols)


def _arrow():
    """(pyarrow, pyarrow.csv, ReadOptions per header, ParseOptions, ConvertOptions), made on first
    use; None when pyarrow is unusable (then every file takes the tokeniser)."""
    global _ARROW
    if _ARROW is None:
        try:
            import pyarrow as pa
            import pyarrow.csv as pacsv

            codes = pa.dictionary(pa.int32(), pa.binary())  # raw bytes, as the tokeniser sees them
            _ARROW = (pa, pacsv, {}, pacsv.ParseOptions(
                quote_char=False, escape_char=False, ignore_empty_lines=False,
                newlines_in_values=False), pacsv.ConvertOptions(
                column_types={"TIMESTAMP": codes, "TRACK_ID": codes, "OBJECT_TYPE": codes,
                              "X": pa.float64(), "Y": pa.float64()},
                include_columns=list(REQUIRED_COLUMNS), null_values=[], true_values=[],
                false_values=[], strings_can_be_null=False, quoted_strings_can_be_null=False))
        except Exception:  # noqa: BLE001 - no (working) pyarrow: the tokeniser does it all
            _ARROW = False
    return _ARROW or None


_ARROW = None
_ARROW_BLOCK = 1 << 23  # one block, so one chunk per column, for any real file (~90 KB)


def _values(array, dtype) -> np.ndarray:
    """A null-free primitive pyarrow array as a read-only numpy view (`Array.to_numpy` would
    import pandas, ~0.3 s in every worker)."""
    dtype = np.dtype(dtype)
    return np.frombuffer(array.buffers()[1], dtype, len(array), array.offset * dtype.itemsize)


def _arrow_parse(path: str, body: bytes, header: list[str]) -> Av1Sequence | None:
    """The body parsed by pyarrow's CSV reader, or None where `_token_parse` must decide.

    Returns a sequence only for a file the tokeniser accepts, with the same values bit for bit
    (tests/data/sources/test_argoverse.py compares the two): every line has exactly the header's
    fields (quotes are plain characters, as for the tokeniser; an empty line fails on X), X/Y
    parse (pyarrow accepts a subset of what `float` does, to the same double; TIMESTAMP's ~50
    distinct strings go through `float` itself) and are finite and in range, the types are
    AV/AGENT/OTHERS and constant per track, one track is the AGENT, and no (track, timestamp)
    repeats. Anything else, any pyarrow error included, returns None and the tokeniser raises the
    usual `InputError` naming line and column (bad files are rare: parsing them twice is free).
    `open_csv`, not `read_csv`: the latter starts a thread per call, which costs ~1/3 more here.
    """
    arrow = _arrow()
    if (arrow is None or not body or len(body) >= _ARROW_BLOCK or len(set(header)) != len(header)
            or body.startswith(b"\xef\xbb\xbf")):  # pyarrow would drop a BOM the tokeniser keeps
        return None
    pa, pacsv, read_options, parse, convert = arrow
    key = tuple(header)
    if key not in read_options:
        if len(read_options) > 64:
            read_options.clear()
        read_options[key] = pacsv.ReadOptions(use_threads=False, column_names=header,
                                              block_size=_ARROW_BLOCK)
    try:
        table = pacsv.open_csv(pa.BufferReader(body), read_options=read_options[key],
                               parse_options=parse, convert_options=convert).read_all()
    except Exception:  # noqa: BLE001 - ArrowInvalid and the like: the tokeniser names the problem
        return None
    rows = table.num_rows
    columns = {}
    for name in REQUIRED_COLUMNS:
        column = table.column(name)
        if column.num_chunks != 1 or column.null_count:
            return None
        columns[name] = column.chunk(0)
    if rows == 0:
        return None
    stamps, types, ids = columns["TIMESTAMP"], columns["OBJECT_TYPE"], columns["TRACK_ID"]
    try:
        ts = np.array(list(map(float, stamps.dictionary.to_pylist())))  # by first appearance
        lut = np.array([OBJECT_TYPES[t] for t in types.dictionary.to_pylist()], np.int64)
    except (ValueError, KeyError):
        return None
    xy = np.concatenate([_values(columns["X"], np.float64),
                         _values(columns["Y"], np.float64)]).reshape(2, rows).T
    if not (np.isfinite(ts).all() and np.isfinite(xy).all()
            and (np.abs(xy) <= MAX_ABS_COORD).all()):
        return None
    codes = lut[_values(types.indices, np.int32)]
    track = _values(ids.indices, np.int32).astype(np.int64)  # codes by first appearance
    track_ids = ids.dictionary.to_pylist()
    track_type = np.empty(len(track_ids), np.int64)
    track_type[track] = codes
    if (track_type[track] != codes).any():
        return None
    agents = np.flatnonzero(track_type == OBJECT_TYPES[_AGENT])
    if len(agents) != 1:
        return None
    timestamps, rank = np.unique(ts, return_inverse=True)  # equal values spelt differently merge
    step = rank[_values(stamps.indices, np.int32)]
    if np.bincount(track * len(timestamps) + step).max() > 1:
        return None
    return Av1Sequence(path=path, timestamps=timestamps, step=step, track=track,
                       track_ids=track_ids, track_type=track_type, agent=int(agents[0]), xy=xy)


def _token_parse(path: str, body: bytes, header: list[str], cols: dict[str, int]) -> Av1Sequence:
    """The body split with bytes operations and converted with `float`: the reference parse, and
    the one that names the line and column of a problem (through `_slow_scan`)."""
    ncol = len(header)
    tok = body.replace(b"\n", b",").split(b",")
    if tok[-1] == b"":
        tok.pop()
    n_lines = body.count(b"\n") + (0 if body.endswith(b"\n") or not body else 1)
    if not tok or n_lines == 0:
        raise InputError(path, "has a header but no data rows", _fix_for(path))
    rows = len(tok) // ncol
    try:
        if len(tok) % ncol or rows != n_lines:
            raise ValueError("field count")
        # ~50 distinct timestamps in ~1000 rows: parse each distinct string once
        ts_column = tok[cols["TIMESTAMP"]::ncol]
        ts_codes = {t: i for i, t in enumerate(dict.fromkeys(ts_column))}
        ts = np.array(list(map(float, ts_codes)))
        xy = np.array(list(map(float, tok[cols["X"]::ncol] + tok[cols["Y"]::ncol]))).reshape(2, rows).T
        codes = np.array(list(map(OBJECT_TYPES.__getitem__, tok[cols["OBJECT_TYPE"]::ncol])))
        if not (np.isfinite(ts).all() and np.isfinite(xy).all()):
            raise ValueError("non-finite")
    except (ValueError, KeyError):
        raise _slow_scan(path, body.split(b"\n")[:n_lines], header, cols) from None
    check_coordinates(path, xy, ("X", "Y"), _fix_for(path), row_of=lambda r: r + 2)
    id_column = tok[cols["TRACK_ID"]::ncol]
    ids = {t: i for i, t in enumerate(dict.fromkeys(id_column))}  # codes by first appearance
    track = np.array(list(map(ids.__getitem__, id_column)))
    track_type = np.empty(len(ids), np.int64)
    track_type[track] = codes
    if (track_type[track] != codes).any():
        r = int(np.flatnonzero(track_type[track] != codes)[0])
        raise InputError(path, f"changes within track {tok[r * ncol + cols['TRACK_ID']].decode()!r}",
                         _fix_for(path), row=r + 2, field="OBJECT_TYPE")
    agents = np.flatnonzero(track_type == OBJECT_TYPES[_AGENT])
    if len(agents) != 1:
        raise InputError(path, f"names {len(agents)} AGENT tracks, expected exactly one",
                         _fix_for(path), field="OBJECT_TYPE")
    timestamps, rank = np.unique(ts, return_inverse=True)  # equal values spelt differently merge
    step = rank[np.array(list(map(ts_codes.__getitem__, ts_column)))]
    key = track * len(timestamps) + step
    if np.bincount(key).max() > 1:
        order = np.argsort(key, kind="stable")
        dup = np.flatnonzero(key[order][1:] == key[order][:-1])
        r1, r2 = sorted(int(v) for v in order[[dup[0], dup[0] + 1]])
        raise InputError(path, f"repeats timestamp {tok[r2 * ncol + cols['TIMESTAMP']].decode()} for "
                         f"track {tok[r2 * ncol + cols['TRACK_ID']].decode()!r} (first on line "
                         f"{r1 + 2})", _fix_for(path), row=r2 + 2, field="TIMESTAMP")
    return Av1Sequence(path=path, timestamps=timestamps, step=step, track=track,
                       track_ids=list(ids), track_type=track_type, agent=int(agents[0]),
                       xy=xy)


def sequence_to_scene(seq: Av1Sequence, timing: Timing, labeled: bool, radius: float | None,
                      max_neighbors: int | None, min_target_hist: int,
                      heading_min_dist: float) -> Scene:
    """Cut one parsed sequence into the AGENT-centric scene (see the module docstring)."""
    t_h = timing.t_hist
    t_total = t_h + (timing.t_fut if labeled else 0)
    n_steps = len(seq.timestamps)
    if n_steps < t_h:
        raise InputError(seq.path, f"has {n_steps} distinct timestamps, fewer than the {t_h} observed "
                         "steps a sequence needs", _fix_for(seq.path), field="TIMESTAMP")
    xy, valid = seq.grid(t_total)
    a = seq.agent
    observed = int(valid[a, :t_h].sum())
    if not valid[a, t_h - 1] or observed < min_target_hist:
        raise InputError(seq.path, f"the AGENT is observed at {observed} of the {t_h} history steps "
                         f"({'including' if valid[a, t_h - 1] else 'not at'} the current step); "
                         f"at least {min_target_hist} and the current step are needed",
                         _fix_for(seq.path), field="TRACK_ID")
    if labeled and not valid[a, t_total - 1]:
        raise InputError(seq.path, f"the AGENT has no position at the last future step ({t_total} "
                         f"steps needed, the file has {n_steps}); a test file in a labelled split?",
                         "List unlabelled splits in data.source.unlabeled_splits; otherwise "
                         + _fix_for(seq.path), field="TIMESTAMP")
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
        _arrow()  # import pyarrow here, in the parent: forked workers inherit it (~0.2 s each)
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
            "heading_min_dist": self.heading_min_dist, "on_error": self.on_error,
            "files_per_unit": self.files_per_unit,
            "timing": [self.timing.dt, self.timing.t_hist, self.timing.t_fut],
            "files": file_list_fingerprint(self.split_files(split), self._root()),
        }
