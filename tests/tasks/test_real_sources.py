"""Every real data source trains end to end through `python -m mfp.run` on its fixtures, and
predict writes the data set's submission file."""

import json
import sys
from pathlib import Path

import pytest

from mfp.run import run

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "data" / "sources"))
from test_argoverse import synthetic_rows, write_csv  # noqa: E402
from test_nuscenes import ROOT as NUSCENES_MINI  # noqa: E402
from test_nuscenes import global_cv_check, helpers  # noqa: E402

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


# the v1.0-mini database in the official layout: the version alone picks the mini splits
NUSCENES = ["data=nuscenes", f"data.root={NUSCENES_MINI}", "data.source.version=v1.0-mini"]


def test_nuscenes_mini_trains_and_evaluates_with_the_version_alone(compose_cfg, tmp_path):
    run(compose_cfg(NUSCENES))
    m = metrics(tmp_path / "run")
    assert {"val/minADE_5", "val/minADE_10", "val/MR_10"} <= set(m["val"])
    assert "test/minADE_10" in m["test"]
    run(compose_cfg(NUSCENES + ["task=eval", f"ckpt_path={m['best_checkpoint']}"],
                    output=tmp_path / "eval"))
    e = metrics(tmp_path / "eval")
    assert e["val"] == m["val"] and e["test"] == m["test"]


def test_nuscenes_k5_preset_trains_five_modes_and_records_the_expert_reduction(compose_cfg,
                                                                               tmp_path, caplog):
    with caplog.at_level("WARNING", logger="mfp.model.frequency"):
        run(compose_cfg(NUSCENES + ["+experiment=nuscenes_k5"] + FAST))
    m = metrics(tmp_path / "run")
    assert "val/minADE_5" in m["val"] and "val/minADE_10" not in m["val"]
    # T_h = 5 has two non-DC frequency bins: the 3 configured experts become 2, said out loud
    assert m["filter_experts"] == 2
    assert any("3 experts configured" in r.getMessage() for r in caplog.records)
    ckpt_free = compose_cfg(NUSCENES + ["+experiment=nuscenes_k5"])
    assert ckpt_free.data.num_modes == 5 and ckpt_free.data.main_metric == "val/minADE_5"


def test_nuscenes_mini_predict_submits_every_mini_val_token_in_the_global_frame(compose_cfg,
                                                                                 tmp_path):
    from mfp.data.sources.nuscenes import NuScenesSource
    from mfp.data.writers import read_nuscenes_json

    cfg = compose_cfg(NUSCENES + ["task=predict", "model=cv"])
    run(cfg)
    sub = read_nuscenes_json(metrics(tmp_path / "run")["submission"])
    mini_val = NuScenesSource(root=NUSCENES_MINI, version="v1.0-mini",
                              splits={"val": "mini_val"}).tokens("val")
    assert sorted(f"{r['instance']}_{r['sample']}" for r in sub) == sorted(mini_val)
    try:
        from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    except ImportError:  # nuscenes-devkit is optional (it pins numpy < 2)
        pass
    else:
        assert mini_val == get_prediction_challenge_split("mini_val", dataroot=str(NUSCENES_MINI))
    for helper in helpers():  # the raw tables' walk, and the devkit's PredictHelper where it imports
        for r in sub:
            assert r["prediction"].shape == (10, 12, 2)
            global_cv_check(helper, r, dt=0.5, window=cfg.model.net.window)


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
    # Social-GAN's per-window best-of-20 beside the per-pedestrian one, and never below it
    assert val["val/minADE_20_window"] >= val["val/minADE_20"] - 1e-6
    assert val["val/minFDE_20_window"] >= val["val/minFDE_20"] - 1e-6
