"""What the file-based readers share: input errors, the raise/skip policy, work-unit chunks,
neighbour selection and archive unpacking.

Bad input policy (`data.source.on_error`):
- `raise` (the default): the first malformed file stops preprocessing with an `InputError` that
  names the file, the row (1-based line number, where there is one), the field and the fix.
- `skip`: the file is left out; each skip is logged as a warning with the same message, counted,
  and written to a JSON report (one file per work unit, so parallel workers never share a file)
  under `skip_report_dir`; `skip_report(split)` gathers them and logs a summary. Reports name
  inputs by their path relative to the data root, so a copied data set writes the same report.
  A split where more than `max_skip_fraction` of the inputs were skipped is an error
  (`SkipLimitError`): a data set that is mostly unreadable is a wrong `data.root` or a broken
  download, not something to train on.
Nothing is ever dropped silently: a reader either raises or records the skip. A failure other
than bad content while reading a file (a MemoryError on a huge file, an OS error) is that file's
error too (`ReadFailure`), under the same policy.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tarfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mfp.data.locks import file_lock, remove_dead_temporaries, temporary_name

log = logging.getLogger(__name__)

ON_ERROR = ("raise", "skip")
FIX_OR_SKIP = ("Fix or remove the file, or set data.source.on_error=skip to leave such inputs out "
               "(they are listed in the skip report)")
MAX_ABS_COORD = 1e7
"""Largest |x| or |y| (metres) a reader accepts: far beyond any city or UTM map frame (the real
data sets stay below 1e4 in their map frames), and small enough that differences and squares
stay finite in float32."""


def check_coordinates(path, values: np.ndarray, fields: Sequence[str], fix: str,
                      row_of=lambda r: r + 1) -> None:
    """Raise `InputError` naming the row and field of the first coordinate that is not finite or
    beyond `MAX_ABS_COORD`. values: [R, len(fields)]; row_of maps an array row to the file's."""
    values = np.asarray(values, np.float64)
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(values) <= MAX_ABS_COORD)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        v = values[r, c]
        why = "is not finite" if not np.isfinite(v) else f"is beyond ±{MAX_ABS_COORD:g} m"
        raise InputError(path, f"holds {v!r}, which {why}", fix, row=row_of(r), field=fields[c])


class InputError(ValueError):
    """A malformed or missing input: the message names the file, row, field and the fix."""

    def __init__(self, path: str | os.PathLike, problem: str, fix: str, row: int | None = None,
                 field: str | None = None):
        self.path, self.problem, self.fix, self.row, self.field = str(path), problem, fix, row, field
        where = str(path) + (f", line {row}" if row is not None else "")
        what = f"field '{field}' " if field else ""
        super().__init__(f"{where}: {what}{problem}. {fix}")

    def __reduce__(self):  # the constructor's arguments, so the error survives a worker's pipe
        return type(self), (self.path, self.problem, self.fix, self.row, self.field)

    @property
    def reason(self) -> str:
        """The message without the path (for skip reports, which store the file separately)."""
        row = f"line {self.row}: " if self.row is not None else ""
        what = f"field '{self.field}' " if self.field else ""
        return f"{row}{what}{self.problem}"


class ReadFailure(InputError):
    """Reading an input failed for a reason other than its content (MemoryError, OSError, ...)."""

    @classmethod
    def of(cls, path, err: BaseException) -> ReadFailure:
        if isinstance(err, MemoryError):
            fix = ("The file is too large for the memory a preprocessing worker has: lower "
                   "data.preprocess_workers or free memory; or set data.source.on_error=skip to "
                   "leave it out (it is listed in the skip report)")
        else:
            fix = FIX_OR_SKIP
        return cls(path, f"could not be read ({type(err).__name__}: {err})", fix)


class SkipLimitError(ValueError):
    """More of a split's inputs were skipped than `data.source.max_skip_fraction` allows."""


def check_on_error(value: str) -> str:
    if value not in ON_ERROR:
        raise ValueError(f"data.source.on_error={value!r} is not one of {ON_ERROR}: 'raise' stops at "
                         "the first malformed file, 'skip' leaves it out and reports it")
    return value


def check_skip_fraction(value: float) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"data.source.max_skip_fraction={value} must be within 0..1: the largest "
                         "share of a split's inputs that on_error=skip may leave out (1 allows any)")
    return value


def chunks(items: Sequence, size: int) -> list[tuple]:
    """Consecutive tuples of at most `size` items (the work units of file-based readers)."""
    if size < 1:
        raise ValueError(f"files_per_unit must be >= 1, got {size}")
    return [tuple(items[i:i + size]) for i in range(0, len(items), size)]


