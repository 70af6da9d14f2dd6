import builtins
import json

import numpy as np
import pytest

from mfp.data import writers


def predictions(n, k, t, seed=0):
    rng = np.random.default_rng(seed)
    traj = rng.uniform(-3000, 3000, (n, 1, 1, 2)) + np.cumsum(rng.normal(size=(n, k, t, 2)), 2)
    logits = rng.normal(size=(n, k))
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    return traj, probs


def test_argoverse_h5_round_trip_in_the_official_layout(tmp_path):
    h5py = pytest.importorskip("h5py")
    traj, probs = predictions(3, 6, 30)
    ids = ["2645", "17", "100003"]
    path = writers.write_argoverse_h5(tmp_path / "sub" / "av1.h5", ids, traj, probs)
    with h5py.File(path) as f:
        rows = np.asarray(f["argoverse_forecasting"])
        assert f["argoverse_forecasting"].compression == "gzip"
    assert rows.shape == (3 * 6 * 30, 4) and rows.dtype == np.float64
    # the generate_forecasting_h5 layout: [seq_id, x, y, prob], 30 rows per mode, modes in order
    np.testing.assert_array_equal(rows[:180, 0], 2645)
    np.testing.assert_allclose(rows[30:60, 1:3], traj[0, 1].astype(np.float32))
    np.testing.assert_allclose(rows[30:60, 3], probs[0, 1])
    back = writers.read_argoverse_h5(path)
    assert list(back) == [2645, 17, 100003]
    for i, sid in enumerate(back):
        np.testing.assert_allclose(back[sid][0], traj[i], atol=1e-3)  # float32 positions
        np.testing.assert_allclose(back[sid][1], probs[i])


def test_argoverse_h5_without_h5py_says_how_to_install_it(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def no_h5py(name, *args, **kwargs):
        if name == "h5py":
            raise ImportError("No module named 'h5py'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_h5py)
    traj, probs = predictions(1, 6, 30)
    with pytest.raises(ImportError, match=r"pip install h5py"):
        writers.write_argoverse_h5(tmp_path / "x.h5", ["1"], traj, probs)
    assert not (tmp_path / "x.h5").exists()


def test_nuscenes_json_round_trip(tmp_path):
    traj, probs = predictions(2, 10, 12)
    ids = ["inst0_sampleA", "inst1_sampleB"]
    path = writers.write_nuscenes_json(tmp_path / "nu.json", ids, traj, probs)
    raw = json.loads(path.read_text())
    assert set(raw[0]) == {"instance", "sample", "prediction", "probabilities"}
    assert raw[1]["instance"] == "inst1" and raw[1]["sample"] == "sampleB"
    assert np.asarray(raw[0]["prediction"]).shape == (10, 12, 2)
    back = writers.read_nuscenes_json(path)
    for i, r in enumerate(back):
        np.testing.assert_allclose(r["prediction"], traj[i])
        np.testing.assert_allclose(r["probabilities"], probs[i])
    with pytest.raises(ValueError, match=r"not a challenge token"):
        writers.write_nuscenes_json(tmp_path / "bad.json", ["tokenwithoutsample", "b_c"], traj, probs)


def test_av2_parquet_round_trip_in_the_challenge_layout(tmp_path):
    import pyarrow.parquet as pq

    traj, probs = predictions(2, 6, 60)
    ids = ["0a1e6f0a-1817-4a98-b02e-db8c9327d151/138951", "ffff/7"]
    path = writers.write_av2_parquet(tmp_path / "av2.parquet", ids, traj, probs)
    table = pq.read_table(path)
    assert table.column_names == list(writers.AV2_COLUMNS) and table.num_rows == 12
    assert table.column("track_id").to_pylist()[:6] == ["138951"] * 6
    back = writers.read_av2_parquet(path)
    got_traj, got_probs = back["0a1e6f0a-1817-4a98-b02e-db8c9327d151"]["138951"]
    np.testing.assert_allclose(got_traj, traj[0])
    np.testing.assert_allclose(got_probs, probs[0])
    np.testing.assert_allclose(back["ffff"]["7"][0], traj[1])
    with pytest.raises(ValueError, match=r"sum to 2.0+; the challenge requires 1"):
        writers.write_av2_parquet(tmp_path / "bad.parquet", ids, traj, probs * 2)


@pytest.mark.parametrize("bad,match", [
    ("shape", r"traj has shape .* expected \[N, K, 12, 2\]"),
    ("probs", r"probs has shape"),
    ("ids", r"2 scene ids for 3 predictions"),
    ("dup", r"appears more than once"),
    ("nan", r"NaN/inf"),
])
def test_bad_predictions_are_rejected_before_writing(tmp_path, bad, match):
    traj, probs = predictions(3, 5, 12)
    ids = ["a_1", "b_2", "c_3"]
    if bad == "shape":
        traj = traj[:, :, :6]
    elif bad == "probs":
        probs = probs[:, :4]
    elif bad == "ids":
        ids = ids[:2]
    elif bad == "dup":
        ids = ["a_1", "a_1", "c_3"]
    elif bad == "nan":
        traj[1, 2, 3, 0] = np.nan
    with pytest.raises(ValueError, match=match):
        writers.write_nuscenes_json(tmp_path / "out.json", ids, traj, probs)
    assert not (tmp_path / "out.json").exists()


def test_completeness_names_missing_scenes_skipped_inputs_and_refuses_duplicates():
    from mfp.data.writers import completeness

    skipped = [{"file": "/d/9.csv", "reason": "line 2: X is not a number"}]
    report = completeness(["1", "2", "3", "4"], ["3", "1"], skipped)
    assert report == {"count": 3, "ids": ["2", "4"], "skipped_inputs": skipped}
    assert completeness(["1"], ["1"])["count"] == 0
    with pytest.raises(ValueError, match="written twice"):
        completeness(["1", "2"], ["1", "2", "1"])


def test_predictions_npz_is_written_atomically(tmp_path, monkeypatch):
    from mfp.data import writers

    path = tmp_path / "predictions.npz"
    traj, probs = np.zeros((2, 6, 30, 2)), np.full((2, 6), 1 / 6)
    writers.write_predictions_npz(path, ["a", "b"], traj, probs)
    before = path.read_bytes()

    def dies(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", dies)
    with pytest.raises(OSError, match="disk full"):
        writers.write_predictions_npz(path, ["c"], traj[:1], probs[:1])
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]
    assert np.load(path)["scene_id"].tolist() == ["a", "b"]
