"""Hostile input. Random and mutated files for the Argoverse, AV2, nuScenes and ETH/UCY
readers, and random scene lists for SceneBatch construction. Every outcome is a valid scene (no
NaN at observed steps) or the reader's own `InputError` naming the file: never another
exception, a hang, or a scene with NaN.

Example counts (profiles in tests/reliability/conftest.py): 30 per test in the default suite,
300 under `make test-full` (pytest -m "slow or not slow") or HYPOTHESIS_PROFILE=full.
"""

from __future__ import annotations

import json
import math
import signal
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mfp.data.batch import Scene, SceneValidationError, collate_scenes
from mfp.data.sources._inputs import InputError
from mfp.data.sources.argoverse import ArgoverseSource
from mfp.data.sources.av2 import Av2Source
from mfp.data.sources.ethucy import EthUcySource
from mfp.data.sources.nuscenes import NuScenesSource

FIXTURE = (Path(__file__).resolve().parents[1] / "fixtures" / "av2" / "val"
           / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
           / "scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet")
HOSTILE = ["", "nan", "NaN", "inf", "-inf", "1e308", "-1e39", "1e39", "3.4e38", "abc", "0x1F",
           "ü💥", "\x00", "12,5", " ", "1" * 400, "-0", "1e-320", "None", "'", '"']
WORDS = st.sampled_from(HOSTILE) | st.text(max_size=12)


@contextmanager
def time_limit(seconds: int = 20):
    """A reader that hangs fails the example instead of the whole suite."""
    def fire(*_):
        raise TimeoutError(f"the reader took more than {seconds} s")
    old = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def assert_valid_or_input_error(load, names: str):
    """load() -> scenes; each must validate with finite observed values, or InputError naming
    `names` (the file, or the folder holding it)."""
    try:
        with time_limit():
            scenes = load()
    except InputError as err:
        assert names in str(err), f"the error does not name {names}: {err}"
        return
    for s in scenes:
        s.validate()
        assert np.isfinite(s.hist[s.hist_mask]).all()
        if s.fut is not None:
            assert np.isfinite(s.fut[s.fut_mask]).all()
        assert np.isfinite(s.origin).all() and math.isfinite(s.heading)


# ----------------------------------------------------------------------------- text mutations
@st.composite
def mutated_lines(draw, lines: list[str], sep: str):
    """Lines of a text file after 1-4 hostile edits (or a wholesale replacement)."""
    kind = draw(st.sampled_from(["edit"] * 6 + ["empty", "binary", "truncate", "header-only"]))
    if kind == "empty":
        return b""
    if kind == "binary":
        return draw(st.binary(min_size=1, max_size=400))
    text = "\n".join(lines) + "\n"
    if kind == "truncate":
        return text.encode()[: draw(st.integers(0, len(text.encode())))]
    if kind == "header-only":
        return (lines[0] + "\n").encode()
    rows = [line.split(sep) for line in lines]
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["cell", "cell", "dup", "drop", "cut", "extra", "swap-id"]))
        r = draw(st.integers(0, len(rows) - 1))
        if op == "cell" and rows[r]:
            rows[r][draw(st.integers(0, len(rows[r]) - 1))] = draw(WORDS)
        elif op == "dup":
            rows.insert(r, list(rows[r]))
        elif op == "drop" and len(rows) > 1:
            rows.pop(r)
        elif op == "cut" and rows[r]:
            rows[r] = rows[r][: draw(st.integers(0, len(rows[r]) - 1))]
        elif op == "extra":
            rows[r] = rows[r] + [draw(WORDS)]
        elif op == "swap-id" and len(rows) > 2:
            other = draw(st.integers(1, len(rows) - 1))
            if len(rows[r]) > 1 and len(rows[other]) > 1:
                rows[r][1] = rows[other][1]
    return ("\n".join(sep.join(row) for row in rows) + "\n").encode("utf-8", "surrogatepass")


