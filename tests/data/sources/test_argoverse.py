import csv
import json
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest
from _realdata import datamodule_from_config, shared

from mfp.data.batch import AGENT_TYPES
from mfp.data.cache import CacheError, build_cache
from mfp.data.frames import to_global_frame
from mfp.data.sources import argoverse as av1
from mfp.data.sources import av1_csv
from mfp.data.sources._inputs import InputError
from mfp.data.sources.argoverse import ArgoverseSource, read_sequence

HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"


@pytest.fixture
def sample_dir():
    return shared("argoverse1_forecasting_sample", "forecasting_sample")


def raw_rows(path):
    """The file read independently with the csv module: {track: [(t, x, y, type)] sorted by t}."""
    tracks = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            tracks.setdefault(row["TRACK_ID"], []).append(
                (float(row["TIMESTAMP"]), float(row["X"]), float(row["Y"]), row["OBJECT_TYPE"]))
    return {k: sorted(v) for k, v in tracks.items()}


def write_csv(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(HEADER + "\n" + "".join(",".join(str(v) for v in r) + "\n" for r in rows))
    return path


def synthetic_rows(n_steps=50, t0=100.0, steps=None, others=2, agent_id="A"):
    """AGENT moving along +x at 10 m/s, an AV and `others` parked tracks; timestamps `steps`."""
    steps = np.arange(n_steps) * 0.1 + t0 if steps is None else steps
    rows = []
    for i, t in enumerate(steps):
        rows.append((f"{t:.6f}", agent_id, "AGENT", 1000.0 + i, 2000.0, "PIT"))
        rows.append((f"{t:.6f}", "AV", "AV", 1000.0 + i, 2005.0, "PIT"))
        for o in range(others):
            rows.append((f"{t:.6f}", f"O{o}", "OTHERS", 1010.0 + 30 * o, 1990.0, "PIT"))
    return rows


def test_sample_files_match_the_raw_csv(sample_dir):
    src = ArgoverseSource(root=sample_dir, splits={"train": "data"})
    files = src.split_files("train")
    assert [f.stem for f in files] == ["2645", "3700", "3828", "3861", "4791"]
    scenes = src.load_unit("train", src.work_units("train")[0])
    assert len(scenes) == 5
    for path, scene in zip(files, scenes):
        scene.validate()
        agent = next(v for v in raw_rows(path).values() if v[0][3] == "AGENT")
        xy = np.array([(x, y) for _, x, y, _ in agent])
        assert scene.scene_id == path.stem and len(agent) == 50
        np.testing.assert_allclose(scene.origin, xy[19], atol=1e-9)  # last observed position
        back = to_global_frame(scene.hist[0, :, :2].astype(np.float64), scene.origin, scene.heading)
        np.testing.assert_allclose(back, xy[:20], atol=1e-3)  # float32 local coordinates
        fut = to_global_frame(scene.fut[0].astype(np.float64), scene.origin, scene.heading)
        np.testing.assert_allclose(fut[-1], xy[-1], atol=1e-3)  # the future endpoint
        assert scene.hist_mask[0].all() and scene.fut_mask[0].all()
        assert scene.agent_type[0] == AGENT_TYPES.index("vehicle")


def test_neighbours_are_observed_now_within_the_radius_and_the_av_is_ego(sample_dir):
    path = sample_dir / "data" / "2645.csv"
    tracks = raw_rows(path)
    times = sorted({t for v in tracks.values() for t, *_ in v})
    now = times[19]
    agent = next(v for v in tracks.values() if v[0][3] == "AGENT")
    centre = np.array(next((x, y) for t, x, y, _ in agent if t == now))
    for radius in (10.0, 30.0, None):
        seq = read_sequence(path)
        scene = av1.sequence_to_scene(seq, ArgoverseSource.timing, True, radius, None, 20, 0.5)
        expect = {}
        for tid, rows in tracks.items():
            pos = [(x, y) for t, x, y, _ in rows if t == now]
            if rows[0][3] != "AGENT" and pos:
                d = float(np.hypot(*(np.array(pos[0]) - centre)))
                if radius is None or d <= radius:
                    expect[tid] = (d, rows[0][3])
        assert scene.num_agents == 1 + len(expect)
        assert scene.hist_mask[:, -1].all()  # every agent is observed at the current step
        dist = np.hypot(scene.hist[1:, -1, 0], scene.hist[1:, -1, 1])
        np.testing.assert_allclose(dist, sorted(d for d, _ in expect.values()), atol=1e-3)
        types = sorted(AGENT_TYPES[t] for t in scene.agent_type[1:])
        assert types == sorted("ego" if k == "AV" else "other" for _, k in expect.values())
    capped = av1.sequence_to_scene(read_sequence(path), ArgoverseSource.timing, True, None, 3, 20, 0.5)
    assert capped.num_agents == 4


def test_irregular_timestamps_are_placed_by_order_not_by_spacing(tmp_path):
    # steps 0.1 s apart, then a 2 s gap after the 10th and uneven spacing after that
    gaps = np.tile([0.1, 0.13, 0.07], 14)[:40]
    times = np.concatenate([np.arange(10) * 0.1, 3.0 + np.cumsum(gaps)])
    rows = synthetic_rows(steps=100.0 + times)
    rng = np.random.default_rng(0)
    rows = [rows[i] for i in rng.permutation(len(rows))]  # file order must not matter either
    write_csv(tmp_path / "train" / "data" / "7.csv", rows)
    src = ArgoverseSource(root=tmp_path, splits={"train": "train/data"})
    scene = src.load_unit("train", src.work_units("train")[0])[0]
    # the AGENT moves 1 m per step: in the target frame its history is x = -19..0 exactly
    np.testing.assert_allclose(scene.hist[0, :, 0], np.arange(-19, 1), atol=1e-4)
    np.testing.assert_allclose(scene.fut[0, :, 0], np.arange(1, 31), atol=1e-4)
    assert scene.hist_mask.all() and scene.fut_mask[0].all()


def test_test_split_files_yield_scenes_without_futures(tmp_path):
    write_csv(tmp_path / "test_obs" / "data" / "1.csv", synthetic_rows(n_steps=20))
    write_csv(tmp_path / "train" / "data" / "2.csv", synthetic_rows())
    write_csv(tmp_path / "val" / "data" / "3.csv", synthetic_rows())
    dm = datamodule_from_config("argoverse", tmp_path / "cache", root=str(tmp_path),
                                preprocess_workers=0)
    dm.prepare_data()
    dm.setup("test")
    batch = next(iter(dm.test_dataloader()))
    assert batch.fut is None and batch.scene_id == ["1"]
    batch.validate()
    dm.setup("fit")
    train = next(iter(dm.train_dataloader()))
    assert train.fut.shape[2] == 30 and train.fut_mask[:, 0].all()


def test_a_labelled_file_without_future_is_an_error(tmp_path):
    write_csv(tmp_path / "train" / "data" / "1.csv", synthetic_rows(n_steps=20))
    src = ArgoverseSource(root=tmp_path, splits={"train": "train/data"})
    with pytest.raises(InputError, match=r"1\.csv.*last future step.*unlabeled_splits"):
        src.load_unit("train", src.work_units("train")[0])


def _malformed(case: str) -> str:
    good = synthetic_rows()
    lines = [HEADER] + [",".join(str(v) for v in r) for r in good]
    if case == "missing column":
        lines = [",".join(p for i, p in enumerate(ln.split(",")) if i != 3) for ln in lines]
    elif case == "non-numeric":
        parts = lines[7].split(",")
        parts[4] = "north"
        lines[7] = ",".join(parts)
    elif case == "nan":
        parts = lines[5].split(",")
        parts[3] = "nan"
        lines[5] = ",".join(parts)
    elif case == "duplicate timestamp":
        lines.append(lines[1])
    elif case == "no agent":
        lines = [ln.replace("AGENT", "OTHERS") for ln in lines]
    elif case == "too few observed":
        lines = [ln for i, ln in enumerate(lines) if not (",AGENT," in ln and 20 < i < 60)]
    elif case == "empty":
        lines = []
    elif case == "short row":
        lines[9] = ",".join(lines[9].split(",")[:4])
    return "\n".join(lines) + ("\n" if lines else "")


MALFORMED = {
    "missing column": r"field 'X' is missing from the header",
    "non-numeric": r"line 8: field 'Y' holds 'north', not a number",
    "nan": r"line 6: field 'X' holds 'nan'",
    "duplicate timestamp": r"line \d+: field 'TIMESTAMP' repeats timestamp .* \(first on line 2\)",
    "no agent": r"names 0 AGENT tracks",
    "too few observed": r"AGENT is observed at \d+ of the 20 history steps",
    "empty": r"is empty",
    "short row": r"line 10: has 4 fields, the header has 6",
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_files_raise_naming_file_line_and_field(tmp_path, case):
    path = tmp_path / "train" / "data" / "13.csv"
    path.parent.mkdir(parents=True)
    path.write_text(_malformed(case))
    src = ArgoverseSource(root=tmp_path, splits={"train": "train/data"})
    with pytest.raises(InputError, match=MALFORMED[case]) as err:
        src.load_unit("train", src.work_units("train")[0])
    assert str(path) in str(err.value) and "on_error=skip" in str(err.value)


def test_skip_mode_counts_and_reports_every_malformed_file(tmp_path, caplog):
    data = tmp_path / "train" / "data"
    for i, case in enumerate(MALFORMED):
        data.mkdir(parents=True, exist_ok=True)
        (data / f"{100 + i}.csv").write_text(_malformed(case))
    write_csv(data / "1.csv", synthetic_rows())
    write_csv(data / "2.csv", synthetic_rows())
    src = ArgoverseSource(root=tmp_path, splits={"train": "train/data"}, on_error="skip",
                          skip_report_dir=tmp_path / "skipped", files_per_unit=3,
                          max_skip_fraction=1.0)  # 8 of 10 files are bad on purpose
    path = build_cache(src, "train", tmp_path / "cache", num_workers=2, progress=False)
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["num_scenes"] == 2
    # the manifest lists every skipped file with its reason
    assert manifest["skipped"]["count"] == len(MALFORMED)
    assert {Path(r["file"]).stem for r in manifest["skipped"]["files"]} == {
        str(100 + i) for i in range(len(MALFORMED))}
    report = src.skip_report("train")
    assert len(report) == len(MALFORMED)
    assert {Path(r["file"]).stem for r in report} == {str(100 + i) for i in range(len(MALFORMED))}
    assert any("not a number" in r["reason"] for r in report)
    assert "8 malformed input files were skipped" in caplog.text
    # the default stops at the first bad file, naming it
    strict = ArgoverseSource(root=tmp_path, splits={"train": "train/data"}, files_per_unit=3)
    with pytest.raises(CacheError, match=r"InputError: .*1\d\d\.csv"):
        build_cache(strict, "train", tmp_path / "cache2", progress=False)


def assert_same_sequence(fast, ref):
    """Bit-for-bit equality of two parses: values, dtypes, shapes, layout and writability."""
    for name in ("timestamps", "step", "track", "track_type", "xy"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert (a.dtype, a.shape, a.tobytes()) == (b.dtype, b.shape, b.tobytes()), name
        assert a.flags.c_contiguous == b.flags.c_contiguous, name
        assert a.flags.writeable == b.flags.writeable, name
    assert (fast.path, fast.track_ids, fast.agent) == (ref.path, ref.track_ids, ref.agent)


def took_fast_path(path) -> bool:
    """Whether pyarrow parsed the file itself (else the tokeniser decided)."""
    data = Path(path).read_bytes().replace(b"\r", b"")
    header, _, body = data.partition(b"\n")
    names = [h.strip() for h in header.decode().split(",")]
    return av1_csv._arrow_parse(str(path), body, names) is not None


def parse_outcome(path, fast):
    try:
        return read_sequence(path, fast=fast)
    except InputError as err:
        return err


def _float_spellings(n, seed=0):
    """X/Y spelt as files (and other writers) do: shortest repr, 17 digits, exponents, signs."""
    rng = np.random.default_rng(seed)
    values = rng.uniform(-5000, 5000, n) * 10.0 ** rng.integers(-12, 4, n)
    forms = [repr, lambda v: f"{v:.17g}", lambda v: f"{v:.3f}", lambda v: f"{v:e}",
             lambda v: f"{v:+.20f}", lambda v: f"{v:.0f}.", lambda v: f"{v:.12E}"]
    return [forms[i % len(forms)](float(v)) for i, v in enumerate(values)]


def _fast_path_cases():
    """Valid files beyond the real ones: layouts the pyarrow path must parse like the tokeniser."""
    rows = synthetic_rows(others=5)
    text = HEADER + "\n" + "".join(",".join(str(v) for v in r) + "\n" for r in rows)
    xs = _float_spellings(len(rows))
    spelled = [(t, i, k, xs[j], xs[-j - 1], c) for j, (t, i, k, _, _, c) in enumerate(rows)]
    order = [4, 0, 3, 1, 2]  # Y,TIMESTAMP,X,TRACK_ID,OBJECT_TYPE without CITY_NAME
    cols = HEADER.split(",")
    return {
        "synthetic": text,
        "shuffled rows, irregular steps": HEADER + "\n" + "".join(
            ",".join(str(v) for v in rows[i]) + "\n"
            for i in np.random.default_rng(1).permutation(len(rows))),
        "CRLF line endings": text.replace("\n", "\r\n"),
        "no final newline": text.rstrip("\n"),
        "columns reordered, CITY_NAME absent": ",".join(cols[i] for i in order) + "\n" + "".join(
            ",".join(str(r[i]) for i in order) + "\n" for r in rows),
        "extra column, padded header": " TIMESTAMP , TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME,NOTE\n"
        + "".join(",".join(str(v) for v in r) + ",x\n" for r in rows),
        "many float spellings": HEADER + "\n" + "".join(",".join(map(str, r)) + "\n"
                                                       for r in spelled),
        "one timestamp spelt two ways": text.replace(f"{100.0:.6f},AV,", "100.0,AV,"),
        "negative zero and exponents": text.replace(",1000.0,2000.0,", ",-0.0,2e3,", 1).replace(
            ",1001.0,2000.0,", ",1.001E+03,+2000,", 1),
    }


@pytest.mark.parametrize("case", list(_fast_path_cases()))
def test_fast_parse_matches_the_tokeniser_bit_for_bit(tmp_path, case):
    cases = _fast_path_cases()
    assert case == "synthetic" or cases[case] != cases["synthetic"]
    path = tmp_path / "7.csv"
    path.write_bytes(cases[case].encode())
    assert took_fast_path(path)  # otherwise this compares the tokeniser with itself
    assert_same_sequence(read_sequence(path), read_sequence(path, fast=False))


def test_fast_parse_matches_the_tokeniser_on_the_real_sample(sample_dir):
    for path in sorted((sample_dir / "data").glob("*.csv")):
        assert took_fast_path(path)
        assert_same_sequence(read_sequence(path), read_sequence(path, fast=False))


def _bad_bodies():
    """Files the pyarrow path must hand to the tokeniser (errors, and what only `float` takes)."""
    good = synthetic_rows()
    lines = [HEADER] + [",".join(str(v) for v in r) for r in good]

    def edit(i, col, value):
        out = list(lines)
        parts = out[i].split(",")
        parts[col] = value
        out[i] = ",".join(parts)
        return "\n".join(out) + "\n"

    text = "\n".join(lines) + "\n"
    cases = {case: _malformed(case) for case in MALFORMED}
    cases.update({
        "header only": HEADER + "\n",
        "header only, no newline": HEADER,
        "blank line inside": text.replace("\n", "\n\n", 3),
        "blank line at the end": text + "\n",
        "inf": edit(4, 3, "inf"),
        "beyond the coordinate limit": edit(4, 4, "1e9"),
        "quoted field": edit(3, 2, '"AV"'),
        "quoted number": edit(3, 3, '"1000.0"'),
        "unknown type": edit(6, 2, "CAR"),
        "type change within a track": edit(60, 2, "AV"),
        "two AGENT tracks": text.replace(",O0,OTHERS,", ",O0,AGENT,"),
        "long row": edit(5, 5, "PIT,extra"),
        "empty field": edit(5, 3, ""),
        "empty timestamp": edit(5, 0, ""),
        "blanks around X": edit(5, 3, " 1000.5 "),
        "underscore in Y (only float takes it)": edit(5, 4, "2_000.5"),
        "blanks around a timestamp": edit(5, 0, f" {lines[5].split(',')[0]} "),
        "BOM on the first row": text.replace("\n", "\n\ufeff", 1),
        "duplicate column": text.replace("CITY_NAME", "X", 1),
        "non-UTF-8 track id": text.replace(",AV,AV,", ",\xe9,AV,"),
    })
    return cases


@pytest.mark.parametrize("case", list(_bad_bodies()))
def test_fast_parse_hands_odd_files_to_the_tokeniser(tmp_path, case):
    """Whatever the pyarrow path does with these, read_sequence must give what the tokeniser
    gives alone: the same InputError (file, line, field, message) or the same values."""
    path = tmp_path / "13.csv"
    body = _bad_bodies()[case]
    path.write_bytes(body.encode("latin-1") if case == "non-UTF-8 track id" else body.encode())
    fast, ref = parse_outcome(path, True), parse_outcome(path, False)
    if isinstance(ref, InputError):
        assert isinstance(fast, InputError) and str(fast) == str(ref)
        assert (fast.row, fast.field) == (ref.row, ref.field)
    else:
        assert_same_sequence(fast, ref)


def test_malformed_errors_name_line_and_field_for_the_new_cases(tmp_path):
    cases = _bad_bodies()
    expect = {
        "header only": r"has a header but no data rows",
        "header only, no newline": r"has a header but no data rows",
        "blank line inside": r"line 2: has 0 fields, the header has 6",
        "inf": r"line 5: field 'X' holds 'inf'",
        "beyond the coordinate limit": (r"line 5: field 'Y' holds .*1000000000\.0.*, "
                                        r"which is beyond"),
        # as before: float fails on the quotes, _slow_scan's csv module strips them and finds no row
        "quoted number": r"13\.csv: could not be parsed",
        "unknown type": r"line 7: field 'OBJECT_TYPE' holds 'CAR', expected one of AV, AGENT",
        "type change within a track": r"line 61: field 'OBJECT_TYPE' changes within track",
        "two AGENT tracks": r"names 2 AGENT tracks",
        "long row": r"line 6: has 7 fields, the header has 6",
        "empty field": r"line 6: field 'X' holds '', not a number",
        "BOM on the first row": r"line 2: field 'TIMESTAMP' holds '\\ufeff",
    }
    for case, pattern in expect.items():
        path = tmp_path / "13.csv"
        path.write_bytes(cases[case].encode())
        with pytest.raises(InputError, match=pattern) as err:
            read_sequence(path)
        assert str(path) in str(err.value), case
    for case in ("blanks around X", "underscore in Y (only float takes it)",
                 "blanks around a timestamp"):
        path.write_bytes(cases[case].encode())
        read_sequence(path)  # accepted, as before
        if case.startswith("underscore"):
            assert not took_fast_path(path)  # pyarrow refuses 2_000.5, `float` takes it


def test_parsing_imports_no_pandas(sample_dir):
    """pyarrow's `to_numpy` and `pa.array` import pandas (~0.3 s in every worker); the parser
    uses neither."""
    # the answer is printed and the process leaves with os._exit: what is checked is the imports,
    # not the interpreter's teardown of pyarrow's and torch's thread pools
    code = ("import os, sys; from mfp.data.sources.argoverse import read_sequence; "
            f"read_sequence({str(sample_dir / 'data' / '2645.csv')!r}); "
            "print('pyarrow' in sys.modules, 'pandas' in sys.modules, flush=True); os._exit(0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[3], timeout=120)
    assert proc.stdout.split() == ["True", "False"], proc.stdout + proc.stderr


def test_missing_root_and_split_name_the_layout_and_the_key(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"data.root=.*does not exist.*test_obs"):
        ArgoverseSource(root=tmp_path / "nope").work_units("train")
    with pytest.raises(FileNotFoundError, match=r"data.root is not set"):
        ArgoverseSource().work_units("train")
    (tmp_path / "train" / "data").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"no CSV files in .*train/data.*data.source.splits"):
        ArgoverseSource(root=tmp_path).work_units("train")
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [1, 2]}))
    write_csv(tmp_path / "flat" / "1.csv", synthetic_rows())
    with pytest.raises(FileNotFoundError, match=r"1 of the 2 files of split 'train'.*2\.csv"):
        ArgoverseSource(root=tmp_path / "flat", split_file=str(split)).work_units("train")


