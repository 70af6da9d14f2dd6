"""Raw global tracks -> `Scene`s in the target-centric frame: the step every source shares.

A source (synthetic generator, Argoverse CSV reader, ...) produces, per scene, agent tracks on
a common time grid in its global frame; `scenes_from_tracks` cuts them into history and future
at the current step, estimates the frame from the target (agent 0), rotates, and derives the
velocity features. It is vectorised over a stack of scenes so the synthetic generator can build
thousands of scenes per second; real readers call it with one scene at a time.
"""

from __future__ import annotations

import numpy as np

from mfp.data.batch import MANEUVERS, Scene
from mfp.data.frames import estimate_headings


def finite_difference_velocity(xy: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    """Velocities [..., T, 2] from positions [..., T, 2] on a regular grid of step `dt`.

    Backward differences where the previous step is observed; the first observed step of a run
    takes the forward difference (or zero for an isolated step). Unobserved steps get zero.
    """
    v = np.zeros_like(xy)
    both = mask[..., 1:] & mask[..., :-1]
    diff = (xy[..., 1:, :] - xy[..., :-1, :]) / dt
    v[..., 1:, :] = np.where(both[..., None], diff, 0.0)
    # a step whose predecessor is missing but whose successor is observed: forward difference
    starts = mask[..., :-1] & ~np.concatenate(
        [np.zeros_like(mask[..., :1]), mask[..., :-2]], axis=-1) & mask[..., 1:]
    v[..., :-1, :] = np.where(starts[..., None], diff, v[..., :-1, :])
    return v


def heading_change_maneuvers(fut: np.ndarray, fut_mask: np.ndarray, turn_deg: float = 20.0,
                             stationary_m: float = 2.0, tail_m: float = 1.0) -> np.ndarray:
    """Manoeuvre labels from the target's ground truth, for data sets that carry none.

    In the target's frame (+x is its heading at t = 0): `stationary` when the last valid future
    point lies within `stationary_m` of the origin (or no future step is valid); otherwise the
    heading change is the direction of the final stretch, from the latest valid point at least
    `tail_m` behind the last one (the origin if none is), and beyond +turn_deg is a left turn,
    beyond -turn_deg a right turn, else straight. The tail is a metre long, not one step, so
    position noise of a few centimetres cannot flip a slow agent's label.

    Args:
        fut: [S, T, 2] target futures in the target's frame; fut_mask: [S, T] bool.
    Returns: [S] int indices into MANEUVERS (straight, left_turn, right_turn, stationary).
    """
    fut = np.asarray(fut, np.float64)
    mask = np.asarray(fut_mask, bool)
    s, t = mask.shape
    any_valid = mask.any(1)
    last = np.where(any_valid, t - 1 - np.argmax(mask[:, ::-1], 1), 0)
    end = fut[np.arange(s), last]  # [S, 2]
    dist = np.hypot(*(end[:, None, :] - fut).transpose(2, 0, 1))  # [S, T] from each point to the end
    behind = mask & (dist >= tail_m) & (np.arange(t)[None] < last[:, None])
    has_tail = behind.any(1)
    j = t - 1 - np.argmax(behind[:, ::-1], 1)
    start = np.where(has_tail[:, None], fut[np.arange(s), j], 0.0)
    tail = end - start
    angle = np.degrees(np.arctan2(tail[:, 1], tail[:, 0]))
    labels = np.full(s, MANEUVERS.index("straight"), np.int64)
    labels[angle > turn_deg] = MANEUVERS.index("left_turn")
    labels[angle < -turn_deg] = MANEUVERS.index("right_turn")
    labels[~any_valid | (np.hypot(end[:, 0], end[:, 1]) < stationary_m)] = MANEUVERS.index("stationary")
    return labels


def scenes_from_tracks(
    xy: np.ndarray,
    valid: np.ndarray,
    num_agents: np.ndarray,
    agent_type: np.ndarray,
    t_hist: int,
    dt: float,
    scene_ids: list[str],
    maneuver: np.ndarray | None = None,
    has_future: bool = True,
    heading_min_dist: float = 0.5,
    heading_fallback: np.ndarray | float = 0.0,
) -> list[Scene]:
    """Cut stacked global tracks into target-centric scenes.

    Args:
        xy: [S, A, T, 2] global positions on a regular time grid; T = t_hist (+ T_f).
        valid: [S, A, T] bool, observed / valid steps.
        num_agents: [S] real agents per scene (rows beyond are padding and are dropped).
        agent_type: [S, A] int indices into AGENT_TYPES.
        t_hist: number of history steps; step t_hist - 1 is the current time.
        dt: seconds per step (for velocities).
        scene_ids: S identifiers.
        maneuver: [S] labels (-1 unknown); without them, scenes with a future are labelled
            from the target's ground truth (`heading_change_maneuvers`).
        has_future: False for test splits (steps after t_hist are ignored).
    """
    xy = np.asarray(xy, np.float64)
    s_count = xy.shape[0]
    hist_xy, hist_m = xy[:, :, :t_hist], valid[:, :, :t_hist]
    origin = hist_xy[:, 0, -1, :]  # [S, 2]
    heading = estimate_headings(hist_xy[:, 0], hist_m[:, 0], heading_min_dist, heading_fallback)
    # rotate by -heading (explicit products: several times faster than einsum here)
    c = np.cos(heading)[:, None, None]
    s = np.sin(heading)[:, None, None]
    dx = xy[..., 0] - origin[:, None, None, 0]
    dy = xy[..., 1] - origin[:, None, None, 1]
    local = np.stack([c * dx + s * dy, c * dy - s * dx], -1)
    hist_local = local[:, :, :t_hist]
    vel = finite_difference_velocity(hist_local, hist_m, dt)
    hist = np.concatenate([hist_local, vel], -1)
    hist = np.where(hist_m[..., None], hist, 0.0).astype(np.float32)
    if has_future:
        fut_m = valid[:, :, t_hist:]
        fut = np.where(fut_m[..., None], local[:, :, t_hist:], 0.0).astype(np.float32)
    if maneuver is None:
        maneuver = (heading_change_maneuvers(fut[:, 0], fut_m[:, 0]) if has_future
                    else np.full(s_count, -1))
    scenes = []
    for i in range(s_count):
        n = int(num_agents[i])
        scenes.append(Scene(
            hist=hist[i, :n],
            hist_mask=hist_m[i, :n].copy(),
            agent_type=np.asarray(agent_type[i, :n], np.int8),
            origin=origin[i].copy(),
            heading=float(heading[i]),
            scene_id=str(scene_ids[i]),
            fut=fut[i, :n] if has_future else None,
            fut_mask=fut_m[i, :n].copy() if has_future else None,
            maneuver=int(maneuver[i]),
        ))
    return scenes
