import torch

from mfp.data.batch import collate_scenes
from mfp.data.corruption import Corruption
from mfp.data.sources.synthetic import SyntheticConfig, SyntheticGenerator


def clean_batch():
    scenes = SyntheticGenerator(SyntheticConfig(num_scenes=128, seed=2, outlier_rate=0.0,
                                                noise_std_range=(0.0, 0.0)), "val").chunk(0)
    return collate_scenes(scenes)


def test_outliers_and_noise_at_the_stated_rates_futures_untouched():
    batch = clean_batch()
    out = Corruption(dt=0.1, outlier_rate=0.1, noise_std=0.2, seed=1)(batch)
    m = batch.hist_mask
    d = (out.hist[..., :2] - batch.hist[..., :2]).norm(dim=-1)
    spiked = (d > 0.95) & m  # spikes are >= 1 m; noise of 0.2 m/axis rarely reaches 0.95 m
    rate = spiked.sum() / m.sum()
    assert 0.085 < float(rate) < 0.125
    small = d[m & ~spiked]
    # per-axis std 0.2 -> the displacement norm is Rayleigh with mean 0.2*sqrt(pi/2) ~ 0.25
    assert abs(float(small.mean()) - 0.25) < 0.03
    assert torch.equal(out.fut, batch.fut) and torch.equal(out.fut_mask, batch.fut_mask)
    assert torch.equal(out.hist[~m], batch.hist[~m])  # unobserved steps stay zero
    assert float(d[:, 0, -1].max()) < 0.95  # the target's current position is never spiked
    # velocities follow the corrupted positions
    v = (out.hist[:, 0, 1:, :2] - out.hist[:, 0, :-1, :2]) / 0.1
    assert torch.allclose(out.hist[:, 0, 1:, 2:4], v, atol=1e-3)


def test_corruption_is_deterministic_and_off_by_default():
    batch = clean_batch()
    a = Corruption(dt=0.1, outlier_rate=0.05, seed=3)(batch)
    b = Corruption(dt=0.1, outlier_rate=0.05, seed=3)(batch)
    assert torch.equal(a.hist, b.hist)
    assert torch.equal(Corruption(dt=0.1)(batch).hist, batch.hist)