def av1_lines() -> list[str]:
    lines = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    for k in range(50):
        t = f"{315969629.0 + 0.1 * k:.1f}"
        lines.append(f"{t},A,AGENT,{100 + 1.5 * k:.3f},{200 + 0.2 * k:.3f},PIT")
        lines.append(f"{t},B,OTHERS,{104 + 1.2 * k:.3f},{203.0:.3f},PIT")
        if k % 3:
            lines.append(f"{t},C,AV,{95 + k:.3f},{199.0:.3f},PIT")
    return lines


@given(data=mutated_lines(av1_lines(), ","))
def test_argoverse_reader_on_hostile_csv(data):
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "train" / "data"
        folder.mkdir(parents=True)
        (folder / "1.csv").write_bytes(data)
        src = ArgoverseSource(root=d, splits={"train": "train/data"})
        assert_valid_or_input_error(lambda: src.load_unit("train", (str(folder), ("1.csv",))),
                                    str(folder / "1.csv"))


def eth_lines() -> list[str]:
    lines = []
    for f in range(26):
        for p in range(3):
            if p == 2 and f < 5:
                continue
            lines.append(f"{10 * f}\t{p + 1}\t{1.0 + 0.4 * f + p:.3f}\t{2.0 + 0.1 * p * f:.3f}")
    return lines


@given(data=mutated_lines(eth_lines(), "\t"))
def test_ethucy_reader_on_hostile_txt(data):
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "eth" / "train"
        folder.mkdir(parents=True)
        path = folder / "scene.txt"
        path.write_bytes(data)
        src = EthUcySource(root=d, fold="eth")

        def load():
            return [s for unit in src.work_units("train") for s in src.load_unit("train", unit)]

        assert_valid_or_input_error(load, str(path))


# ----------------------------------------------------------------------------- AV2 parquet
_AV2 = None


def av2_table() -> pa.Table:
    """The fixture scenario cut to its focal track and three others (small, still valid)."""
    global _AV2
    if _AV2 is None:
        t = pq.read_table(FIXTURE)
        focal = t.column("focal_track_id")[0].as_py()
        ids = [focal] + [i for i in dict.fromkeys(t.column("track_id").to_pylist()) if i != focal][:3]
        mask = np.isin(np.array(t.column("track_id").to_pylist(), dtype=object), ids)
        _AV2 = t.filter(pa.array(mask))
    return _AV2


VALUES = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e39, 3e38, 0.0, -1.0, 1e15,
                          None]) | st.floats(allow_nan=True, allow_infinity=True)


@st.composite
def mutated_parquet(draw) -> bytes:
    import io

    kind = draw(st.sampled_from(["edit"] * 6 + ["empty", "binary", "truncate", "retype", "zero"]))
    if kind == "empty":
        return b""
    if kind == "binary":
        return draw(st.binary(min_size=1, max_size=600))
    t = av2_table()
    cols = {name: t.column(name).to_pylist() for name in t.column_names}
    n = t.num_rows
    for _ in range(draw(st.integers(1, 4)) if kind == "edit" else 0):
        op = draw(st.sampled_from(["num", "num", "step", "id", "dup", "drop"]))
        r = draw(st.integers(0, n - 1))
        if op == "num":
            cols[draw(st.sampled_from(["position_x", "position_y", "heading"]))][r] = draw(VALUES)
        elif op == "step":
            cols["timestep"][r] = draw(st.sampled_from([None, -1, 10**15, 2**62, 0, 49, 109]))
        elif op == "id":
            key = draw(st.sampled_from(["track_id", "focal_track_id", "scenario_id",
                                        "object_type"]))
            cols[key][r] = draw(st.sampled_from([None, "", "AV", "ü💥", cols["track_id"][0]]))
        elif op == "dup":
            for v in cols.values():
                v.append(v[r])
            n += 1
        elif op == "drop" and n > 1:
            for v in cols.values():
                v.pop(r)
            n -= 1
    schema = t.schema
    if kind == "retype":
        name = draw(st.sampled_from(["timestep", "position_x", "heading", "track_id"]))
        cols[name] = [None if v is None else str(v) for v in cols[name]]
        schema = schema.set(schema.get_field_index(name), pa.field(name, pa.string()))
    if kind == "zero":
        cols = {k: [] for k in cols}
    buf = io.BytesIO()
    pq.write_table(pa.table(cols, schema=schema), buf)
    data = buf.getvalue()
    if kind == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    return data