def report_key(fingerprint: dict) -> str:
    """Short hash of a split's fingerprint: skip reports of different builds never mix."""
    payload = json.dumps(fingerprint, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _report_folder(report_dir, source: str, split: str, key: str) -> Path:
    return Path(report_dir) / f"{source}-{split}-{key}"


class SkipRecorder:
    """Runs per-file readers under the on_error policy and records what `skip` left out."""

    def __init__(self, on_error: str, report_dir: str | os.PathLike | None, source: str, split: str,
                 key: str, root: str | os.PathLike | None = None):
        self.on_error = check_on_error(on_error)
        self.folder = None if report_dir is None else _report_folder(report_dir, source, split, key)
        self.root = None if root is None else str(root)
        self.skipped: list[dict] = []

    def _relative(self, path) -> str:
        return str(path) if self.root is None else os.path.relpath(str(path), self.root)

    def run(self, path, fn: Callable[[], list]) -> list:
        """fn() for one input; under `skip` an `InputError` becomes a recorded skip.

        Every scene is validated here, so a value that slipped through a reader's checks (say,
        one that overflows float32) is this file's `InputError`, never a scene holding NaN.
        Any other exception (a MemoryError on a huge file) becomes this file's `ReadFailure`.
        """
        try:
            scenes = fn()
            for scene in scenes:
                try:
                    scene.validate()
                except ValueError as err:  # SceneValidationError
                    raise InputError(path, f"gives an invalid scene ({err})", FIX_OR_SKIP) from err
            return scenes
        except InputError as err:
            if self.on_error == "raise":
                raise
            failure = err
        except Exception as err:  # noqa: BLE001 - named after the file, raised or counted below
            failure = ReadFailure.of(path, err)
            if self.on_error == "raise":
                raise failure from err
        log.warning("skipping %s (data.source.on_error=skip): %s", path, failure)
        self.skipped.append({"file": self._relative(path), "reason": failure.reason})
        return []

    def flush(self, unit_key: str) -> None:
        """Write this unit's skips to the report folder (atomic, one file per unit); a unit
        without skips removes the file a previous build of it may have left. The file is named
        after the unit's path relative to the data root, the same for any copy of the data."""
        if self.folder is None:
            return
        name = hashlib.sha1(self._relative(unit_key).encode()).hexdigest()[:16]
        target = self.folder / (name + ".json")
        if not self.skipped:
            target.unlink(missing_ok=True)
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(self.skipped, indent=1))
        os.replace(tmp, target)


def skip_report(report_dir: str | os.PathLike | None, source: str, split: str,
                key: str) -> list[dict]:
    """Every recorded skip of one build of (source, split), sorted by file; logs a summary."""
    if report_dir is None:
        return []
    folder = _report_folder(report_dir, source, split, key)
    out: list[dict] = []
    for p in sorted(folder.glob("*.json")) if folder.exists() else []:
        out.extend(json.loads(p.read_text()))
    out.sort(key=lambda r: r["file"])
    if out:
        log.warning("%s/%s: %d malformed input files were skipped (first: %s: %s); the full list "
                    "is in %s", source, split, len(out), out[0]["file"], out[0]["reason"], folder)
    return out


def select_neighbours(cur_xy: np.ndarray, cur_valid: np.ndarray, target: int,
                      radius: float | None, max_neighbors: int | None) -> np.ndarray:
    """Indices of the neighbours kept: observed now, within `radius` of the target, nearest first.

    Args:
        cur_xy: [N, 2] positions of every track at the current step (global frame).
        cur_valid: [N] observed at the current step.
        target: index of the target track (never returned).
    """
    d = np.hypot(*(cur_xy - cur_xy[target]).T)
    keep = cur_valid.copy()
    keep[target] = False
    if radius is not None:
        keep &= d <= radius
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(d[idx], kind="stable")]
    return idx if max_neighbors is None else idx[:max_neighbors]


# ----------------------------------------------------------------------------- archives
ARCHIVE_SUFFIXES = (".tar.xz", ".txz", ".tar.gz", ".tgz", ".tar.bz2", ".tar")


def is_archive(path: str | os.PathLike) -> bool:
    return Path(path).is_file() and str(path).endswith(ARCHIVE_SUFFIXES)


