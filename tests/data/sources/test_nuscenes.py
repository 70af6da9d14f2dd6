"""nuScenes reader on a miniature database in the official v1.0 schema, generated here."""

import json
import math

import numpy as np
import pytest
from _realdata import datamodule_from_config

from mfp.data.batch import AGENT_TYPES
from mfp.data.frames import to_global_frame
from mfp.data.sources._inputs import InputError
from mfp.data.sources.nuscenes import NuScenesSource, quaternion_yaw

VERSION = "v1.0-mini"
# instance -> (category, first sample index, last sample index, start xy, velocity xy per s)
AGENTS = {
    "car": ("vehicle.car", 0, 24, (600.0, 1600.0), (8.0, 1.0)),
    "ped": ("human.pedestrian.adult", 2, 24, (605.0, 1603.0), (0.0, 1.2)),
    "bike": ("vehicle.bicycle", 6, 20, (590.0, 1598.0), (4.0, 0.0)),
    "cone": ("movable_object.trafficcone", 0, 24, (601.0, 1601.0), (0.0, 0.0)),
    "far": ("vehicle.truck", 0, 24, (900.0, 1900.0), (1.0, 0.0)),
}


def tok(kind, *parts):
    return kind + "-" + "-".join(str(p) for p in parts)


def yaw_quaternion(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def position(name, k):
    _, _, _, start, vel = AGENTS[name]
    t = 0.5 * k
    wiggle = 0.05 * math.sin(k)  # not a straight line, so the frame is exercised
    return [start[0] + vel[0] * t + wiggle, start[1] + vel[1] * t, 1.0]


def make_db(root, n_samples=25):
    """One log, one scene of `n_samples` samples at 2 Hz, the AGENTS above annotated."""
    tables = {name: [] for name in ("sample", "sample_annotation", "instance", "category",
                                    "scene", "log")}
    tables["log"].append({"token": "log-0", "logfile": "n015-mini", "vehicle": "n015",
                          "date_captured": "2018-07-24", "location": "singapore-onenorth"})
    samples = [tok("sample", k) for k in range(n_samples)]
    tables["scene"].append({"token": "scene-0", "log_token": "log-0", "nbr_samples": n_samples,
                            "first_sample_token": samples[0], "last_sample_token": samples[-1],
                            "name": "scene-0001", "description": "generated"})
    for k, s in enumerate(samples):
        tables["sample"].append({"token": s, "timestamp": 1532402927647951 + 500000 * k,
                                 "prev": samples[k - 1] if k else "",
                                 "next": samples[k + 1] if k + 1 < n_samples else "",
                                 "scene_token": "scene-0"})
    categories = sorted({c for c, *_ in AGENTS.values()})
    for c in categories:
        tables["category"].append({"token": tok("cat", c), "name": c, "description": c})
    for name, (cat, first, last, _, vel) in AGENTS.items():
        anns = [tok("ann", name, k) for k in range(first, last + 1)]
        tables["instance"].append({"token": name, "category_token": tok("cat", cat),
                                   "nbr_annotations": len(anns), "first_annotation_token": anns[0],
                                   "last_annotation_token": anns[-1]})
        for i, k in enumerate(range(first, last + 1)):
            tables["sample_annotation"].append({
                "token": anns[i], "sample_token": samples[k], "instance_token": name,
                "attribute_tokens": [], "visibility_token": "4",
                "translation": position(name, k), "size": [1.9, 4.5, 1.6],
                "rotation": yaw_quaternion(math.atan2(vel[1], vel[0]) + 0.01 * k),
                "prev": anns[i - 1] if i else "", "next": anns[i + 1] if i + 1 < len(anns) else "",
                "num_lidar_pts": 10, "num_radar_pts": 1})
    (root / VERSION).mkdir(parents=True)
    for name, rows in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows))
    challenge = {
        "mini_train": [f"car_{samples[4]}", f"car_{samples[8]}", f"ped_{samples[8]}"],
        "mini_val": [f"bike_{samples[7]}", f"car_{samples[12]}"],
        "train": [], "train_val": [], "val": [],
    }
    (root / "maps" / "prediction").mkdir(parents=True)
    (root / "maps" / "prediction" / "prediction_scenes.json").write_text(json.dumps(challenge))
    return root


SPLITS = {"train": "mini_train", "val": "mini_val"}


@pytest.fixture
def db(tmp_path):
    return make_db(tmp_path / "nuscenes")


def source(root, **kw):
    return NuScenesSource(root=root, version=VERSION, splits=SPLITS, **kw)


