"""mfp/bench/scenes.py: scenes cut to N agents keep the target and its nearest neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from mfp.bench.scenes import grown_scene, make_batch, nearest_agents, scenes_with_agents


def test_cutting_keeps_the_target_and_the_nearest(scenes) -> None:
    big = max(scenes, key=lambda s: s.num_agents)
    cut = nearest_agents(big, 4)
    assert cut.num_agents == 4
    np.testing.assert_array_equal(cut.hist[0], big.hist[0])
    dist = np.linalg.norm(big.hist[1:, -1, :2], axis=-1)
    dist = np.where(big.hist_mask[1:, -1], dist, np.inf)
    kept = np.linalg.norm(cut.hist[1:, -1, :2], axis=-1)
    assert kept.max() <= np.sort(dist)[2] + 1e-6


def test_growing_borrows_agents_and_stays_valid(scenes) -> None:
    grown = grown_scene(scenes, 150)
    assert grown.num_agents == 150 and grown.validate()
    np.testing.assert_array_equal(grown.hist[0], scenes[0].hist[0])


def test_batches_of_cut_scenes_have_no_padding(scenes) -> None:
    batch = make_batch(scenes_with_agents(scenes, 5), 7)
    assert list(batch.hist.shape[:2]) == [7, 5] and bool(batch.agent_mask.all())


def test_too_many_agents_names_the_setting(scenes) -> None:
    with pytest.raises(ValueError, match="bench.agents"):
        scenes_with_agents(scenes, 10_000)
