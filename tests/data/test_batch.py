import numpy as np
import pytest
import torch

from mfp.data.batch import Scene, SceneValidationError, collate_scenes


def make_scene(n_agents=3, t_h=20, t_f=30, sid="s", future=True):
    rng = np.random.default_rng(n_agents)
    mask = np.ones((n_agents, t_h), bool)
    if n_agents > 1:
        mask[1, :5] = False
    return Scene(
        hist=rng.normal(size=(n_agents, t_h, 4)).astype(np.float32), hist_mask=mask,
        agent_type=np.ones(n_agents, np.int8), origin=np.array([1.0, 2.0]), heading=0.3,
        scene_id=sid,
        fut=rng.normal(size=(n_agents, t_f, 2)).astype(np.float32) if future else None,
        fut_mask=np.ones((n_agents, t_f), bool) if future else None, maneuver=2,
    )


def test_collate_pads_to_the_largest_scene_and_builds_masks():
    batch = collate_scenes([make_scene(1, sid="a"), make_scene(60, sid="b"), make_scene(5, sid="c")])
    assert batch.hist.shape == (3, 60, 20, 4)
    assert batch.fut.shape == (3, 60, 30, 2)
    assert batch.agent_mask.sum(1).tolist() == [1, 60, 5]
    assert batch.scene_id == ["a", "b", "c"]
    # padding is exactly zero and masked out everywhere
    assert not batch.hist_mask[0, 1:].any() and (batch.hist[0, 1:] == 0).all()
    assert (batch.fut[2, 5:] == 0).all() and not batch.fut_mask[2, 5:].any()
    # unobserved steps of a real agent are zeroed too
    assert (batch.hist[1, 1, :5] == 0).all() and not batch.hist_mask[1, 1, :5].any()
    batch.validate()


def test_collate_without_future_and_device_move():
    batch = collate_scenes([make_scene(2, future=False), make_scene(4, future=False)])
    assert batch.fut is None and batch.fut_mask is None and not batch.has_future
    moved = batch.to("cpu")
    assert moved.hist.device.type == "cpu" and moved.origin.dtype == torch.float64
    sub = batch.index_select([1])
    assert sub.batch_size == 1 and sub.scene_id == [batch.scene_id[1]]


def test_validate_names_scene_and_field_for_nan_in_observed_step():
    s = make_scene(3, sid="bad-17")
    s.hist[2, 10, 0] = np.nan
    with pytest.raises(SceneValidationError, match=r"bad-17.*'hist'.*step 10 of agent 2"):
        s.validate()


def test_nan_in_unobserved_step_is_allowed():
    s = make_scene(3)
    s.hist[1, 2, :] = np.nan  # step 2 of agent 1 is masked
    s.validate()
    assert torch.isfinite(collate_scenes([s]).hist).all()


def test_validate_rejects_shape_disagreement():
    s = make_scene(3)
    s.hist_mask = s.hist_mask[:, :-1]
    with pytest.raises(SceneValidationError, match="hist_mask"):
        s.validate()
    s = make_scene(3)
    s.fut = s.fut[:2]
    with pytest.raises(SceneValidationError, match="'fut'"):
        s.validate()


def test_validate_rejects_unobserved_target_and_bad_types():
    s = make_scene(2)
    s.hist_mask[0, -1] = False
    with pytest.raises(SceneValidationError, match="target"):
        s.validate()
    s = make_scene(2)
    s.agent_type[1] = 9
    with pytest.raises(SceneValidationError, match="agent_type"):
        s.validate()


def test_collate_rejects_mixed_history_lengths():
    with pytest.raises(SceneValidationError, match="same history length"):
        collate_scenes([make_scene(2, t_h=20), make_scene(2, t_h=5)])


def test_batch_validate_catches_inf_and_reports_scene():
    batch = collate_scenes([make_scene(2, sid="ok"), make_scene(3, sid="broken")])
    batch.hist[1, 0, 3, 1] = float("inf")
    with pytest.raises(SceneValidationError, match="broken"):
        batch.validate()
