"""More training targets from the scenes we have: every sufficiently observed agent as a target.

A cached scene is centred on its data set's official target (agent 0), but most of its
neighbours are tracked just as long (an Argoverse 1 scene has ~17 agents, many observed over all
50 steps). `TargetExpansion` turns each eligible neighbour j of a training batch into one more
scene centred on j, with the same frame rules as the readers (`mfp.data.tracks.scenes_from_tracks`,
`mfp.data.frames`): origin at j's current position, +x along j's heading estimated from its own
history (`estimate_headings`, the same `heading_min_dist`), neighbours observed at the current step,
within `radius` of j, nearest first, at most `max_neighbors`; every position, velocity and future
rotated into that frame; the manoeuvre label from j's future (`heading_change_maneuvers`). The loss
then sees j's future as the target's. It runs on the training batch (the loader's collate), so
caches, validation and test are untouched: they are never expanded and score the official target
only.

Choices, and how they differ from reading the scene afresh with j as target:
- The agents are those of the cached scene: a track within `radius` of j but outside the reader's
  radius around the official target was never cached and is missing. With the readers' own
  `radius: null` the agent set is exactly the reader's.
- Heading from motion only: a stationary j (never `heading_min_dist` away from its current position)
  gets the global heading 0, the readers' fallback where the data set has no yaw (Argoverse 1,
  ETH/UCY). Data sets whose reader takes the target's yaw from annotations (nuScenes) or from the
  file (Argoverse 2) would give such a j that yaw instead; the cache does not hold it.
- Values are computed in float64 from the cached float32 positions, whose rounding (~1e-6 m) the
  heading estimate turns into ~1e-5 rad: an expanded scene matches the reader's within a
  millimetre at 50 m, not bit for bit.
- Eligible: a real agent other than the target, observed at the current step and at least
  `min_hist` history steps (default: all of them), with a valid future at every step
  (`full_future`, default) or at least at the last one (the endpoint every metric needs).
  `max_per_scene` keeps a random subset of them per scene and batch (None: all), which bounds the
  batch growth: a batch of B scenes becomes B + (number of expanded targets) scenes.
- `min_travel` (m, off by default) keeps only agents whose last future position lies at least
  that far from their current one. Data sets pick their official targets among moving agents,
  neighbours are often parked: on av1_real none of 1,304 sampled training targets moves less
  than 1 m over its 3 s future (the 10th percentile moves 11 m), but 46 % of the fully observed
  neighbours do. Without the rule about half the extra targets teach the model to stand still.
- Features past x, y, vx, vy (F > 4) are carried unchanged, as `rotate_batch` does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mfp.data.batch import AGENT_TYPES, SceneBatch
from mfp.data.frames import estimate_headings
from mfp.data.tracks import heading_change_maneuvers

MOTION_HEADING_MIN_DIST = 0.5
"""Heading rule (m) for sources whose reader reads the yaw from annotations."""


def _rotate(xy: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate vectors [P, ..., 2] by angle [P] (radians, counter-clockwise)."""
    shape = (-1,) + (1,) * (xy.dim() - 2)
    c, s = torch.cos(angle).view(shape), torch.sin(angle).view(shape)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


