"""The nuScenes v1.0 JSON tables a prediction reader needs: each read directly with `json` (no
nuscenes-devkit at run time: it pins numpy < 2), its records checked against `SCHEMA` (an
`InputError` names the table file, the record and the field), indexed by token, and parsed
once per process."""

from __future__ import annotations

import json
import math
from pathlib import Path

from mfp.data.sources._inputs import MAX_ABS_COORD, InputError

TABLES = ("sample", "sample_annotation", "instance", "category", "scene", "log")
_TOKEN = (lambda v: isinstance(v, str), "a string token")
_LINK = (lambda v: isinstance(v, str), "a string token ('' for none)")
_STRING = (lambda v: isinstance(v, str), "a string")
SCHEMA = {  # the fields the reader uses, per table: key -> (check, what it must be)
    "sample": {"token": _TOKEN, "prev": _LINK, "next": _LINK},
    "category": {"token": _TOKEN, "name": _STRING},
    "instance": {"token": _TOKEN, "category_token": _TOKEN},
    "sample_annotation": {
        "instance_token": _TOKEN, "sample_token": _TOKEN,
        "translation": (lambda v: _numbers(v, 2), f"a list of at least 2 finite numbers "
                        f"within ±{MAX_ABS_COORD:g} m"),
        "rotation": (lambda v: _numbers(v, 4, exact=True, limit=1e3),
                     "a quaternion [w, x, y, z] of 4 finite numbers")},
}


def check_records(path: Path, rows: list, fields: dict) -> None:
    """Every record has `fields` with the right types and finite values; otherwise an
    `InputError` naming the table file, the record and the field."""
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise InputError(path, f"record {i} is a {type(r).__name__}, not an object",
                             "Re-extract the table")
        for key, (ok, what) in fields.items():
            if key not in r:
                raise InputError(path, f"record {i} lacks the key", "Re-extract the table "
                                 "(nuScenes v1.0 schema)", field=key)
            if not ok(r[key]):
                raise InputError(path, f"record {i} holds {str(r[key])[:60]!r}, expected "
                                 f"{what}", "Re-extract the table", field=key)


def load_table(table_dir: Path, name: str) -> list[dict]:
    """`table_dir/<name>.json` as a list of records, or an `InputError` saying what is wrong."""
    path = table_dir / f"{name}.json"
    try:
        with open(path) as f:
            table = json.load(f)
    except FileNotFoundError as err:
        raise InputError(path, "is missing", f"data.root must hold <version>/{{{','.join(TABLES)}"
                         "}.json and maps/prediction/prediction_scenes.json; check data.root "
                         "and data.source.version") from err
    except ValueError as err:
        raise InputError(path, f"is not valid JSON ({err})", "Re-extract the table") from err
    if not isinstance(table, list):
        raise InputError(path, f"holds a {type(table).__name__}, expected a list of records",
                         "Re-extract the table")
    return table


class NuScenesTables:
    """The tables a prediction reader needs, indexed by token."""

    def __init__(self, table_dir: Path):
        self.dir = table_dir
        raw = {name: load_table(table_dir, name) for name in TABLES}
        for table, fields in SCHEMA.items():
            check_records(table_dir / f"{table}.json", raw[table], fields)
        try:
            self.sample = {r["token"]: r for r in raw["sample"]}
            self.category = {r["token"]: r["name"] for r in raw["category"]}
            self.instance_category = {r["token"]: self.category[r["category_token"]]
                                      for r in raw["instance"]}
            self.ann: dict[tuple[str, str], dict] = {}
            self.by_sample: dict[str, list[dict]] = {}
            for r in raw["sample_annotation"]:
                self.ann[(r["instance_token"], r["sample_token"])] = r
                self.by_sample.setdefault(r["sample_token"], []).append(r)
        except (KeyError, TypeError) as err:
            raise InputError(table_dir, f"a record lacks the key {err} (or refers to a token that "
                             "is not in its table)", "The tables must follow the nuScenes v1.0 "
                             "schema; re-extract the data set", field=str(err)) from err


def _numbers(v, n: int, exact: bool = False, limit: float = MAX_ABS_COORD) -> bool:
    """v is a list of (at least, or exactly) n finite numbers within ±limit."""
    if not isinstance(v, list) or len(v) < n or (exact and len(v) != n):
        return False
    return all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
               and abs(x) <= limit for x in v[:n])


_TABLE_CACHE: dict[tuple, NuScenesTables] = {}


def load_tables(table_dir: Path) -> NuScenesTables:
    """The tables of `table_dir`, parsed once per process (keyed by the files' sizes, mtimes)."""
    key = (str(table_dir),) + tuple(
        (p.stat().st_size, p.stat().st_mtime_ns) if p.exists() else None
        for p in (table_dir / f"{n}.json" for n in TABLES))
    if key not in _TABLE_CACHE:
        _TABLE_CACHE.clear()  # one database per process at a time: they are large
        _TABLE_CACHE[key] = NuScenesTables(table_dir)
    return _TABLE_CACHE[key]


def scene_names(table_dir: Path) -> set[str]:
    """The names of the scenes in `table_dir/scene.json` (the version's scenes)."""
    rows = load_table(table_dir, "scene")
    check_records(table_dir / "scene.json", rows, {"name": _STRING})
    return {r["name"] for r in rows}