def test_past_and_future_match_the_generated_annotations(db):
    src = source(db)
    scenes = src.load_unit("train", src.work_units("train")[0])
    assert [s.scene_id for s in scenes] == ["car_sample-4", "car_sample-8", "ped_sample-8"]
    for s, (name, k) in zip(scenes, [("car", 4), ("car", 8), ("ped", 8)]):
        s.validate()
        first = AGENTS[name][1]
        hist = to_global_frame(s.hist[0, :, :2].astype(np.float64), s.origin, s.heading)
        steps = range(k - 4, k + 1)
        expect = np.array([position(name, j)[:2] for j in steps])
        observed = np.array([j >= first for j in steps])
        np.testing.assert_array_equal(s.hist_mask[0], observed)
        np.testing.assert_allclose(hist[observed], expect[observed], atol=1e-3)
        fut = to_global_frame(s.fut[0].astype(np.float64), s.origin, s.heading)
        np.testing.assert_allclose(fut, [position(name, j)[:2] for j in range(k + 1, k + 13)],
                                   atol=1e-3)
        # heading: the box yaw at the current sample
        vel = AGENTS[name][4]
        assert s.heading == pytest.approx(math.atan2(vel[1], vel[0]) + 0.01 * k)
    car = scenes[1]
    # neighbours: the agents of the sample (cones are not agents), nearest first
    types = [AGENT_TYPES[t] for t in car.agent_type]
    assert types[0] == "vehicle" and sorted(types[1:]) == ["cyclist", "pedestrian", "vehicle"]
    dist = np.hypot(car.hist[1:, -1, 0], car.hist[1:, -1, 1])
    assert (np.diff(dist) >= 0).all()
    # the bicycle appears at sample 6: at the car's current sample 8 only 3 history steps
    bike = types.index("cyclist")
    np.testing.assert_array_equal(car.hist_mask[bike], [False, False, True, True, True])
    near = source(db, radius=40.0).load_unit("train", ("car_sample-8",))[0]
    assert near.num_agents == 3  # the truck 300 m away is out of range


def test_quaternion_yaw():
    for yaw in (-3.0, -0.5, 0.0, 1.0, 3.1):
        assert quaternion_yaw(yaw_quaternion(yaw)) == pytest.approx(yaw)


def test_bad_tokens_and_missing_tables_are_named(db):
    src = source(db)
    with pytest.raises(InputError, match=r"token 'nobody_sample-3' has no annotation"):
        src.load_unit("train", ("nobody_sample-3",))
    with pytest.raises(InputError, match=r"no annotation 12 samples ahead"):
        src.load_unit("train", ("car_sample-20",))
    skipping = source(db, on_error="skip", skip_report_dir=str(db / "skipped"))
    units = skipping.work_units("train")
    got = skipping.load_unit("train", ("nobody_sample-3",) + units[0])
    assert len(got) == 3 and len(skipping.skip_report("train")) == 1
    (db / VERSION / "instance.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"lacks instance.json.*data.root"):
        src.work_units("train")
    with pytest.raises(FileNotFoundError, match=r"v1.0-trainval does not exist"):
        NuScenesSource(root=db).work_units("train")
    with pytest.raises(ValueError, match=r"'mini' is not a challenge split"):
        NuScenesSource(root=db, splits={"train": "mini"})


def test_nuscenes_config_end_to_end(tmp_path, db):
    dm = datamodule_from_config("nuscenes", tmp_path / "cache", root=str(db),
                                source={"version": VERSION, "splits": SPLITS},
                                splits={"train": "train", "val": "val", "test": None, "predict": None},
                                preprocess_workers=2)
    assert dm.convention == "nuscenes" and dm.ks == [5, 10] and dm.num_modes == 10
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader())).validate()
    assert batch.hist.shape[2:] == (5, 4) and batch.fut.shape[2] == 12
    assert len(dm.datasets["val"]) == 2


def test_matches_the_devkit_predict_helper(db):
    nuscenes = pytest.importorskip("nuscenes", reason="nuscenes-devkit is not installed "
                                   "(it pins numpy < 2); the comparison runs where it is")
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(nuscenes.NuScenes(version=VERSION, dataroot=str(db), verbose=False))
    src = source(db)
    for token in ["car_sample-4", "car_sample-8", "ped_sample-8", "bike_sample-7"]:
        instance, sample = token.split("_")
        s = src.load_unit("train", (token,))[0]
        past = helper.get_past_for_agent(instance, sample, seconds=2, in_agent_frame=False)
        future = helper.get_future_for_agent(instance, sample, seconds=6, in_agent_frame=False)
        hist = to_global_frame(s.hist[0, :, :2].astype(np.float64), s.origin, s.heading)
        ours_past = hist[:-1][s.hist_mask[0, :-1]][::-1]  # the devkit lists the most recent first
        np.testing.assert_allclose(ours_past, past, atol=1e-3)
        fut = to_global_frame(s.fut[0].astype(np.float64), s.origin, s.heading)
        np.testing.assert_allclose(fut, future, atol=1e-3)
