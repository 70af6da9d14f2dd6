"""Training-batch transforms beyond rotation: the mirror image, and the training collate that
chains them.

`mirror_batch` reflects whole scenes across the target's heading axis (y -> -y in the
target-centric frame) for every agent at once: positions, velocities and futures. Traffic
rules are not mirror-symmetric (right-hand traffic becomes left-hand), which is why it is off
by default and a measured option rather than a given. A reflection is no rotation, so a mirrored
scene has no global frame: `origin` and `heading` keep the original scene's values and
predictions on mirrored scenes must not be mapped back to global coordinates (training only).

`TrainingCollate` is the training loader's collate: `collate_scenes`, then each transform in
order (the data module chains extra targets, mirror, rotation: re-centring needs the cached
frame, and mirroring before rotating keeps the rotation uniform).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from mfp.data.batch import SceneBatch, collate_scenes


def mirror_batch(batch: SceneBatch, flip: torch.Tensor) -> SceneBatch:
    """Reflect scene i across its x axis where flip[i] (bool [B]): y, vy and future y negate.

    Masks, agent types, origin and heading are unchanged; unflipped scenes are returned as they
    were. Features past x, y, vx, vy (F > 4) are carried unchanged.
    """
    sign = torch.where(flip, -1.0, 1.0).to(batch.hist.dtype)
    hist = batch.hist.clone()
    hist[..., 1] = hist[..., 1] * sign.view(-1, 1, 1)
    if hist.shape[-1] >= 4:
        hist[..., 3] = hist[..., 3] * sign.view(-1, 1, 1)
    fut = None
    if batch.fut is not None:
        fut = batch.fut.clone()
        fut[..., 1] = fut[..., 1] * sign.view(-1, 1, 1).to(fut.dtype)
    return batch.replace(hist=hist, fut=fut)


class RandomMirror:
    """Mirrors each scene of a batch with probability `p` (global torch RNG, as `RandomRotation`)."""

    def __init__(self, p: float = 0.5):
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"data.augment_mirror must be a probability in [0, 1], got {p}")
        self.p = float(p)

    def __call__(self, batch: SceneBatch) -> SceneBatch:
        return mirror_batch(batch, torch.rand(batch.batch_size) < self.p)


class TrainingCollate:
    """`collate_scenes`, then each batch transform in order (see the module docstring)."""

    def __init__(self, transforms: Sequence[Callable[[SceneBatch], SceneBatch]]):
        self.transforms = list(transforms)

    def __call__(self, items) -> SceneBatch:
        batch = collate_scenes(items)
        for transform in self.transforms:
            batch = transform(batch)
        return batch


def rotate_batch(batch: SceneBatch, angle: torch.Tensor) -> SceneBatch:
    """Rotate every scene i of the batch by angle[i] about the frame origin.

    Rotates x, y and vx, vy of `hist` and the future positions; masks stay as they are.
    The frame (origin/heading) is updated so predictions still map back to the global frame.
    """
    c, s = torch.cos(angle).to(batch.hist.dtype), torch.sin(angle).to(batch.hist.dtype)

    def rot(xy: torch.Tensor) -> torch.Tensor:
        shape = (-1,) + (1,) * (xy.dim() - 2)
        cc, ss = c.view(shape), s.view(shape)
        return torch.stack([cc * xy[..., 0] - ss * xy[..., 1], ss * xy[..., 0] + cc * xy[..., 1]], -1)

    hist = batch.hist.clone()
    hist[..., 0:2] = rot(batch.hist[..., 0:2])
    if hist.shape[-1] >= 4:
        hist[..., 2:4] = rot(batch.hist[..., 2:4])
    fut = None if batch.fut is None else rot(batch.fut)
    # a point q in the new frame is R(angle) p: global = R(heading) p + o = R(heading - angle) q + o
    return batch.replace(hist=hist, fut=fut, heading=batch.heading - angle.to(torch.float64))


class RandomRotation:
    """Collate wrapper that rotates each training scene by a uniform random angle."""

    def __init__(self, max_angle: float = math.pi):
        self.max_angle = float(max_angle)

    def __call__(self, items) -> SceneBatch:
        batch = collate_scenes(items)
        angle = (torch.rand(batch.batch_size, dtype=torch.float64) * 2 - 1) * self.max_angle
        return rotate_batch(batch, angle)
