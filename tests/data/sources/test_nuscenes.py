"""nuScenes reader on `tests/fixtures/nuscenes`, a miniature v1.0-mini database in the official
layout (written by `tests/fixtures/make_nuscenes.py`), checked against nuscenes-devkit 1.2.0.

The devkit is not a dev dependency: it pins numpy < 2 (this project runs on numpy 2) and pulls
opencv, scikit-learn, shapely and pycocotools. The comparisons with it run wherever it imports
(`pip install --no-deps nuscenes-devkit==1.2.0 pyquaternion cachetools opencv-python-headless
scikit-learn` is enough for the parts used here) and skip otherwise; the same checks also run
against `ChainWalk`, the devkit's PredictHelper walk written out over the raw tables.
"""

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _realdata import FIXTURES, datamodule_from_config

from mfp.data.batch import AGENT_TYPES
from mfp.data.frames import to_global_frame
from mfp.data.sources._inputs import InputError
from mfp.data.sources.nuscenes import NuScenesSource, quaternion_yaw
from mfp.data.sources.nuscenes_splits import (
    NUM_IN_TRAIN_VAL,
    challenge_scenes,
    challenge_tokens,
    read_prediction_scenes,
    scene_lists,
)
from mfp.data.tracks import finite_difference_velocity

ROOT = FIXTURES / "nuscenes"
VERSION = "v1.0-mini"
PREDICTION_SCENES = ROOT / "maps" / "prediction" / "prediction_scenes.json"
MINI_SCENES = {"train": ["scene-0061", "scene-0655"], "val": ["scene-0103", "scene-0916"]}