def test_archive_root_is_unpacked_once_and_an_unchanged_cache_parses_nothing(tmp_path, sample_dir,
                                                                             monkeypatch):
    tree = tmp_path / "tree" / "argoverse1" / "data"
    tree.mkdir(parents=True)
    for f in (sample_dir / "data").glob("*.csv"):
        shutil.copy(f, tree / f.name)
    archive = tmp_path / "sample.tar.xz"
    with tarfile.open(archive, "w:xz") as tar:
        tar.add(tmp_path / "tree" / "argoverse1", arcname="argoverse1")
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [2645, 3700, 3828], "val": ["3861", "4791"]}))
    kw = dict(root=str(archive), split_file=str(split), unlabeled_splits=[],
              extract_dir=str(tmp_path / "extracted"))
    src = ArgoverseSource(**kw)
    train = build_cache(src, "train", tmp_path / "cache", progress=False)
    assert json.loads((train / "manifest.json").read_text())["num_scenes"] == 3
    unpacked = list((tmp_path / "extracted").glob("sample-*[0-9]"))
    assert len(unpacked) == 1 and (unpacked[0] / ".complete").exists()
    stamp = (unpacked[0] / "argoverse1" / "data" / "2645.csv").stat().st_mtime_ns
    calls = []
    monkeypatch.setattr(av1, "read_sequence", lambda p: calls.append(p) or read_sequence(p))
    again = build_cache(ArgoverseSource(**kw), "train", tmp_path / "cache", progress=False)
    assert again == train and calls == []  # reused: no parsing at all
    assert (unpacked[0] / "argoverse1" / "data" / "2645.csv").stat().st_mtime_ns == stamp
    build_cache(ArgoverseSource(**kw), "val", tmp_path / "cache", progress=False)
    assert len(calls) == 2