class TargetExpansion:
    """Training-batch transform: each eligible neighbour also becomes a target (module docstring).

    `__call__(batch) -> batch'`: the B original scenes first, then one re-centred scene per
    expanded (scene, agent) pair, with the same padded agent count A. A batch without futures is
    returned unchanged (there is nothing to train on).

    Args:
        min_hist: observed history steps an agent needs (None: every step, T_h).
        full_future: require every future step valid (else only the last one).
        max_per_scene: at most this many extra targets per scene, a uniform random subset (None: all).
        radius, max_neighbors: neighbour rule around the new target (None: no limit); the data
            module sets them, and heading_min_dist, to its source's (`follow`).
        heading_min_dist: the heading rule (m) of `mfp.data.frames.estimate_headings`.
        agent_types: names from AGENT_TYPES that may become targets (None: every type).
        min_travel: metres from the current to the last future position an agent needs (None:
            no rule), so stationary neighbours stay neighbours only.
    """

    def __init__(self, min_hist: int | None = None, full_future: bool = True,
                 max_per_scene: int | None = None, radius: float | None = None,
                 max_neighbors: int | None = None, heading_min_dist: float = 0.5,
                 agent_types: Sequence[str] | None = None, min_travel: float | None = None):
        if min_hist is not None and int(min_hist) < 1:
            raise ValueError(f"data.extra_targets.min_hist must be at least 1 (or null: every "
                             f"history step), got {min_hist}")
        if max_per_scene is not None and int(max_per_scene) < 1:
            raise ValueError(f"data.extra_targets.max_per_scene must be at least 1 (or null: every "
                             f"eligible agent), got {max_per_scene}")
        if min_travel is not None and not float(min_travel) >= 0:
            raise ValueError(f"data.extra_targets.min_travel must be a distance >= 0 in metres (or "
                             f"null: no rule), got {min_travel}")
        unknown = sorted(set(agent_types or ()) - set(AGENT_TYPES))
        if unknown:
            raise ValueError(f"data.extra_targets.agent_types has {unknown}, not among {AGENT_TYPES}")
        self.min_hist = None if min_hist is None else int(min_hist)
        self.full_future = bool(full_future)
        self.max_per_scene = None if max_per_scene is None else int(max_per_scene)
        self.radius = None if radius is None else float(radius)
        self.max_neighbors = None if max_neighbors is None else int(max_neighbors)
        self.heading_min_dist = float(heading_min_dist)
        self.min_travel = None if min_travel is None else float(min_travel)
        self.type_ids = (None if agent_types is None
                         else torch.tensor([AGENT_TYPES.index(t) for t in agent_types]))

    def follow(self, source) -> TargetExpansion:
        """Take the neighbour and heading rules of `source`'s reader (its `radius`,
        `max_neighbors`, `heading_min_dist`; the data module calls this). A reader that takes the
        heading from annotations (`heading_min_dist` = inf) leaves the motion rule over
        `MOTION_HEADING_MIN_DIST` metres here, since the cache holds no neighbour's yaw."""
        self.radius = None if source.radius is None else float(source.radius)
        self.max_neighbors = None if source.max_neighbors is None else int(source.max_neighbors)
        dist = float(source.heading_min_dist)
        self.heading_min_dist = dist if np.isfinite(dist) else MOTION_HEADING_MIN_DIST
        return self

    def eligible(self, batch: SceneBatch) -> torch.Tensor:
        """[B, A] bool: the agents that may become targets (never agent 0 or padding)."""
        t_h = batch.hist.shape[2]
        need = t_h if self.min_hist is None else min(self.min_hist, t_h)
        ok = batch.agent_mask & batch.hist_mask[:, :, -1] & (batch.hist_mask.sum(-1) >= need)
        ok &= batch.fut_mask.all(-1) if self.full_future else batch.fut_mask[:, :, -1]
        if self.type_ids is not None:
            ok &= torch.isin(batch.agent_type, self.type_ids)
        if self.min_travel is not None:
            travel = torch.linalg.vector_norm(batch.fut[:, :, -1] - batch.hist[:, :, -1, :2], dim=-1)
            ok &= travel >= self.min_travel  # the last future step is valid: required above
        ok[:, 0] = False
        return ok

    def choose(self, eligible: torch.Tensor) -> torch.Tensor:
        """[P, 2] (scene, agent) pairs to expand: all eligible ones, or a random subset of at
        most `max_per_scene` per scene (drawn from the global torch RNG, as `RandomRotation`)."""
        if self.max_per_scene is not None:
            score = torch.where(eligible, torch.rand(eligible.shape), -1.0)
            k = min(self.max_per_scene, eligible.shape[1])
            top = score.topk(k, dim=1)
            keep = torch.zeros_like(eligible)
            keep.scatter_(1, top.indices, top.values >= 0)
            eligible = keep
        return eligible.nonzero()

    def __call__(self, batch: SceneBatch) -> SceneBatch:
        if batch.fut is None:
            return batch
        pairs = self.choose(self.eligible(batch))
        if len(pairs) == 0:
            return batch
        return concat_batches([batch, self.recentre(batch, pairs[:, 0], pairs[:, 1])])

    def recentre(self, batch: SceneBatch, scene: torch.Tensor, agent: torch.Tensor) -> SceneBatch:
        """The scenes `scene[p]` re-centred on their agent `agent[p]`, [P] each -> P scenes."""
        src = batch.index_select(scene)
        p = len(scene)
        rows = torch.arange(p)
        hist64 = src.hist.to(torch.float64)
        own_xy = hist64[rows, agent, :, :2]  # [P, T_h, 2] the new target's history, old frame
        origin = own_xy[:, -1]  # [P, 2]
        # the readers' fallback: global heading 0, which is -old heading in the old frame
        theta = torch.from_numpy(estimate_headings(
            own_xy.numpy(), src.hist_mask[rows, agent].numpy(), self.heading_min_dist,
            fallback=-src.heading.numpy()))

        order, keep = self._neighbour_order(src, agent, origin)
        take = order[:, :, None]
        hist = hist64.gather(1, take[..., None].expand(-1, -1, *hist64.shape[2:]))
        hist_mask = src.hist_mask.gather(1, take.expand(-1, -1, hist64.shape[2])) & keep[..., None]
        fut64 = src.fut.to(torch.float64)
        fut = fut64.gather(1, take[..., None].expand(-1, -1, *fut64.shape[2:]))
        fut_mask = src.fut_mask.gather(1, take.expand(-1, -1, fut64.shape[2])) & keep[..., None]

        shift = origin[:, None, None, :]
        hist[..., 0:2] = _rotate(hist[..., 0:2] - shift, -theta)
        if hist.shape[-1] >= 4:
            hist[..., 2:4] = _rotate(hist[..., 2:4], -theta)
        fut = _rotate(fut - shift, -theta)
        hist = torch.where(hist_mask[..., None], hist, 0.0).to(batch.hist.dtype)
        fut = torch.where(fut_mask[..., None], fut, 0.0).to(batch.fut.dtype)
        maneuver = heading_change_maneuvers(fut[:, 0].numpy(), fut_mask[:, 0].numpy())
        agent_type = torch.where(keep, src.agent_type.gather(1, order), 0)
        return SceneBatch(
            hist=hist, hist_mask=hist_mask, agent_mask=keep, agent_type=agent_type,
            origin=src.origin + _rotate(origin, src.heading),
            heading=src.heading + theta,
            scene_id=[f"{sid}#agent{int(j)}" for sid, j in zip(src.scene_id, agent)],
            maneuver=torch.from_numpy(np.asarray(maneuver, np.int64)),
            fut=fut, fut_mask=fut_mask)

    def _neighbour_order(self, src: SceneBatch, agent: torch.Tensor, origin: torch.Tensor):
        """Agent order of the new scenes (new target first, then the kept neighbours nearest
        first, then padding) [P, A], and which slots are real agents [P, A]."""
        p, a = src.agent_mask.shape
        rows = torch.arange(p)
        now = src.hist[:, :, -1, :2].to(torch.float64)
        dist = torch.linalg.vector_norm(now - origin[:, None], dim=-1)  # [P, A]
        kept = src.agent_mask & src.hist_mask[:, :, -1]
        if self.radius is not None:
            kept &= dist <= self.radius
        kept[rows, agent] = False
        if self.max_neighbors is not None:
            rank = torch.where(kept, dist, torch.inf).argsort(dim=1, stable=True).argsort(1)
            kept &= rank < self.max_neighbors
        key = torch.where(kept, dist, torch.inf)
        key[rows, agent] = -1.0
        order = key.argsort(dim=1, stable=True)
        keep = torch.isfinite(key.gather(1, order))
        return order, keep


def concat_batches(batches: Sequence[SceneBatch]) -> SceneBatch:
    """Scenes of batches with the same padded agent count, T_h, F and T_f, one after the other."""
    first = batches[0]
    cat = {}
    for name in ("hist", "hist_mask", "agent_mask", "agent_type", "origin", "heading", "maneuver",
                 "fut", "fut_mask"):
        values = [getattr(b, name) for b in batches]
        cat[name] = None if values[0] is None else torch.cat(values)
    cat["scene_id"] = [sid for b in batches for sid in b.scene_id]
    return type(first)(**cat)