def _generator():
    spec = importlib.util.spec_from_file_location("make_nuscenes", FIXTURES / "make_nuscenes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


make_nuscenes = _generator()


def tok(scene: str, agent: str, k: int) -> str:
    """The challenge token of fixture agent `agent` at sample k of `scene`."""
    t = make_nuscenes.token
    return f"{t('instance', scene, agent)}_{t('sample', scene, k)}"


def listed(*scenes: str) -> list[str]:
    table = json.loads(PREDICTION_SCENES.read_text())
    return [t for s in scenes for t in table[s]]


def devkit():
    return pytest.importorskip("nuscenes", exc_type=ImportError, reason="nuscenes-devkit does "
                               "not import here (it pins numpy < 2); the comparison runs where "
                               "it does")


class ChainWalk:
    """PredictHelper's walk (nuscenes/prediction/helper.py, `_iterate`) over the raw tables: from
    the token's annotation along the instance's `prev` / `next` links, keeping annotations less
    than `seconds` + 0.15 s away, at most 2 per second; positions in the global frame."""

    def __init__(self, root: Path):
        tables = root / VERSION
        self.time = {r["token"]: r["timestamp"]
                     for r in json.loads((tables / "sample.json").read_text())}
        anns = json.loads((tables / "sample_annotation.json").read_text())
        self.ann = {r["token"]: r for r in anns}
        self.by_key = {(r["instance_token"], r["sample_token"]): r for r in anns}

    def get_sample_annotation(self, instance: str, sample: str) -> dict:
        return self.by_key[(instance, sample)]

    def _walk(self, instance, sample, seconds, direction):
        r, t0, out = self.by_key[(instance, sample)], self.time[sample], []
        while r[direction] and len(out) < int(2 * seconds):
            r = self.ann[r[direction]]
            if abs(self.time[r["sample_token"]] - t0) / 1e6 >= seconds + 0.15:
                break
            out.append(r["translation"][:2])
        return np.array(out, np.float64).reshape(-1, 2)

    def get_past_for_agent(self, instance, sample, seconds, in_agent_frame):
        assert not in_agent_frame
        return self._walk(instance, sample, seconds, "prev")

    def get_future_for_agent(self, instance, sample, seconds, in_agent_frame):
        assert not in_agent_frame
        return self._walk(instance, sample, seconds, "next")


def helpers(root: Path = ROOT) -> list:
    """ChainWalk, plus the devkit's PredictHelper on the same database where the devkit imports."""
    out = [ChainWalk(root)]
    try:
        from nuscenes import NuScenes
        from nuscenes.prediction import PredictHelper
    except ImportError:
        return out
    return out + [PredictHelper(NuScenes(version=VERSION, dataroot=str(root), verbose=False))]


def global_past_future(scene) -> tuple[np.ndarray, np.ndarray]:
    """The target's observed past (most recent first, as the devkit lists it) and its future,
    both mapped back to the global frame."""
    hist = to_global_frame(scene.hist[0, :, :2].astype(np.float64), scene.origin, scene.heading)
    fut = to_global_frame(scene.fut[0].astype(np.float64), scene.origin, scene.heading)
    return hist[:-1][scene.hist_mask[0, :-1]][::-1], fut[scene.fut_mask[0]]


def global_cv_check(helper, record: dict, dt: float, window: int) -> None:
    """A constant-velocity submission record is in the global frame: every mode is a ray of
    equal steps from the target's current global position, and where `helper`'s past fixes the
    velocity (no past, or 4 consecutive samples) the step is the mean velocity of the last
    `window` steps (`mfp.model.baselines.ConstantVelocity`) times dt."""
    instance, sample = record["instance"], record["sample"]
    now = np.asarray(helper.get_sample_annotation(instance, sample)["translation"][:2], np.float64)
    past = helper.get_past_for_agent(instance, sample, seconds=2, in_agent_frame=False)
    past = np.asarray(past, np.float64).reshape(-1, 2)
    pred = record["prediction"]  # [K, T_f, 2]
    step = pred[:, :1] - now
    np.testing.assert_allclose(pred, now + step * np.arange(1, pred.shape[1] + 1)[:, None],
                               atol=1e-3)
    if len(past) in (0, 4):  # a gap would hide in a shorter past: only these fix the grid
        track = np.concatenate([past[::-1], now[None]])
        v = finite_difference_velocity(track, np.ones(len(track), bool), dt)[-window:].mean(0)
        np.testing.assert_allclose(step[:, 0], np.broadcast_to(v * dt, step[:, 0].shape),
                                   atol=1e-3)


@pytest.fixture
def db(tmp_path):
    """A copy of the fixture database that a test may change."""
    return Path(shutil.copytree(ROOT, tmp_path / "nuscenes"))


# ----------------------------------------------------------------------------- the fixture
def test_fixture_is_what_its_script_writes(tmp_path):
    fresh = make_nuscenes.write(tmp_path / "fresh")
    files = sorted(p.relative_to(ROOT) for p in ROOT.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(fresh) for p in fresh.rglob("*") if p.is_file())
    for rel in files:
        assert (ROOT / rel).read_bytes() == (fresh / rel).read_bytes(), rel


def test_the_devkit_loads_the_fixture_as_a_v1_0_mini_release():
    from_devkit = devkit()
    nusc = from_devkit.NuScenes(version=VERSION, dataroot=str(ROOT), verbose=False)
    names = [s["name"] for s in nusc.scene]
    assert names == MINI_SCENES["train"] + MINI_SCENES["val"]
    mini = set(scene_lists()["mini_train"] + scene_lists()["mini_val"])
    assert set(names) <= mini
    for scene in nusc.scene:  # every scene's sample chain, as the devkit walks it
        token, n = scene["first_sample_token"], 0
        while token:
            sample = nusc.get("sample", token)
            assert sample["scene_token"] == scene["token"] and "LIDAR_TOP" in sample["data"]
            token, n = sample["next"], n + 1
        assert n == scene["nbr_samples"]
    for inst in nusc.instance:  # every instance's annotation chain
        token, n = inst["first_annotation_token"], 0
        while token:
            ann = nusc.get("sample_annotation", token)
            assert ann["instance_token"] == inst["token"]
            token, n = ann["next"], n + 1
        assert n == inst["nbr_annotations"]
    assert {log["map_token"] for log in nusc.log} == {m["token"] for m in nusc.map}


# ----------------------------------------------------------------------------- splits
def test_scene_lists_are_the_devkits():
    devkit()
    from nuscenes.eval.prediction import splits as prediction_splits
    from nuscenes.utils.splits import create_splits_scenes

    assert scene_lists() == create_splits_scenes()
    assert NUM_IN_TRAIN_VAL == prediction_splits.NUM_IN_TRAIN_VAL


def test_challenge_scenes_follow_the_devkits_rules():
    lists = scene_lists()
    assert {k: len(v) for k, v in lists.items() if k in ("train", "val", "test", "mini_train",
                                                            "mini_val")} == \
        {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}
    assert challenge_scenes("train_val") == lists["train"][:200]
    assert challenge_scenes("train") == lists["train"][200:]
    assert challenge_scenes("val") == lists["val"]
    assert set(lists["mini_train"] + lists["mini_val"]) <= set(lists["train"] + lists["val"])
    with pytest.raises(ValueError, match="'test' is not a challenge split"):
        challenge_scenes("test")


def test_challenge_tokens_match_the_devkit_on_every_split(tmp_path):
    devkit()
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    lists = scene_lists()
    # scenes of every list and both sides of the train_val / train boundary, keyed in an order
    # unlike the lists' (the split follows the lists), one without tokens, one in no list
    chosen = (lists["train"][::37] + lists["train"][199:201] + lists["val"][::11]
              + lists["test"][:3] + ["scene-9999"] + lists["mini_train"] + lists["mini_val"])
    table = {s: [f"inst{j}_{s}" for j in range(1 + i % 3)] for i, s in enumerate(chosen)}
    table[lists["train"][37]] = []
    table = dict(sorted(table.items(), reverse=True))
    path = tmp_path / "maps" / "prediction" / "prediction_scenes.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(table))
    for name in ("train", "train_val", "val", "mini_train", "mini_val"):
        expected = get_prediction_challenge_split(name, dataroot=str(tmp_path))
        assert expected and challenge_tokens(read_prediction_scenes(path), name) == expected, name


def test_version_alone_selects_the_mini_splits():
    src = NuScenesSource(root=ROOT, version=VERSION)
    assert src.split_names == {"train": "mini_train", "val": "mini_val", "test": "mini_val"}
    assert src.tokens("train") == listed(*MINI_SCENES["train"])
    assert src.tokens("val") == src.tokens("test") == listed(*MINI_SCENES["val"])
    assert NuScenesSource(root=ROOT).split_names == {"train": "train", "val": "train_val",
                                                     "test": "val"}
    with pytest.raises(ValueError, match="v1.0-test.*set data.source.splits"):
        NuScenesSource(root=ROOT, version="v1.0-test")


def test_the_mini_splits_are_the_devkits():
    devkit()
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    src = NuScenesSource(root=ROOT, version=VERSION)
    for split in ("train", "val", "test"):
        assert src.tokens(split) == get_prediction_challenge_split(src.split_names[split],
                                                                   dataroot=str(ROOT))


def test_scenes_the_version_lacks_are_named_or_skipped(db):
    # challenge train_val takes scene-0061 (in v1.0-mini) and scene-0001 (in the split file only)
    src = NuScenesSource(root=db, version=VERSION, splits={"train": "train_val"})
    with pytest.raises(InputError, match=r"v1.0-mini/scene.json: lacks scene 'scene-0001', whose "
                                         r"2 tokens challenge split 'train_val'"):
        src.work_units("train")
    skipping = NuScenesSource(root=db, version=VERSION, splits={"train": "train_val"},
                              on_error="skip", skip_report_dir=str(db / "skipped"))
    assert [t for unit in skipping.work_units("train") for t in unit] == listed("scene-0061")
    report = skipping.skip_report("train")
    assert len(report) == 1 and "scene scene-0001" in report[0]["file"]
    # the challenge's train (the scenes after the first 200) holds scene-0655 in this database
    assert NuScenesSource(root=db, version=VERSION, splits={"train": "train"}).tokens("train") \
        == listed("scene-0655")


def test_a_split_file_keyed_by_split_or_malformed_is_refused(db):
    path = db / "maps" / "prediction" / "prediction_scenes.json"
    src = NuScenesSource(root=db, version=VERSION)
    path.write_text(json.dumps({"mini_train": listed("scene-0061"), "mini_val": []}))
    with pytest.raises(InputError, match="keyed by challenge split .* not by scene name"):
        src.tokens("train")
    path.write_text(json.dumps({"scene-0061": "abc_def"}))
    with pytest.raises(InputError, match="field 'scene-0061' maps to 'abc_def'"):
        src.tokens("train")
    path.write_text("[")
    with pytest.raises(InputError, match="prediction_scenes.json: is not valid JSON"):
        src.tokens("train")


# ----------------------------------------------------------------------------- scenes
@pytest.mark.parametrize("split", ["train", "val"])
def test_past_and_future_match_the_devkits_walk(split):
    src = NuScenesSource(root=ROOT, version=VERSION)
    tokens = src.tokens(split)
    scenes = src.load_unit(split, tuple(tokens))
    assert [s.scene_id for s in scenes] == tokens
    for helper in helpers():
        for token, scene in zip(tokens, scenes):
            scene.validate()
            instance, sample = token.split("_")
            past, fut = global_past_future(scene)
            np.testing.assert_allclose(past, helper.get_past_for_agent(
                instance, sample, seconds=2, in_agent_frame=False).reshape(-1, 2), atol=2e-3)
            np.testing.assert_allclose(fut, helper.get_future_for_agent(
                instance, sample, seconds=6, in_agent_frame=False), atol=2e-3)
            current = helper.get_sample_annotation(instance, sample)
            np.testing.assert_allclose(scene.origin, current["translation"][:2], atol=1e-6)
            assert scene.heading == pytest.approx(quaternion_yaw(current["rotation"]))


def test_neighbours_are_the_sample_agents_nearest_first():
    src = NuScenesSource(root=ROOT, version=VERSION)
    car = src.load_unit("train", (tok("scene-0061", "car_left", 4),))[0]
    types = [AGENT_TYPES[t] for t in car.agent_type]
    # the cone is annotated but not an agent; the van joined at sample 3, so 2 history steps
    assert types[0] == "vehicle" and sorted(types[1:]) == ["pedestrian", "vehicle", "vehicle"]
    dist = np.hypot(car.hist[1:, -1, 0], car.hist[1:, -1, 1])
    assert (np.diff(dist) >= 0).all()
    assert sorted(car.hist_mask[1:].sum(1).tolist()) == [2, 5, 5]
    near = NuScenesSource(root=ROOT, version=VERSION, radius=10.0).load_unit(
        "train", (tok("scene-0061", "car_left", 4),))[0]
    assert 1 <= near.num_agents < car.num_agents
    # a missed annotation is a masked step, the others keep their times
    gap = src.load_unit("train", (tok("scene-0655", "car_gap", 7),))[0]
    np.testing.assert_array_equal(gap.hist_mask[0], [True, True, True, False, True])
    # a vehicle first seen at the token's sample has only its current step
    late = src.load_unit("train", (tok("scene-0061", "van_late", 3),))[0]
    np.testing.assert_array_equal(late.hist_mask[0], [False] * 4 + [True])
    # two-wheelers are cyclists
    moto = src.load_unit("train", (tok("scene-0655", "bus", 5),))[0]
    assert "cyclist" in [AGENT_TYPES[t] for t in moto.agent_type]


def test_quaternion_yaw():
    for yaw in (-3.0, -0.5, 0.0, 1.0, 3.1):
        assert quaternion_yaw(make_nuscenes.yaw_quaternion(yaw)) == pytest.approx(yaw, abs=1e-7)


def test_bad_tokens_and_missing_tables_are_named(db):
    src = NuScenesSource(root=db, version=VERSION)
    sample = tok("scene-0061", "car_left", 3).split("_")[1]
    with pytest.raises(InputError, match=rf"token 'nobody_{sample}' has no annotation"):
        src.load_unit("train", (f"nobody_{sample}",))
    with pytest.raises(InputError, match=r"no annotation 12 samples ahead"):
        src.load_unit("train", (tok("scene-0061", "car_left", 10),))
    skipping = NuScenesSource(root=db, version=VERSION, on_error="skip",
                              skip_report_dir=str(db / "skipped"))
    got = skipping.load_unit("train", (f"nobody_{sample}",) + skipping.work_units("train")[0])
    assert len(got) == len(listed(*MINI_SCENES["train"]))
    assert len(skipping.skip_report("train")) == 1
    (db / VERSION / "instance.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"lacks instance.json.*data.root"):
        src.work_units("train")
    with pytest.raises(FileNotFoundError, match=r"v1.0-trainval does not exist"):
        NuScenesSource(root=db).work_units("train")
    with pytest.raises(ValueError, match=r"'mini' is not a challenge split"):
        NuScenesSource(root=db, splits={"train": "mini"})


def test_nuscenes_config_with_the_version_alone(tmp_path):
    dm = datamodule_from_config("nuscenes", tmp_path / "cache", root=str(ROOT),
                                source={"version": VERSION}, preprocess_workers=2)
    assert dm.convention == "nuscenes" and dm.ks == [5, 10] and dm.num_modes == 10
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader())).validate()
    assert batch.hist.shape[2:] == (5, 4) and batch.fut.shape[2] == 12
    assert len(dm.datasets["train"]) == len(listed(*MINI_SCENES["train"]))
    assert len(dm.datasets["val"]) == len(listed(*MINI_SCENES["val"]))
