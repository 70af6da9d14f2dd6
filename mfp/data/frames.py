"""Global <-> target-centric frame transforms: the only place they live.

The target-centric frame has its origin at the target's last observed position and its +x axis
along the target's heading at t=0. A point p in the global frame maps to
`R(-heading) @ (p - origin)`; the inverse is `R(heading) @ q + origin`. Velocities (and any
other direction vectors) rotate without the translation.

Heading is estimated from the target's own observed positions, since map-free data sets give
no reliable yaw (Argoverse 1 has none at all). "Last observed displacement" alone is fragile: a
stopped car jitters by centimetres and its last displacement points anywhere. We therefore take
the displacement from the most recent earlier observed step that lies at least `min_dist` away
from the current position; a target that moved less than that but at least 0.5 m (one starting
from rest) takes the displacement from its farthest observed step, and one that never moved
0.5 m keeps the fallback heading (0 unless the data set supplies one).

Everything runs in float64 so a round trip is exact to well below 1e-5 m at city-scale
coordinates (Argoverse x, y are up to ~5e3 m; float32 alone would lose millimetres).
"""

from __future__ import annotations

import numpy as np
import torch

JITTER_M = 0.5
"""Displacements shorter than this (m) are measurement jitter, never a heading."""


def rotation_matrix(theta: np.ndarray | float) -> np.ndarray:
    """[..., 2, 2] rotation by `theta` (radians, counter-clockwise)."""
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def estimate_heading(
    xy: np.ndarray,
    mask: np.ndarray | None = None,
    min_dist: float = 0.5,
    fallback: float = 0.0,
) -> float:
    """Heading (radians) of one agent at its last observed step.

    Args:
        xy: [T, 2] positions, right-aligned (last row = current time).
        mask: [T] observed steps; default all observed.
        min_dist: an earlier step counts only if it lies at least this far (m) from the current
            position, so measurement jitter cannot set the heading. A longer baseline averages
            out more of the position noise (on real Argoverse 1 tracks, 2 m against 0.5 m halves
            the angle between the frame's axis and the recent velocity).
        fallback: returned when no observed step is at least `JITTER_M` (0.5 m, or `min_dist`
            if smaller) away (a stationary target). An agent that moved that far but never
            `min_dist` (one starting from rest) takes the displacement from its farthest step;
            `min_dist=inf` always gives the fallback.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if mask is None:
        mask = np.ones(len(xy), dtype=bool)
    observed = np.flatnonzero(mask)
    if observed.size < 2:
        return float(fallback)
    disp = xy[observed[-1]] - xy[observed[:-1]]  # from each earlier observed step to now
    dist = np.hypot(disp[:, 0], disp[:, 1])
    far = np.flatnonzero(dist >= min_dist)
    step = far[-1] if far.size else int(np.argmax(dist))  # the most recent far one, or the farthest
    if dist[step] < min(min_dist, JITTER_M) or not np.isfinite(min_dist):
        return float(fallback)
    return float(np.arctan2(disp[step, 1], disp[step, 0]))


def to_target_frame(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Map global positions [..., 2] into the frame (origin, heading). Returns float64."""
    rot = rotation_matrix(-heading)
    return (np.asarray(points, np.float64) - np.asarray(origin, np.float64)) @ rot.T


def to_global_frame(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Inverse of `to_target_frame` for positions [..., 2]. Returns float64."""
    rot = rotation_matrix(heading)
    return np.asarray(points, np.float64) @ rot.T + np.asarray(origin, np.float64)


def rotate_vectors(vectors: np.ndarray, angle: float) -> np.ndarray:
    """Rotate direction vectors [..., 2] (velocities) by `angle`, no translation."""
    return np.asarray(vectors, np.float64) @ rotation_matrix(angle).T


def to_global_frame_batch(points, origin, heading):
    """Torch version for predictions: points [B, ..., 2], origin [B, 2], heading [B] -> global.

    Computed in float64 (origin and heading are stored in float64 in a SceneBatch) and returned
    in float64, since global coordinates are large.
    """
    pts = points.to(torch.float64)
    c, s = torch.cos(heading.to(torch.float64)), torch.sin(heading.to(torch.float64))
    shape = (pts.shape[0],) + (1,) * (pts.dim() - 2)
    c, s = c.view(shape), s.view(shape)
    x, y = pts[..., 0], pts[..., 1]
    gx = c * x - s * y + origin[:, 0].to(torch.float64).view(shape)
    gy = s * x + c * y + origin[:, 1].to(torch.float64).view(shape)
    return torch.stack([gx, gy], -1)