def unpack_once(archive: str | os.PathLike, into: str | os.PathLike, key_param: str) -> Path:
    """Unpack a tar archive once into `into`/<name>-<size>-<mtime>/ and return that folder.

    The folder is keyed by the archive's size and mtime (a replaced archive unpacks anew; the
    caches stay valid, as they are keyed by the unpacked files' content), made in a temporary
    folder and renamed into place, and guarded by a lock, so concurrent processes unpack it once
    and a killed unpack leaves nothing that looks finished (and its temporary folder is removed
    by the next unpack).
    """
    archive = Path(archive)
    if into is None:
        raise ValueError(f"{archive} is an archive, but {key_param} is not set: set it to a folder "
                         "where the archive can be unpacked once (e.g. ${{paths.cache_dir}}/extracted)")
    st = archive.stat()
    stem = archive.name
    for suffix in ARCHIVE_SUFFIXES:
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    final = Path(into) / f"{stem}-{st.st_size}-{st.st_mtime_ns}"
    with file_lock(final.with_name(final.name + ".lock")):
        remove_dead_temporaries(final.parent, final.name)  # unpacks that were killed
        if (final / ".complete").exists():
            return final
        tmp = temporary_name(final)
        tmp.mkdir(parents=True)
        log.info("unpacking %s into %s (once)", archive, final)
        try:
            with tarfile.open(archive) as tar:
                tar.extractall(tmp, filter="data")
        except (tarfile.TarError, OSError, EOFError) as err:
            shutil.rmtree(tmp, ignore_errors=True)
            raise InputError(archive, f"cannot be unpacked ({err})",
                             "Check the download (its size and checksum) or unpack it yourself and "
                             "point data.root at the folder.") from err
        (tmp / ".complete").touch()
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
    return final


def find_csv_folder(root: Path, pattern: str = "*.csv") -> Path | None:
    """The folder holding the data files of a flat layout: root, root/data or root/*/data."""
    for cand in [root, root / "data", *sorted(root.glob("*/data"))]:
        if cand.is_dir() and any(cand.glob(pattern)):
            return cand
    return None


class SkipReporting(ABC):
    """Mixin for sources with `root`, `on_error`, `skip_report_dir`, `max_skip_fraction`, `name`,
    `fingerprint(split)` and `input_count(split)` (how many inputs a skip is counted against).

    `work_units` calls `_start_report(split)` in the parent; the key it stores travels to the
    workers with the pickled source, so every worker writes into the same build's folder.
    """

    root: str | None
    on_error: str
    skip_report_dir: str | None
    max_skip_fraction: float = 0.05
    name: str

    def input_root(self) -> Path | None:
        """The folder that input paths are reported (and fingerprinted) relative to."""
        return None if self.root is None else Path(self.root).expanduser()

    @abstractmethod
    def input_count(self, split: str) -> int:
        """How many inputs (files, tokens) `split` reads: what `max_skip_fraction` is of.
        A source without it cannot be instantiated."""

    def _start_report(self, split: str) -> None:
        if self.on_error == "skip" and self.skip_report_dir is None:
            raise ValueError("data.source.on_error=skip needs data.source.skip_report_dir, the "
                             "folder where skipped inputs are listed (the workers' only way to "
                             "count them); the data configs set it to ${paths.cache_dir}/skipped")
        keys = self.__dict__.setdefault("_report_keys", {})
        keys[split] = report_key(self.fingerprint(split))  # type: ignore[attr-defined]

    def _recorder(self, split: str) -> SkipRecorder:
        key = self.__dict__.get("_report_keys", {}).get(split)
        if key is None:  # load_unit called directly, without work_units
            self._start_report(split)
            key = self.__dict__["_report_keys"][split]
        return SkipRecorder(self.on_error, self.skip_report_dir, self.name, split, key,
                            root=self.input_root())

    def report_folder(self, split: str) -> Path | None:
        """Where this configuration's skips of `split` are listed (None: nowhere)."""
        if self.skip_report_dir is None:
            return None
        return _report_folder(self.skip_report_dir, self.name, split,
                              report_key(self.fingerprint(split)))  # type: ignore[attr-defined]

    def skip_report(self, split: str) -> list[dict]:
        """The inputs `on_error=skip` left out of `split` (this configuration's build), with
        reasons; also logs a one-line summary."""
        return skip_report(self.skip_report_dir, self.name, split,
                           report_key(self.fingerprint(split)))  # type: ignore[attr-defined]

    def skip_summary(self, split: str) -> dict:
        """What the cache manifest records: {count, inputs, files: [{file, reason}, ...]}."""
        skipped = self.skip_report(split)
        return {"count": len(skipped), "inputs": self.input_count(split), "files": skipped}

    def check_skips(self, split: str, summary: dict) -> None:
        """Raise `SkipLimitError` if more than `max_skip_fraction` of the inputs were skipped."""
        count, inputs = int(summary["count"]), int(summary["inputs"])
        if count <= self.max_skip_fraction * inputs:
            return
        first = "; ".join(f"{r['file']}: {r['reason']}" for r in summary["files"][:3])
        folder = self.report_folder(split)
        where = f"the skip report in {folder}" if folder is not None else "the cache's manifest.json"
        raise SkipLimitError(
            f"{self.name}/{split}: {count} of {inputs} inputs ({100 * count / inputs:.1f} %) were "
            f"skipped under data.source.on_error=skip, more than data.source.max_skip_fraction="
            f"{self.max_skip_fraction:g} allows. First: {first} (all of them: {where}). Check "
            "data.root and the download, fix or remove those files, or raise "
            "data.source.max_skip_fraction if training on the rest is intended.")