@given(data=mutated_parquet())
def test_av2_reader_on_hostile_parquet(data):
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "val" / "s1"
        folder.mkdir(parents=True)
        path = folder / "scenario_s1.parquet"
        path.write_bytes(data)
        src = Av2Source(root=d, splits={"val": "val"})
        assert_valid_or_input_error(lambda: src.load_unit("val", (str(path),)), str(path))


# ----------------------------------------------------------------------------- nuScenes tables
def nuscenes_tables(n: int = 20) -> dict[str, list]:
    samples = [f"s{k}" for k in range(n)]
    t = {"log": [{"token": "log0"}], "scene": [{"token": "scene0", "log_token": "log0"}],
         "category": [{"token": "c-car", "name": "vehicle.car"},
                      {"token": "c-ped", "name": "human.pedestrian.adult"}],
         "instance": [{"token": "car", "category_token": "c-car"},
                      {"token": "ped", "category_token": "c-ped"}],
         "sample": [{"token": s, "prev": samples[k - 1] if k else "",
                     "next": samples[k + 1] if k + 1 < n else "", "scene_token": "scene0"}
                    for k, s in enumerate(samples)],
         "sample_annotation": []}
    for inst, (x0, vx) in {"car": (600.0, 5.0), "ped": (610.0, 1.0)}.items():
        for k, s in enumerate(samples):
            t["sample_annotation"].append({
                "token": f"a-{inst}-{k}", "sample_token": s, "instance_token": inst,
                "translation": [x0 + vx * 0.5 * k, 1600.0 + 0.1 * k, 1.0],
                "rotation": [1.0, 0.0, 0.0, 0.0]})
    return t


JSON_VALUES = st.sampled_from([math.nan, math.inf, -1e300, 1e39, "x", None, [], [1.0], {},
                               "ü💥", True, [1, 2, 3, 4, 5], ["1", "2"], 0])


@st.composite
def mutated_nuscenes(draw):
    tables = nuscenes_tables()
    raw: dict[str, bytes] = {}
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["field"] * 4 + ["drop-key", "dangle", "dup", "file"]))
        name = draw(st.sampled_from(sorted(tables)))
        rows = tables[name]
        if not rows:
            continue
        r = draw(st.integers(0, len(rows) - 1))
        if not rows[r]:
            continue
        if op == "field":
            key = draw(st.sampled_from(sorted(rows[r])))
            rows[r][key] = draw(JSON_VALUES)
        elif op == "drop-key":
            rows[r].pop(draw(st.sampled_from(sorted(rows[r]))))
        elif op == "dangle" and name == "sample":
            rows[r][draw(st.sampled_from(["prev", "next"]))] = "no-such-sample"
        elif op == "dup":
            rows.append(dict(rows[r]))
        elif op == "file":
            raw[name] = draw(st.sampled_from([b"", b"{", b"\x00\xff\xfe", b"{}", b"[1, 2]",
                                              b"null"]))
    tokens = draw(st.lists(st.sampled_from(["car_s8", "ped_s6", "car_s19", "nope", "car_s",
                                            "_s8", "ü💥_s8"]), min_size=1, max_size=3))
    return tables, raw, tokens


