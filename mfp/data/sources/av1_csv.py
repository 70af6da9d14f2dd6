"""The Argoverse 1 forecasting CSV parser: one file -> an `Av1Sequence` (rows as integer codes),
or an `InputError` naming the file, line and column.

One CSV per sequence, columns `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME` (any order; CITY_NAME
is not needed). Parsing avoids pandas: pyarrow's CSV reader parses the body (`_arrow_parse`, ~1.7x
faster than the tokeniser below) and returns only files it can vouch for. Any other file goes to
the reference parse: split into tokens with bytes operations, numeric columns converted with
`float` in one pass (~4x faster than pandas per file); only when that fails does a row-by-row pass
run, to name the offending line and column. Both give the same values bit for bit.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mfp.data.batch import AGENT_TYPES
from mfp.data.sources._inputs import MAX_ABS_COORD, InputError, check_coordinates

REQUIRED_COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y")
OBJECT_TYPES = {b"AV": AGENT_TYPES.index("ego"), b"AGENT": AGENT_TYPES.index("vehicle"),
                b"OTHERS": AGENT_TYPES.index("other")}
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


def fix_for(path) -> str:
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
                              f"({','.join(header)})", fix_for(path), row=line)
        for name in ("TIMESTAMP", "X", "Y"):
            value = row[cols[name]]
            try:
                number = float(value)
            except ValueError:
                return InputError(path, f"holds {value!r}, not a number", fix_for(path), row=line,
                                  field=name)
            if not math.isfinite(number):
                return InputError(path, f"holds {value!r}", fix_for(path), row=line, field=name)
        if row[cols["OBJECT_TYPE"]].encode() not in OBJECT_TYPES:
            return InputError(path, f"holds {row[cols['OBJECT_TYPE']]!r}, expected one of AV, AGENT, "
                              "OTHERS", fix_for(path), row=line, field="OBJECT_TYPE")
    return InputError(path, "could not be parsed", fix_for(path))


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
        raise InputError(path, "is empty (no header)", fix_for(path))
    header = [h.strip() for h in header_line.decode("utf-8", "replace").split(",")]
    cols = {name: i for i, name in enumerate(header)}
    for name in REQUIRED_COLUMNS:
        if name not in cols:
            raise InputError(path, f"is missing from the header {','.join(header)}",
                             f"An Argoverse 1 CSV needs the columns {','.join(REQUIRED_COLUMNS)}; "
                             "is data.root pointing at Argoverse 1 (not Argoverse 2) data? "
                             + fix_for(path), field=name)
    body = b"" if end < 0 else data[end + 1:]
    if fast:
        seq = _arrow_parse(path, body, header)
        if seq is not None:
            return seq
    return _token_parse(path, body, header, cols)


def pyarrow_csv():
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
    arrow = pyarrow_csv()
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
        raise InputError(path, "has a header but no data rows", fix_for(path))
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
    check_coordinates(path, xy, ("X", "Y"), fix_for(path), row_of=lambda r: r + 2)
    id_column = tok[cols["TRACK_ID"]::ncol]
    ids = {t: i for i, t in enumerate(dict.fromkeys(id_column))}  # codes by first appearance
    track = np.array(list(map(ids.__getitem__, id_column)))
    track_type = np.empty(len(ids), np.int64)
    track_type[track] = codes
    if (track_type[track] != codes).any():
        r = int(np.flatnonzero(track_type[track] != codes)[0])
        raise InputError(path, f"changes within track {tok[r * ncol + cols['TRACK_ID']].decode()!r}",
                         fix_for(path), row=r + 2, field="OBJECT_TYPE")
    agents = np.flatnonzero(track_type == OBJECT_TYPES[_AGENT])
    if len(agents) != 1:
        raise InputError(path, f"names {len(agents)} AGENT tracks, expected exactly one",
                         fix_for(path), field="OBJECT_TYPE")
    timestamps, rank = np.unique(ts, return_inverse=True)  # equal values spelt differently merge
    step = rank[np.array(list(map(ts_codes.__getitem__, ts_column)))]
    key = track * len(timestamps) + step
    if np.bincount(key).max() > 1:
        order = np.argsort(key, kind="stable")
        dup = np.flatnonzero(key[order][1:] == key[order][:-1])
        r1, r2 = sorted(int(v) for v in order[[dup[0], dup[0] + 1]])
        raise InputError(path, f"repeats timestamp {tok[r2 * ncol + cols['TIMESTAMP']].decode()} for "
                         f"track {tok[r2 * ncol + cols['TRACK_ID']].decode()!r} (first on line "
                         f"{r1 + 2})", fix_for(path), row=r2 + 2, field="TIMESTAMP")
    return Av1Sequence(path=path, timestamps=timestamps, step=step, track=track,
                       track_ids=list(ids), track_type=track_type, agent=int(agents[0]),
                       xy=xy)
