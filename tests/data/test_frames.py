import numpy as np
import pytest

from mfp.data.frames import (
    estimate_heading,
    estimate_headings,
    heading_fingerprint,
    rotate_vectors,
    to_global_frame,
    to_global_frame_batch,
    to_target_frame,
)
from mfp.data.tracks import scenes_from_tracks


def test_round_trip_is_exact_at_city_scale():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5000, 5000, (100, 50, 2))
    origin, heading = np.array([4123.37, -2987.11]), 2.71
    back = to_global_frame(to_target_frame(pts, origin, heading), origin, heading)
    assert np.abs(back - pts).max() < 1e-5


def test_target_heading_becomes_plus_x():
    t = np.arange(20) * 0.1
    theta = 0.9
    xy = np.stack([100 + 10 * t * np.cos(theta), -50 + 10 * t * np.sin(theta)], -1)
    h = estimate_heading(xy)
    assert h == pytest.approx(theta, abs=1e-9)
    local = to_target_frame(xy, xy[-1], h)
    assert np.allclose(local[-1], 0)
    assert np.allclose(local[:, 1], 0, atol=1e-9)  # the whole straight track lies on the x axis
    assert (local[:-1, 0] < 0).all()  # the past is behind the target


def test_stationary_target_uses_fallback_not_jitter():
    rng = np.random.default_rng(1)
    xy = np.array([10.0, 20.0]) + 0.05 * rng.standard_normal((20, 2))
    assert estimate_heading(xy, fallback=1.234) == 1.234


def test_heading_ignores_unobserved_and_jittering_last_step():
    xy = np.stack([np.linspace(0, 10, 20), np.zeros(20)], -1)
    xy[-2] = xy[-1] + [0.01, 0.01]  # a tiny last displacement pointing north-east
    mask = np.ones(20, bool)
    mask[:3] = False
    assert estimate_heading(xy, mask) == pytest.approx(0.0, abs=1e-3)


def test_vectorised_heading_matches_scalar():
    rng = np.random.default_rng(2)
    xy = np.cumsum(rng.normal(0.3, 1.0, (50, 20, 2)), axis=1)
    mask = rng.random((50, 20)) > 0.2
    mask[:, -1] = True
    vec = estimate_headings(xy, mask)
    ref = [estimate_heading(xy[i], mask[i]) for i in range(50)]
    assert np.allclose(vec, ref)


@pytest.mark.parametrize("min_dist", [0.5, 2.0, 5.0])
def test_vectorised_heading_matches_scalar_for_every_rule(min_dist):
    """Short, slow and stationary tracks, so every branch of the rule is taken."""
    rng = np.random.default_rng(4)
    speed = rng.choice([0.0, 0.02, 0.2, 1.0, 3.0], (60, 1, 1))
    xy = np.cumsum(speed * rng.normal(0.5, 1.0, (60, 20, 2)), axis=1)
    mask = rng.random((60, 20)) > 0.3
    mask[:, -1] = True
    vec = estimate_headings(xy, mask, min_dist=min_dist, fallback=-7.0)
    ref = [estimate_heading(xy[i], mask[i], min_dist=min_dist, fallback=-7.0) for i in range(60)]
    assert np.allclose(vec, ref)
    assert (vec == -7.0).any() and (vec != -7.0).any()


def test_a_longer_baseline_ignores_position_noise():
    """A straight track with 10 cm noise: the heading over 2 m is closer to the true one than the
    heading over the last 0.5 m."""
    rng = np.random.default_rng(5)
    t = np.arange(20) * 0.1
    errors = {0.5: [], 2.0: []}
    for _ in range(200):
        xy = np.stack([8 * t, np.zeros(20)], -1) + 0.1 * rng.standard_normal((20, 2))
        for min_dist, err in errors.items():
            err.append(abs(estimate_heading(xy, min_dist=min_dist)))
    assert np.mean(errors[2.0]) < 0.5 * np.mean(errors[0.5])


def test_an_agent_starting_from_rest_takes_its_farthest_step():
    """It moved 1.2 m to the north-west, never the 2 m the rule asks for: the heading is that
    motion, not the fallback; below 0.5 m it is jitter and the fallback stays."""
    xy = np.zeros((20, 2))
    xy[-6:] = np.linspace(0.0, 1.2, 6)[:, None] * np.array([-1.0, 1.0]) / np.sqrt(2)
    assert estimate_heading(xy, min_dist=2.0, fallback=9.0) == pytest.approx(3 * np.pi / 4)
    assert estimate_headings(xy[None], np.ones((1, 20), bool), min_dist=2.0,
                             fallback=9.0)[0] == pytest.approx(3 * np.pi / 4)
    assert estimate_heading(0.3 * xy, min_dist=2.0, fallback=9.0) == 9.0
    # headings from annotations (min_dist = inf) never come from motion
    assert estimate_heading(10 * xy, min_dist=np.inf, fallback=9.0) == 9.0
    assert estimate_headings(10 * xy[None], np.ones((1, 20), bool), min_dist=np.inf,
                             fallback=9.0)[0] == 9.0


def test_the_cache_key_changes_only_for_rules_that_changed():
    assert heading_fingerprint(0.5) == {"heading_min_dist": 0.5}
    assert heading_fingerprint(0.2) == {"heading_min_dist": 0.2}
    assert heading_fingerprint(float("inf")) == {"heading_min_dist": float("inf")}
    assert heading_fingerprint(2.0) != {"heading_min_dist": 2.0}


def test_relative_geometry_is_rotation_invariant():
    """Rotating and shifting the whole global scene leaves the target-centric scene unchanged."""
    rng = np.random.default_rng(3)
    base = np.cumsum(rng.normal(0.5, 0.3, (1, 6, 50, 2)), axis=2)
    valid = np.ones((1, 6, 50), bool)
    valid[0, 3, :7] = False
    angle, shift = 1.1, np.array([1500.0, -700.0])
    c, s = np.cos(angle), np.sin(angle)
    moved = base @ np.array([[c, s], [-s, c]]) + shift
    kw = dict(num_agents=np.array([6]), agent_type=np.ones((1, 6), int), t_hist=20, dt=0.1,
              scene_ids=["x"])
    a = scenes_from_tracks(base, valid, **kw)[0]
    b = scenes_from_tracks(moved, valid, **kw)[0]
    assert np.allclose(a.hist, b.hist, atol=1e-4)
    assert np.allclose(a.fut, b.fut, atol=1e-4)
    assert b.heading == pytest.approx((a.heading + angle + np.pi) % (2 * np.pi) - np.pi, abs=1e-9)


def test_batch_mapping_back_to_global_matches_numpy():
    import torch

    rng = np.random.default_rng(4)
    pts = rng.normal(0, 20, (3, 6, 30, 2))
    origin = rng.uniform(-3000, 3000, (3, 2))
    heading = rng.uniform(-np.pi, np.pi, 3)
    got = to_global_frame_batch(torch.tensor(pts), torch.tensor(origin), torch.tensor(heading)).numpy()
    for i in range(3):
        assert np.abs(got[i] - to_global_frame(pts[i], origin[i], heading[i])).max() < 1e-6


def test_rotate_vectors_has_no_translation():
    v = np.array([[1.0, 0.0]])
    assert np.allclose(rotate_vectors(v, np.pi / 2), [[0.0, 1.0]])