def test_av1_real_config_builds_train_and_val(tmp_path, sample_dir):
    # the real config, on a folder with the shipped split ids replaced by the 5 sample files
    dm = datamodule_from_config("av1_real", tmp_path / "cache", root=str(sample_dir),
                                preprocess_workers=0)
    ids = json.loads((av1.SPLITS_DIR / "av1_real.json").read_text())
    assert len(ids["train"]) == 2600 and len(ids["val"]) == 400 and not set(ids["train"]) & set(ids["val"])
    assert dm.source.configs.keys() == {"train", "val"} and dm.splits["test"] == "val"
    with pytest.raises(FileNotFoundError, match=r"files of split 'train' listed in av1_real are missing"):
        dm.prepare_data()


@pytest.mark.slow
def test_dev_archive_throughput(tmp_path):
    """All 3,000 real sequences from the archive; prints scenes/s per worker count."""
    archive = shared("argoverse1_dev", "argoverse1_dev.tar.xz")
    for workers in (1, 2):
        dm = datamodule_from_config("av1_real", tmp_path / f"cache{workers}", root=str(archive),
                                    preprocess_workers=workers)
        dm.source.extract_dir = str(tmp_path / "extracted")
        dm.source.files_per_unit = 32
        dm.source.split_files("train")  # unpack outside the timing
        started = time.perf_counter()
        dm.prepare_data()
        elapsed = time.perf_counter() - started
        dm.setup("fit")
        n = len(dm.datasets["train"]) + len(dm.datasets["val"])
        assert n == 3000
        print(f"av1_real: {n} scenes with {workers} worker(s) in {elapsed:.2f} s = {n / elapsed:.0f}/s")


@pytest.mark.slow
def test_dev_archive_fast_parse_matches_the_tokeniser(tmp_path):
    """All 3,000 real sequences: the pyarrow path takes every one, bit for bit as the tokeniser."""
    archive = shared("argoverse1_dev", "argoverse1_dev.tar.xz")
    with tarfile.open(archive) as tar:
        tar.extractall(tmp_path, filter="data")
    files = sorted((tmp_path / "argoverse1" / "data").glob("*.csv"))
    assert len(files) == 3000
    for path in files:
        assert took_fast_path(path), path
        assert_same_sequence(read_sequence(path), read_sequence(path, fast=False))
