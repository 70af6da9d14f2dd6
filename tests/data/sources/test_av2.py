import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from _realdata import FIXTURES, datamodule_from_config

from mfp.data.batch import AGENT_TYPES
from mfp.data.frames import to_global_frame
from mfp.data.sources._inputs import InputError
from mfp.data.sources.av2 import Av2Source, read_scenario

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
FILE = FIXTURES / "av2" / "val" / SCENARIO / f"scenario_{SCENARIO}.parquet"


def test_focal_track_matches_the_raw_parquet():
    src = Av2Source(root=FIXTURES / "av2", splits={"val": "val"})
    (scene,) = src.load_unit("val", src.work_units("val")[0])
    scene.validate()
    t = pq.read_table(FILE)
    focal = t.filter(pc.equal(t["track_id"], "138951")).sort_by("timestep")
    xy = np.stack([focal["position_x"].to_numpy(), focal["position_y"].to_numpy()], -1)
    assert scene.scene_id == f"{SCENARIO}/138951" and len(xy) == 110
    np.testing.assert_allclose(scene.origin, xy[49], atol=1e-9)
    back = to_global_frame(scene.hist[0, :, :2].astype(np.float64), scene.origin, scene.heading)
    np.testing.assert_allclose(back, xy[:50], atol=1e-3)
    fut = to_global_frame(scene.fut[0].astype(np.float64), scene.origin, scene.heading)
    np.testing.assert_allclose(fut, xy[50:], atol=1e-3)
    assert scene.hist.shape == (scene.num_agents, 50, 4) and scene.fut.shape[1] == 60
    # neighbours: observed at timestep 49 within 50 m of the focal track, nearest first
    now = t.filter(pc.equal(t["timestep"], 49)).to_pydict()
    d = {tid: np.hypot(x - xy[49, 0], y - xy[49, 1]) for tid, x, y in
         zip(now["track_id"], now["position_x"], now["position_y"]) if tid != "138951"}
    within = sorted(v for v in d.values() if v <= 50.0)
    dist = np.hypot(scene.hist[1:, -1, 0], scene.hist[1:, -1, 1])
    np.testing.assert_allclose(dist, within, atol=1e-3)
    types = {AGENT_TYPES[i] for i in scene.agent_type}
    assert "vehicle" in types and types <= set(AGENT_TYPES)


def test_unlabelled_split_drops_the_future():
    scene = read_scenario(FILE, Av2Source.timing, False, None, None)
    assert scene.fut is None and scene.hist.shape[1] == 50


@pytest.mark.parametrize("case,match", [
    ("missing column", r"field 'position_y' is missing"),
    ("no focal", r"focal_track_id.*expected one track id"),
    ("focal late", r"focal track '138951' has no row at the current timestep 49"),
    ("duplicate", r"field 'timestep' repeats timestep"),
])
def test_malformed_scenarios_raise_naming_file_and_column(tmp_path, case, match):
    t = pq.read_table(FILE)
    if case == "missing column":
        t = t.drop_columns(["position_y"])
    elif case == "no focal":
        t = t.set_column(t.schema.get_field_index("focal_track_id"), "focal_track_id",
                         pa.array(["nope"] * t.num_rows))
    elif case == "focal late":
        keep = pc.or_(pc.not_equal(t["track_id"], "138951"), pc.greater(t["timestep"], 49))
        t = t.filter(keep)
    elif case == "duplicate":
        t = pa.concat_tables([t, t.slice(0, 1)])
    path = tmp_path / "val" / "x" / "scenario_x.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(t, path)
    with pytest.raises(InputError, match=match) as err:
        read_scenario(path, Av2Source.timing, True, 50.0, 64)
    assert str(path) in str(err.value)


def test_av2_config_end_to_end(tmp_path):
    dm = datamodule_from_config("av2", tmp_path / "cache", root=str(FIXTURES / "av2"),
                                splits={"train": "val", "val": "val", "test": None, "predict": None},
                                preprocess_workers=0)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader())).validate()
    assert batch.hist.shape[2:] == (50, 4) and batch.fut.shape[2] == 60
    assert dm.convention == "argoverse" and dm.ks == [1, 6]
    with pytest.raises(FileNotFoundError, match=r"no scenario_\*.parquet files under .*train"):
        Av2Source(root=FIXTURES / "av2").work_units("train")
