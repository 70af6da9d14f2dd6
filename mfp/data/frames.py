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
    """Heading (radians) of one agent at its last observed step (`estimate_headings` for one).

    Args:
        xy: [T, 2] positions, right-aligned (last row = current time).
        mask: [T] observed steps; default all observed.
        min_dist, fallback: as in `estimate_headings`.
    """
    xy = np.asarray(xy, dtype=np.float64)
    mask = np.ones(len(xy), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    observed = np.flatnonzero(mask)
    if observed.size == 0:
        return float(fallback)
    now = observed[-1] + 1  # the last observed step is the current one
    return float(estimate_headings(xy[None, :now], mask[None, :now], min_dist, fallback)[0])


def estimate_headings(xy: np.ndarray, mask: np.ndarray, min_dist: float = 0.5,
                      fallback: np.ndarray | float = 0.0) -> np.ndarray:
    """Headings (radians) of S agents at their current step (the last row).

    Args:
        xy: [S, T, 2] histories (global frame), right-aligned.
        mask: [S, T] observed steps; the last step must be observed.
        min_dist: the heading is the displacement from the most recent earlier observed step at
            least this far (m) from the current position, so measurement jitter cannot set it.
            A longer baseline averages out more of the position noise (on real Argoverse 1
            tracks, 2 m against 0.5 m halves the angle between the frame's axis and the recent
            velocity). `inf`: headings come from annotations, every agent gets `fallback`.
        fallback: [S] or scalar heading for agents that never moved `JITTER_M` (or `min_dist`,
            if smaller) away; one that moved that far but never `min_dist` (starting from rest)
            takes the displacement from its farthest observed step.
    Returns: [S] float64 headings.
    """
    xy = np.asarray(xy, np.float64)
    fallback = np.broadcast_to(np.asarray(fallback, np.float64), xy.shape[:1])
    if np.isinf(min_dist):
        return fallback.copy()
    disp = xy[:, -1:, :] - xy  # [S, T, 2], from step t to the current step
    dist = np.where(mask, np.hypot(disp[..., 0], disp[..., 1]), -1.0)
    dist[:, -1] = -1.0
    far = dist >= min_dist
    t, rows = xy.shape[1], np.arange(len(xy))
    # index of the most recent far step (search the reversed axis), else of the farthest one
    step = np.where(far.any(axis=1), t - 1 - np.argmax(far[:, ::-1], axis=1),
                    np.argmax(dist, axis=1))
    d = disp[rows, step]
    moved = dist[rows, step] >= min(min_dist, JITTER_M)
    return np.where(moved, np.arctan2(d[:, 1], d[:, 0]), fallback)


def heading_fingerprint(min_dist: float) -> dict:
    """The heading rule's part of a cache fingerprint. Rules with `min_dist` above `JITTER_M`
    (and finite) take an agent starting from rest from its farthest step, which caches built
    before that rule did not: they get their own key. At or below it the headings never changed,
    so those caches stay valid."""
    rule = {"heading_min_dist": min_dist}
    if JITTER_M < min_dist < float("inf"):
        rule["heading_from_rest"] = "farthest_step"
    return rule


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
