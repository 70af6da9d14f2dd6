"""Road geometry and scene layout of the synthetic data set (`mfp.data.sources.synthetic`).

Every agent follows a straight-arc-straight path (`path_pose`) given by an anchor, a heading, a
curvature and an arc length, with a lateral offset for lane changes and wander. The layouts place
the target and its neighbours on such paths: a multi-lane road with oncoming lanes (straight or
curved) where the target keeps or changes lane, or a 4-way junction with signal phases where it
goes straight or turns. Arrays are [S, A] over a sub-batch of S scenes of A agent slots.
"""

from __future__ import annotations

import numpy as np

from mfp.data.batch import AGENT_TYPES, MANEUVERS

VEHICLE = AGENT_TYPES.index("vehicle")
PEDESTRIAN = AGENT_TYPES.index("pedestrian")
CYCLIST = AGENT_TYPES.index("cyclist")
_M = {name: i for i, name in enumerate(MANEUVERS)}

SLOT = 8.0  # spacing of candidate start positions along a lane (m)


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def unit(theta: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(theta), np.sin(theta)], -1)


def arc_offset(theta0: np.ndarray, kappa: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Displacement [..., 2] after `length` along an arc of curvature `kappa` from heading theta0."""
    small = np.abs(kappa) < 1e-9
    k = np.where(small, 1.0, kappa)
    th1 = theta0 + kappa * length
    dx = np.where(small, length * np.cos(theta0), (np.sin(th1) - np.sin(theta0)) / k)
    dy = np.where(small, length * np.sin(theta0), (np.cos(theta0) - np.cos(th1)) / k)
    return np.stack([dx, dy], -1)


def path_pose(anchor, theta0, kappa, arc_len, s, lateral=None):
    """Position [..., 2] and heading [...] at arc length `s` on a straight-arc-straight path.

    The arc starts at `anchor` (s = 0) with heading `theta0`, has curvature `kappa` and length
    `arc_len`; before it (s < 0) and after it the path is straight. Parameters broadcast
    against `s` ([S, A] params with [S, A, T] s: pass params with a trailing axis). `lateral`
    (same shape as s) offsets the point along the path's left normal.
    """
    pre = np.minimum(s, 0.0)
    on = np.clip(s, 0.0, arc_len)
    post = np.maximum(s - arc_len, 0.0)
    heading = theta0 + kappa * on
    # sin/cos of the heading serve the arc's chord, the straight run after it and the normal
    c, sn = np.cos(heading), np.sin(heading)
    c0, s0 = np.cos(theta0), np.sin(theta0)
    small = np.abs(kappa) < 1e-9
    k = np.where(small, 1.0, kappa)
    arc_x = np.where(small, on * c0, (sn - s0) / k)
    arc_y = np.where(small, on * s0, (c0 - c) / k)
    end_c = np.cos(theta0 + kappa * arc_len)
    end_s = np.sin(theta0 + kappa * arc_len)
    x = anchor[..., 0] + pre * c0 + arc_x + post * end_c
    y = anchor[..., 1] + pre * s0 + arc_y + post * end_s
    if lateral is not None:
        x = x - lateral * sn
        y = y + lateral * c
    return np.stack([x, y], -1), heading


class Agents:
    """Per-agent parameters of one sub-batch of scenes, all arrays [S, A]: the path (set by the
    layouts below) and the driver (set by `synthetic_traffic.assign_drivers`)."""

    def __init__(self, s_count: int, a: int):
        z = lambda dtype=np.float64: np.zeros((s_count, a), dtype)  # noqa: E731
        self.active = z(bool)
        self.kind = np.full((s_count, a), VEHICLE, np.int64)
        self.anchor = np.zeros((s_count, a, 2))
        self.theta0, self.kappa, self.arc_len = z(), z(), z()
        self.s, self.v, self.v0 = z(), z(), z()
        self.headway = np.full((s_count, a), 1.5)
        self.group = np.full((s_count, a), -1, np.int64)  # lane id for car following
        self.lateral = z()  # constant lateral offset (wander-free)
        self.lc_start = np.full((s_count, a), np.inf)
        self.lc_dur = np.full((s_count, a), 4.0)
        self.lc_delta = z()
        self.lane_width = np.full((s_count, a), 3.5)
        self.brake_time = np.full((s_count, a), np.inf)
        self.brake_factor = np.ones((s_count, a))
        self.red_until = np.full((s_count, a), -np.inf)  # red light at s = 0 until this time
        self.wander_amp, self.wander_freq, self.wander_phase = z(), z(), z()

    @classmethod
    def concat(cls, parts: list[Agents]) -> Agents:
        """Stack the scenes of several sub-batches with the same agent count."""
        out = cls.__new__(cls)
        for name in vars(parts[0]):
            setattr(out, name, np.concatenate([getattr(p, name) for p in parts], axis=0))
        return out


def sample_slots(rng, free: np.ndarray, ag: Agents) -> np.ndarray:
    """Choose distinct candidate slots for the neighbours of each scene.

    free: [S, n_slots] bool, slots not blocked by the target. Returns [S, A-1] slot indices;
    entries for inactive agents are arbitrary.
    """
    keys = np.where(free, rng.random(free.shape), 2.0)
    order = np.argsort(keys, axis=1)
    return order[:, : ag.s.shape[1] - 1]


def lay_out_road(rng, ag: Agents, t0: float, horizon: float, pedestrian_prob: float,
                 cyclist_prob: float, curved: bool) -> np.ndarray:
    """Straight or curved multi-lane road with oncoming lanes; target keeps or changes lane."""
    s_count, a = ag.s.shape
    n_lanes = rng.integers(2, 5, s_count)  # per direction
    w = rng.uniform(3.2, 3.8, s_count)
    ag.lane_width[:] = w[:, None]
    sigma = rng.choice([-1.0, 1.0], s_count) if curved else np.zeros(s_count)
    radius = rng.uniform(40.0, 250.0, s_count)
    kappa_c = np.where(curved, sigma / radius, 0.0)
    # the target's manoeuvre first, then a lane that allows it
    choice = rng.integers(0, 3, s_count)  # 0 keep, 1 left, 2 right
    maneuver = np.array([_M["straight"], _M["lane_change_left"], _M["lane_change_right"]])[choice]
    lo = np.where(choice == 2, 1, 0)
    hi = np.where(choice == 1, n_lanes - 2, n_lanes - 1)
    t_lane = lo + (rng.random(s_count) * (hi - lo + 1)).astype(int)
    # candidate slots: direction (0 ours, 1 oncoming) x lane (4) x position
    offsets = np.arange(-80.0, 112.0, SLOT)  # relative to the target's start position
    n_pos = offsets.size
    d_idx, l_idx, p_idx = np.meshgrid(np.arange(2), np.arange(4), np.arange(n_pos), indexing="ij")
    d_idx, l_idx, p_idx = d_idx.ravel(), l_idx.ravel(), p_idx.ravel()
    exists = l_idx[None] < n_lanes[:, None]
    blocked = (d_idx[None] == 0) & (l_idx[None] == t_lane[:, None]) & (np.abs(offsets[p_idx])[None] < SLOT)
    slots = sample_slots(rng, exists & ~blocked, ag)  # [S, A-1]
    direction = np.concatenate([np.zeros((s_count, 1), int), d_idx[slots]], 1)
    lane = np.concatenate([t_lane[:, None], l_idx[slots]], 1)
    rel = np.concatenate([np.zeros((s_count, 1)), offsets[p_idx[slots]]], 1)
    rel[:, 1:] += rng.uniform(-2.0, 2.0, (s_count, a - 1))
    # neighbours of the active set beyond the free slot count stay inactive
    ag.active[:, 1:] &= np.take_along_axis(exists & ~blocked, slots, 1)
    # lateral position of each lane (ours right of the centreline, oncoming left of it)
    y_l = np.where(direction == 0, -(n_lanes[:, None] - 0.5 - lane), lane + 0.5) * w[:, None]
    # the target starts far enough down the road that its history lies on the road
    s_target = 120.0
    along = s_target + np.where(direction == 0, rel, -rel)  # centreline distance of each agent
    # anchor of every lane at centreline distance 0 (ours) or 250 m (oncoming, heading back)
    l_anchor = np.where(direction == 0, 0.0, 250.0)
    kc = kappa_c[:, None]
    c_pos = arc_offset(np.zeros_like(l_anchor), np.broadcast_to(kc, l_anchor.shape), l_anchor)
    c_head = kc * l_anchor
    normal = unit(c_head + np.pi / 2)
    ag.anchor = c_pos + y_l[..., None] * normal
    ag.theta0 = np.where(direction == 0, c_head, c_head + np.pi)
    # offsetting a circle along its normal gives a concentric circle: exact lane curvature
    denom = np.where(np.abs(kc) > 0, 1.0 - kc * y_l, 1.0)
    ag.kappa = np.where(direction == 0, kc / denom, -kc / denom)
    ag.arc_len = np.full((s_count, a), 1e5)
    scale = 1.0 / denom  # arc length along the lane per metre of centreline
    ag.s = np.where(direction == 0, along, 250.0 - along) * scale
    ag.group = direction * 8 + lane
    # pedestrians on the sidewalks, cyclists in the rightmost lanes
    u = rng.random((s_count, a))
    ped = (u < pedestrian_prob) & ag.active
    cyc = (u >= pedestrian_prob) & (u < pedestrian_prob + cyclist_prob) & ag.active
    ped[:, 0] = cyc[:, 0] = False
    ag.kind = np.where(ped, PEDESTRIAN, np.where(cyc, CYCLIST, VEHICLE))
    side = n_lanes[:, None] * w[:, None] + 2.0
    ag.anchor = np.where(ped[..., None], c_pos + (np.where(direction == 0, -side, side))[..., None] * normal,
                         ag.anchor)
    ag.group = np.where(ped, 1000 + np.arange(a)[None], ag.group)
    # the target's lane change starts near the current time (history barely shows it)
    delta = np.where(choice == 1, 1.0, np.where(choice == 2, -1.0, 0.0)) * w
    ag.lc_start[:, 0] = np.where(choice > 0, t0 + rng.uniform(-0.3, 0.35 * horizon, s_count), np.inf)
    ag.lc_dur[:, 0] = rng.uniform(3.0, 5.0, s_count)
    ag.lc_delta[:, 0] = delta
    # some neighbours change lane too, where a lane exists on that side
    nb_lc = (rng.random((s_count, a)) < 0.1) & (ag.kind == VEHICLE) & ag.active
    nb_lc[:, 0] = False
    left_ok = lane < n_lanes[:, None] - 1
    go_left = rng.random((s_count, a)) < 0.5
    sign = np.where(go_left & left_ok, 1.0, np.where(lane > 0, -1.0, 0.0))
    # oncoming lanes are mirrored: a change "left" for them is towards the centreline
    sign = np.where(direction == 0, sign, -sign)
    ag.lc_delta = np.where(nb_lc, sign * w[:, None], ag.lc_delta)
    ag.lc_start = np.where(nb_lc, rng.uniform(0.0, t0 + horizon, (s_count, a)), ag.lc_start)
    ag.lc_dur = np.where(nb_lc, rng.uniform(3.0, 5.0, (s_count, a)), ag.lc_dur)
    ag.lateral = np.zeros((s_count, a))
    return maneuver


def lay_out_intersection(rng, ag: Agents, t0: float, horizon: float, pedestrian_prob: float,
                         red_light_prob: float) -> np.ndarray:
    """4-way junction: arms 0..3 approach with heading arm*pi/2; straight / left / right."""
    s_count, a = ag.s.shape
    n_lanes = rng.integers(1, 3, s_count)  # incoming lanes per arm
    w = rng.uniform(3.2, 3.8, s_count)
    ag.lane_width[:] = w[:, None]
    half = rng.uniform(9.0, 13.0, s_count)  # half-size of the junction box
    t_arm = rng.integers(0, 4, s_count)
    choice = rng.integers(0, 3, s_count)  # 0 straight, 1 left, 2 right
    maneuver = np.array([_M["straight"], _M["left_turn"], _M["right_turn"]])[choice]
    t_lane = (rng.random(s_count) * n_lanes).astype(int)
    # Place the target so that it reaches the junction within the first part of the horizon.
    v_t = rng.uniform(6.0, 14.0, s_count)
    reach = rng.uniform(0.0, 0.45 * horizon, s_count)
    s_target = -np.maximum(v_t * (t0 + reach) * 0.85, 5.0)  # IDM slows turners: 0.85 margin
    offsets = np.arange(-110.0, 40.0, SLOT)
    n_pos = offsets.size
    ar, la, po = np.meshgrid(np.arange(4), np.arange(2), np.arange(n_pos), indexing="ij")
    ar, la, po = ar.ravel(), la.ravel(), po.ravel()
    exists = la[None] < n_lanes[:, None]
    # Slots are absolute distances relative to the junction, shifted by the target's start so
    # neighbours are spread around the target's approach.
    blocked = (ar[None] == t_arm[:, None]) & (la[None] == t_lane[:, None]) & (
        np.abs(offsets[po][None] - s_target[:, None]) < SLOT)
    slots = sample_slots(rng, exists & ~blocked, ag)
    arm = np.concatenate([t_arm[:, None], ar[slots]], 1)
    lane = np.concatenate([t_lane[:, None], la[slots]], 1)
    s0 = np.concatenate([s_target[:, None], offsets[po[slots]] + rng.uniform(-2, 2, (s_count, a - 1))], 1)
    ag.active[:, 1:] &= np.take_along_axis(exists & ~blocked, slots, 1)
    move = np.concatenate([choice[:, None], rng.choice(3, (s_count, a - 1), p=[0.5, 0.25, 0.25])], 1)
    theta = arm * (np.pi / 2)
    off = (lane + 0.5) * w[:, None]  # right of the centreline
    hb = half[:, None]
    u, n = unit(theta), unit(theta + np.pi / 2)
    ag.anchor = -hb[..., None] * u - off[..., None] * n
    ag.theta0 = theta
    r_left, r_right = hb + off, np.maximum(hb - off, 2.0)
    ag.kappa = np.where(move == 1, 1.0 / r_left, np.where(move == 2, -1.0 / r_right, 0.0))
    ag.arc_len = np.where(move == 1, np.pi / 2 * r_left, np.where(move == 2, np.pi / 2 * r_right, 0.0))
    ag.s = s0
    ag.group = arm * 8 + lane
    # pedestrians on the corner sidewalks, walking along the arm
    ped = (rng.random((s_count, a)) < pedestrian_prob) & ag.active
    ped[:, 0] = False
    ag.kind = np.where(ped, PEDESTRIAN, VEHICLE)
    ped_off = (n_lanes[:, None] * w[:, None] + 2.0)
    ag.anchor = np.where(ped[..., None], -hb[..., None] * u - ped_off[..., None] * n, ag.anchor)
    ag.kappa = np.where(ped, 0.0, ag.kappa)
    ag.arc_len = np.where(ped, 0.0, ag.arc_len)
    ag.group = np.where(ped, 1000 + np.arange(a)[None], ag.group)
    # signals: arms 0/2 and 1/3 alternate; the target's arm starts red with some probability
    red_target = rng.random(s_count) < red_light_prob
    t_green = t0 + rng.uniform(-1.0, horizon, s_count)
    target_parity = t_arm % 2
    red_arm = (arm % 2 == target_parity[:, None]) == red_target[:, None]
    # the other phase is red until the target's green (or, if the target is green, for a while)
    until = np.where(red_target, t_green, t0 + horizon + 10.0)
    ag.red_until = np.where(red_arm & ~ped, until[:, None], -np.inf)
    return maneuver
