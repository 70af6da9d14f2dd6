"""Every real data source trains end to end through `python -m mfp.run` on its fixtures, and
predict writes the data set's submission file."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from mfp.run import run

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "data" / "sources"))
from test_argoverse import synthetic_rows, write_csv  # noqa: E402
from test_nuscenes import SPLITS, VERSION, make_db  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
FAST = ["+trainer.fast_dev_run=true", "callbacks=none"]


def metrics(path: Path) -> dict:
    return json.loads((path / "metrics.json").read_text())


def test_argoverse_trains_and_writes_an_h5_submission(compose_cfg, tmp_path):
    root = tmp_path / "av1"
    for split, n, steps in (("train", 3, 50), ("val", 2, 50), ("test_obs", 2, 20)):
        for i in range(n):
            write_csv(root / split / "data" / f"{split[:2]}{i}.csv".replace("te", "9").replace("tr", "1")
                      .replace("va", "5"), synthetic_rows(n_steps=steps))
    data = ["data=argoverse", f"data.root={root}", "data.preprocess_workers=0"]
    run(compose_cfg(data + FAST))
    assert "val/minFDE_6" in metrics(tmp_path / "run")["val"]
    run(compose_cfg(data + ["+experiment=baseline_cv", "task=predict", "data.splits.predict=test"],
                    output=tmp_path / "pred"))
    m = metrics(tmp_path / "pred")
    assert m["num_predictions"] == 2 and m["submission"].endswith("submission.h5")
    from mfp.data.writers import read_argoverse_h5

    sub = read_argoverse_h5(m["submission"])
    assert len(sub) == 2 and all(t.shape == (6, 30, 2) for t, _ in sub.values())


def test_av2_trains_on_the_real_scenario(compose_cfg, tmp_path):
    data = ["data=av2", f"data.root={REPO / 'tests/fixtures/av2'}", "data.preprocess_workers=0",
            "data.splits={train: val, val: val, test: null, predict: val}"]
    run(compose_cfg(data + FAST))
    val = metrics(tmp_path / "run")["val"]
    assert "val/minFDE_6" in val and "val/minFDE_6/vehicle" in val  # the focal agent's type
    run(compose_cfg(data + ["+experiment=baseline_cv", "task=predict"], output=tmp_path / "pred"))
    assert metrics(tmp_path / "pred")["submission"].endswith("submission.parquet")


def test_nuscenes_trains_on_a_generated_mini_database(compose_cfg, tmp_path):
    db = make_db(tmp_path / "nuscenes")
    data = ["data=nuscenes", f"data.root={db}", f"data.source.version={VERSION}",
            f"data.source.splits={{train: {SPLITS['train']}, val: {SPLITS['val']}}}",
            "data.splits={train: train, val: val, test: null, predict: val}",
            "data.preprocess_workers=0"]
    run(compose_cfg(data + FAST + ["model.net.patch_len=2", "model.net.patch_stride=1"]))
    assert {"val/minADE_5", "val/minADE_10", "val/MR_10"} <= set(metrics(tmp_path / "run")["val"])
    run(compose_cfg(data + ["+experiment=baseline_cv", "task=predict"], output=tmp_path / "pred"))
    sub = json.loads(Path(metrics(tmp_path / "pred")["submission"]).read_text())
    assert sub and np.asarray(sub[0]["prediction"]).shape == (10, 12, 2)


def test_ethucy_trains_on_a_real_fold(compose_cfg, tmp_path):
    if not (SHARED / "eth_ucy_sgan_splits").exists():
        pytest.skip("../shared/data/eth_ucy_sgan_splits is absent (CI lays it beside the clone)")
    data = ["+experiment=ethucy", f"data.root={SHARED / 'eth_ucy_sgan_splits'}", "data.fold=hotel",
            "data.preprocess_workers=0", "data.splits={train: test, val: test, test: null, predict: null}"]
    run(compose_cfg(data + FAST))
    val = metrics(tmp_path / "run")["val"]
    # breakdowns: every target is a pedestrian, and the manoeuvres come from the ground truth
    assert "val/minADE_20" in val and "val/minADE_20/pedestrian" in val
    assert "val/minADE_20/vehicle" not in val
    assert any(f"val/minADE_20/{m}" in val for m in ("straight", "left_turn", "right_turn", "stationary"))
