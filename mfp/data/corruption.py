"""Evaluation-time corruption of observed histories: outlier spikes and Gaussian noise.

The paper motivates the frequency filter with robustness to noisy, outlier-ridden histories;
`eval.corruption.outlier_rate` / `eval.corruption.noise_std` measure that claim. Each observed
history step of every agent gets N(0, noise_std^2) noise per axis, and with probability
`outlier_rate` a spike of uniform magnitude in `outlier_magnitude` metres in a random direction;
velocities are recomputed from the corrupted positions (as a tracker would), and futures are
left untouched. The target's current position is never spiked: it defines the frame (the same
choice as the synthetic generator). Corruption is deterministic per batch: the generator is
seeded by `seed` and the batch's scene ids, so every model sees the same corrupted inputs.
"""

from __future__ import annotations

import zlib

import torch

from mfp.data.batch import SceneBatch, collate_scenes
from mfp.data.tracks import finite_difference_velocity


class Corruption:
    """Collate wrapper (or plain function on a SceneBatch) that corrupts observed histories."""

    def __init__(self, dt: float, outlier_rate: float = 0.0, noise_std: float = 0.0,
                 outlier_magnitude: tuple[float, float] = (1.0, 4.0), seed: int = 0):
        if not 0 <= outlier_rate <= 1:
            raise ValueError(f"eval.corruption.outlier_rate must be within [0, 1], got {outlier_rate}")
        if noise_std < 0:
            raise ValueError(f"eval.corruption.noise_std must be >= 0, got {noise_std}")
        self.dt = float(dt)
        self.outlier_rate = float(outlier_rate)
        self.noise_std = float(noise_std)
        self.magnitude = (float(outlier_magnitude[0]), float(outlier_magnitude[1]))
        self.seed = int(seed)

    @property
    def active(self) -> bool:
        return self.outlier_rate > 0 or self.noise_std > 0

    def __call__(self, items) -> SceneBatch:
        batch = collate_scenes(items)
        if not self.active:
            return batch
        key = zlib.crc32("|".join(batch.scene_id).encode()) ^ self.seed
        g = torch.Generator().manual_seed(key)
        mask = batch.hist_mask
        xy = batch.hist[..., :2]
        noise = torch.randn(xy.shape, generator=g) * self.noise_std
        spike = torch.rand(mask.shape, generator=g) < self.outlier_rate
        spike[:, 0, -1] = False
        lo, hi = self.magnitude
        mag = lo + (hi - lo) * torch.rand(mask.shape, generator=g)
        ang = 2 * torch.pi * torch.rand(mask.shape, generator=g)
        jump = torch.stack([torch.cos(ang), torch.sin(ang)], -1) * (mag * spike)[..., None]
        new_xy = torch.where(mask[..., None], xy + noise + jump, xy)
        hist = batch.hist.clone()
        hist[..., :2] = new_xy
        if hist.shape[-1] >= 4:
            # the same finite differences the sources use, on the corrupted positions
            vel = finite_difference_velocity(new_xy.double().numpy(), mask.numpy(), self.dt)
            hist[..., 2:4] = torch.from_numpy(vel).to(hist.dtype)
        return batch.replace(hist=hist)
