import numpy as np
import pytest

from mfp.data.batch import AGENT_TYPES, MANEUVERS
from mfp.data.sources.synthetic import PRESETS, SyntheticConfig, SyntheticGenerator, SyntheticSource


def gen(preset="argoverse", n=512, seed=0, split="train", **kw):
    cfg = SyntheticConfig(preset=preset, num_scenes=n, seed=seed, chunk_size=256, **kw)
    g = SyntheticGenerator(cfg, split)
    return [s for i in range(-(-n // 256)) for s in g.chunk(i)]


@pytest.fixture(scope="module")
def scenes():
    return gen(n=768)


def test_same_seed_gives_identical_scenes():
    a, b = gen(n=256, seed=3), gen(n=256, seed=3)
    for x, y in zip(a, b):
        assert x.scene_id == y.scene_id
        assert np.array_equal(x.hist, y.hist) and np.array_equal(x.fut, y.fut)
        assert np.array_equal(x.hist_mask, y.hist_mask) and x.maneuver == y.maneuver


def test_different_seeds_and_splits_differ():
    a, b = gen(n=64, seed=1), gen(n=64, seed=2)
    c = gen(n=64, seed=1, split="val")
    assert not np.allclose(a[0].fut[0], b[0].fut[0])
    assert not np.allclose(a[0].fut[0], c[0].fut[0])


@pytest.mark.parametrize("preset", ["argoverse", "nuscenes"])
def test_shapes_masks_and_timing_per_preset(preset):
    tm = PRESETS[preset]
    for s in gen(preset, n=256):
        s.validate()
        a = s.num_agents
        assert 1 <= a <= 61
        assert s.hist.shape == (a, tm.t_hist, 4) and s.fut.shape == (a, tm.t_fut, 2)
        assert s.hist_mask[0].all() and s.fut_mask[0].all()  # the target is fully observed
        assert np.allclose(s.hist[0, -1, :2], 0, atol=1e-4)  # origin at the target's current position
    # velocity features are finite differences at the preset's dt: speeds are car-like
    speed = np.array([np.hypot(*s.hist[0, -1, 2:]) for s in gen(preset, n=128)])
    assert 2.0 < np.median(speed) < 20.0


def test_target_heads_along_plus_x():
    """In the target frame the target's recent motion points along +x (heading at t=0)."""
    moving = [s for s in gen(n=256) if np.hypot(*s.hist[0, -1, 2:]) > 3.0]
    vx = np.array([s.hist[0, -1, 2] for s in moving])
    vy = np.array([s.hist[0, -1, 3] for s in moving])
    assert np.median(vx) > 3.0 and np.median(np.abs(vy) / vx) < 0.2


def _jumps(scenes):
    """Consecutive observed steps that jump far more than motion and noise allow."""
    jumps, steps = 0, 0
    for s in scenes:
        xy, m = s.hist[..., :2], s.hist_mask
        d = np.linalg.norm(np.diff(xy, axis=1), axis=-1)
        both = m[:, 1:] & m[:, :-1]
        typical = np.array([np.median(d[i][both[i]]) if both[i].any() else 0.0 for i in range(len(d))])
        jumps += int(((d > typical[:, None] + 0.8) & both).sum())
        steps += int(both.sum())
    return jumps, steps


def test_outliers_occur_at_the_configured_rate():
    # Same seed with and without spikes: the extra jumps are the spikes, each making up to two
    # jumps (into and out of it).
    with_spikes, steps = _jumps(gen(n=512, seed=11, outlier_rate=0.03))
    without, _ = _jumps(gen(n=512, seed=11, outlier_rate=0.0))
    rate = (with_spikes - without) / steps / 2
    assert 0.02 < rate < 0.035, rate
    assert without / steps < 0.005


def test_late_entries_occur_at_the_configured_rate(scenes):
    late = [not s.hist_mask[i, 0] for s in scenes for i in range(1, s.num_agents)]
    assert 0.20 < np.mean(late) < 0.30
    assert all(s.hist_mask[:, -1].any() for s in scenes)


def test_neighbour_counts_cover_the_range(scenes):
    n = np.array([s.num_agents - 1 for s in scenes])
    assert (n == 0).any() and n.max() >= 35
    assert 8 <= np.median(n) <= 20


def test_maneuvers_are_balanced_and_agent_types_varied(scenes):
    m = np.array([s.maneuver for s in scenes])
    turns = np.array([np.sum(m == MANEUVERS.index(x)) for x in ("left_turn", "right_turn")])
    lanes = np.array([np.sum(m == MANEUVERS.index(x)) for x in ("lane_change_left", "lane_change_right")])
    assert abs(turns[0] - turns[1]) < 0.35 * turns.mean()
    assert abs(lanes[0] - lanes[1]) < 0.35 * lanes.mean()
    types = np.concatenate([s.agent_type for s in scenes])
    for name in ("vehicle", "pedestrian", "cyclist"):
        assert (types == AGENT_TYPES.index(name)).mean() > 0.02


def test_futures_are_multimodal_by_maneuver(scenes):
    """Left and right manoeuvres end on opposite sides: the future really branches."""
    end_y = {name: np.median([s.fut[0, -1, 1] for s in scenes if s.maneuver == MANEUVERS.index(name)])
             for name in ("left_turn", "right_turn", "lane_change_left", "lane_change_right")}
    assert end_y["left_turn"] > 1.0 and end_y["right_turn"] < -1.0
    assert end_y["lane_change_left"] > 0.5 and end_y["lane_change_right"] < -0.5


def test_a_braking_leader_changes_the_target_future():
    a = gen(n=256, seed=5, hard_brake_prob=0.0)
    b = gen(n=256, seed=5, hard_brake_prob=1.0)
    # same scenes otherwise; with a braking vehicle ahead some targets travel clearly less far
    da = np.array([s.fut[0, -1, 0] for s in a])
    db = np.array([s.fut[0, -1, 0] for s in b])
    assert np.mean(db < da - 2.0) > 0.1


def test_source_work_units_and_fingerprint():
    src = SyntheticSource(num_scenes={"train": 600, "val": 100}, seed=1, chunk_size=256)
    assert src.work_units("train") == [0, 1, 2]
    scenes = [s for u in src.work_units("train") for s in src.load_unit("train", u)]
    assert len(scenes) == 600 and len({s.scene_id for s in scenes}) == 600
    assert src.fingerprint("train") != src.fingerprint("val")
    assert src.fingerprint("train") != SyntheticSource(num_scenes={"train": 600}, seed=2).fingerprint("train")
    with pytest.raises(ValueError, match="preset"):
        SyntheticSource(preset="kitti")
