import numpy as np
import pytest
import torch

from mfp.data.batch import collate_scenes
from mfp.model.baselines import ConstantVelocity


def test_constant_velocity_extrapolates_the_target(scene) -> None:
    scenes = [scene(3, 20, 30, seed=s) for s in range(2)]
    batch = collate_scenes(scenes)
    model = ConstantVelocity(t_f=30, num_modes=6, dt=0.1)
    assert len(list(model.parameters())) == 0
    out = model(batch)
    assert out["traj"].shape == (2, 6, 30, 2) and out["vel"].shape == (2, 6, 30, 2)
    assert out["logits"].shape == (2, 6)
    v = batch.hist[:, 0, -1, 2:4]
    expected = v[:, None, :] * 0.1 * torch.arange(1, 31)[:, None]
    for k in range(6):
        torch.testing.assert_close(out["traj"][:, k], expected)
        torch.testing.assert_close(out["vel"][:, k], v[:, None].expand(2, 30, 2))
    assert torch.equal(out["logits"].softmax(-1), torch.full((2, 6), 1 / 6))
    # on a noise-free straight track the prediction is the true future
    fut = torch.from_numpy(np.stack([s.fut[0] for s in scenes]))
    assert (out["traj"][:, 0] - fut).norm(dim=-1).amax() < 0.5


def test_spread_scales_speed_per_mode(scene) -> None:
    batch = collate_scenes([scene(2, 5, 12)])
    out = ConstantVelocity(t_f=12, num_modes=5, dt=0.5, spread=0.2)(batch)
    end = out["traj"][0, :, -1].norm(dim=-1)
    torch.testing.assert_close(end / end[2], torch.tensor([0.8, 0.9, 1.0, 1.1, 1.2]))


def test_position_only_histories_use_the_last_displacement(scene) -> None:
    batch = collate_scenes([scene(2, 5, 12)])
    xy = batch.replace(hist=batch.hist[..., :2])
    out = ConstantVelocity(t_f=12, num_modes=1, dt=0.5)(xy)
    step = batch.hist[0, 0, -1, :2] - batch.hist[0, 0, -2, :2]
    torch.testing.assert_close(out["traj"][0, 0, 0], step)


def test_bad_settings_are_rejected() -> None:
    with pytest.raises(ValueError, match="spread"):
        ConstantVelocity(t_f=12, spread=1.5)


def test_window_averages_the_last_observed_velocities():
    from mfp.data.batch import Scene, collate_scenes
    from mfp.model.baselines import ConstantVelocity

    hist = np.zeros((1, 20, 4), np.float32)
    hist[0, :, 2] = np.arange(20)  # vx grows by 1 m/s per step
    mask = np.ones((1, 20), bool)
    mask[0, -3] = False  # an unobserved step inside the window is left out of the mean
    scene = Scene(hist=hist, hist_mask=mask, agent_type=np.ones(1, np.int8), origin=np.zeros(2),
                  heading=0.0, scene_id="w")
    batch = collate_scenes([scene])
    v1 = ConstantVelocity(t_f=30, dt=0.1).target_velocity(batch)
    v5 = ConstantVelocity(t_f=30, dt=0.1, window=5).target_velocity(batch)
    assert float(v1[0, 0]) == 19.0
    assert float(v5[0, 0]) == pytest.approx((19 + 18 + 16 + 15) / 4)