@given(case=mutated_nuscenes())
def test_nuscenes_reader_on_hostile_tables(case):
    tables, raw, tokens = case
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "v1.0-mini").mkdir()
        for name, rows in tables.items():
            data = raw.get(name, json.dumps(rows).encode())
            (root / "v1.0-mini" / f"{name}.json").write_bytes(data)
        (root / "maps" / "prediction").mkdir(parents=True)
        (root / "maps" / "prediction" / "prediction_scenes.json").write_text(
            json.dumps({"mini_train": tokens}))
        src = NuScenesSource(root=root, version="v1.0-mini", splits={"train": "mini_train"})
        assert_valid_or_input_error(lambda: src.load_unit("train", tuple(tokens)), str(root))


# ----------------------------------------------------------------------------- SceneBatch
@st.composite
def scenes(draw):
    t_h = draw(st.sampled_from([3, 5]))
    t_f = draw(st.sampled_from([2, 4]))
    future = draw(st.booleans())
    out = []
    for i in range(draw(st.integers(0, 5))):
        a = draw(st.integers(1, 6))
        hist = draw(st.lists(st.floats(-1e4, 1e4, width=32), min_size=a * t_h * 4,
                             max_size=a * t_h * 4))
        hist = np.array(hist, np.float32).reshape(a, t_h, 4)
        mask = np.array(draw(st.lists(st.booleans(), min_size=a * t_h, max_size=a * t_h))
                        ).reshape(a, t_h)
        mask[0, -1] = draw(st.booleans()) or draw(st.booleans())
        for _ in range(draw(st.integers(0, 2))):  # NaN/inf somewhere, observed or not
            hist[draw(st.integers(0, a - 1)), draw(st.integers(0, t_h - 1)),
                 draw(st.integers(0, 3))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        fut = fmask = None
        if future or draw(st.integers(0, 9)) == 0:  # now and then one scene disagrees
            fut = np.zeros((a, t_f if draw(st.integers(0, 9)) else t_f + 1, 2), np.float32)
            fmask = np.ones(fut.shape[:2], bool)
        if draw(st.integers(0, 9)) == 0:
            hist = hist[:, 1:]
            mask = mask[:, 1:]
        out.append(Scene(hist=hist, hist_mask=mask, agent_type=np.zeros(a, np.int8),
                         origin=np.zeros(2), heading=0.0, scene_id=f"scene-{i}", fut=fut,
                         fut_mask=fmask))
    return out


def valid(scene: Scene) -> bool:
    try:
        scene.validate()
        return True
    except SceneValidationError:
        return False


@given(batch_scenes=scenes())
def test_scene_batch_construction_on_random_scenes(batch_scenes):
    try:
        batch = collate_scenes(batch_scenes)
    except SceneValidationError as err:  # shapes that cannot share a batch, named
        assert "scene" in str(err)
        return
    except ValueError as err:
        assert not batch_scenes and "empty" in str(err)
        return
    # padding and unobserved steps are exactly zero: no NaN reaches the model from there
    assert torch_finite(batch.hist[~batch.hist_mask])
    bad = [s.scene_id for s in batch_scenes if not valid(s)]
    try:
        batch.validate()
    except SceneValidationError as err:
        assert bad, f"a batch of valid scenes was refused: {err}"
        assert any(repr(b) in str(err) for b in bad), err
        return
    # accepted: every observed value is finite, and each target is observed now
    assert torch_finite(batch.hist[batch.hist_mask]) and bool(batch.hist_mask[:, 0, -1].all())


def torch_finite(t) -> bool:
    import torch

    return bool(torch.isfinite(t).all())


@pytest.mark.parametrize("name", ["1.csv"])
def test_a_binary_file_named_csv_is_an_input_error(tmp_path, name):
    folder = tmp_path / "train" / "data"
    folder.mkdir(parents=True)
    (folder / name).write_bytes(bytes(range(256)) * 8)
    src = ArgoverseSource(root=tmp_path, splits={"train": "train/data"})
    with pytest.raises(InputError, match=str(folder / name)):
        src.load_unit("train", (str(folder), (name,)))
