"""Scenes of a fixed size for timing: cut to N agents, grown past their size, batched.

The paper's peers are quoted at about 17 agents per scene; cutting every scene to exactly N
agents makes a batch of B scenes B x N agents with no padding, so latencies compare across
models and batch sizes. Growing a scene with agents borrowed from other scenes gives the cost
curve of the agent sweep (a cost curve, not a data set: the borrowed agents are not where they
would be in a real scene).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mfp.data.batch import Scene, SceneBatch, collate_scenes


def _take(scene: Scene, rows: np.ndarray) -> Scene:
    """The agents `rows` of `scene` (row 0 must be the target to stay a valid scene)."""
    return Scene(hist=scene.hist[rows], hist_mask=scene.hist_mask[rows],
                 agent_type=scene.agent_type[rows], origin=scene.origin, heading=scene.heading,
                 scene_id=scene.scene_id, maneuver=scene.maneuver,
                 fut=None if scene.fut is None else scene.fut[rows],
                 fut_mask=None if scene.fut_mask is None else scene.fut_mask[rows])


def nearest_agents(scene: Scene, n: int) -> Scene:
    """The target and its n - 1 nearest neighbours at the current step (unobserved last), in
    their original order."""
    current = scene.hist[:, -1, :2]
    dist = np.where(scene.hist_mask[:, -1], np.linalg.norm(current, axis=-1), np.inf)
    dist[0] = -1.0  # the target always stays, as row 0
    return _take(scene, np.sort(np.argsort(dist, kind="stable")[:n]))


def scenes_with_agents(scenes: Sequence[Scene], n: int | None) -> list[Scene]:
    """Every scene with >= n agents, cut to exactly n (`n=None`: the scenes as they are)."""
    if n is None:
        return list(scenes)
    picked = [nearest_agents(s, n) for s in scenes if s.num_agents >= n]
    if not picked:
        most = max(s.num_agents for s in scenes)
        raise ValueError(f"no scene has {n} agents (the largest has {most}); lower bench.agents "
                         "or set it to null")
    return picked


def grown_scene(scenes: Sequence[Scene], n: int) -> Scene:
    """Scene 0 cut or grown to n agents, borrowing the neighbours of the other scenes."""
    base = scenes[0]
    if base.num_agents >= n:
        return nearest_agents(base, n)
    parts, have, i = [base], base.num_agents, 1
    while have < n:
        other = scenes[i % len(scenes)]
        rows = np.arange(1, other.num_agents)[: n - have] if other.num_agents > 1 else np.array([0])
        parts.append(_take(other, rows))
        have += len(rows)
        i += 1

    def cat(name: str) -> np.ndarray | None:
        return None if getattr(base, name) is None else np.concatenate(
            [getattr(p, name) for p in parts])

    return Scene(hist=cat("hist"), hist_mask=cat("hist_mask"), agent_type=cat("agent_type"),
                 origin=base.origin, heading=base.heading, scene_id=f"{base.scene_id}+grown{n}",
                 fut=cat("fut"), fut_mask=cat("fut_mask"))


def make_batch(scenes: Sequence[Scene], size: int, offset: int = 0) -> SceneBatch:
    """`size` scenes from `offset` on, wrapping around (a batch larger than the pool repeats
    scenes, which costs the same as new ones)."""
    return collate_scenes([scenes[(offset + i) % len(scenes)] for i in range(size)])
