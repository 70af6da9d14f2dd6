"""The embedded default data set: procedurally generated driving scenes, deterministic by seed.

Each scene has a hidden road (never given to the model: mfp is map-free):
- `straight`: a multi-lane road with oncoming traffic; the target keeps its lane or changes
  lane left/right, the decision starting around the current time so the history barely shows it;
- `curve`: the same on a constant-curvature road (radius 40-250 m, left or right);
- `intersection`: a 4-way junction with signal phases; the target approaches and goes straight,
  turns left or turns right (turning vehicles slow down for the curve, a weak cue in the history).
Vehicles and cyclists follow their lane with the Intelligent Driver Model (IDM) against the
agent ahead in the same lane and against red lights, so a braking leader changes the target's
future; some leaders brake hard at a random time. Pedestrians walk on the sidewalks.

Histories are observed with Gaussian noise plus sparse outlier spikes (metres in size) and some
neighbours enter late (their first steps are masked); futures are the clean simulated positions,
and some neighbours leave before the horizon ends. Every scene is placed at a random city-scale
position and orientation, so the target-centric transform is exercised as on real data.

Generation is vectorised over a chunk of scenes (`chunk_size`, the work unit of the cache): the
simulation loops over time steps only, with numpy operations over [scenes, agents].

Choices left open: the target's current observed position is never an outlier
(it defines the frame; real benchmarks' current positions are tracked boxes); the heading
fallback for a target that has not moved is its true path heading (as a data set with yaw would
supply); the simulation runs at 10 Hz and is subsampled for the 2 Hz preset.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from mfp.data.batch import AGENT_TYPES, MANEUVERS, Scene
from mfp.data.sources.base import SceneSource, Timing
from mfp.data.tracks import scenes_from_tracks

PRESETS: dict[str, Timing] = {
    "argoverse": Timing(dt=0.1, t_hist=20, t_fut=30),
    "nuscenes": Timing(dt=0.5, t_hist=5, t_fut=12),
}
ROAD_TYPES = ("straight", "curve", "intersection")
SPLIT_CODES = {"train": 0, "val": 1, "test": 2, "predict": 3}

_VEHICLE = AGENT_TYPES.index("vehicle")
_PEDESTRIAN = AGENT_TYPES.index("pedestrian")
_CYCLIST = AGENT_TYPES.index("cyclist")
_M = {name: i for i, name in enumerate(MANEUVERS)}

SIM_DT = 0.1  # simulation step (s); coarser presets are subsampled
WARMUP_S = 1.0  # simulated before the first history step so IDM transients settle
VEHICLE_LENGTH = 4.5
LEADER_EVERY = 5  # simulation steps between re-derivations of who follows whom
SLOT = 8.0  # spacing of candidate start positions along a lane (m)


@dataclass
class SyntheticConfig:
    """Everything that determines the generated scenes (and so the cache key)."""

    preset: str = "argoverse"
    num_scenes: int = 1000
    seed: int = 0
    chunk_size: int = 256
    road_probs: tuple[float, float, float] = (0.35, 0.25, 0.40)  # straight, curve, intersection
    mean_neighbors_range: tuple[float, float] = (6.0, 22.0)
    dense_scene_prob: float = 0.05  # scenes with 35-60 neighbours
    empty_scene_prob: float = 0.03  # scenes with the target alone
    max_neighbors: int = 60
    noise_std_range: tuple[float, float] = (0.03, 0.12)
    outlier_rate: float = 0.03  # fraction of observed history steps hit by a spike
    outlier_magnitude: tuple[float, float] = (1.0, 4.0)
    late_entry_rate: float = 0.25  # fraction of neighbours whose first history steps are masked
    early_exit_rate: float = 0.10  # fraction of neighbours that leave before the horizon ends
    pedestrian_prob: float = 0.08
    cyclist_prob: float = 0.05
    hard_brake_prob: float = 0.30  # scenes where the target's leader brakes hard at some point
    red_light_prob: float = 0.25  # intersections where the target's arm starts on red

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"synthetic preset {self.preset!r} is unknown; use one of {list(PRESETS)}")
        self.road_probs = tuple(float(p) for p in self.road_probs)
        if len(self.road_probs) != 3 or abs(sum(self.road_probs) - 1) > 1e-6:
            raise ValueError(f"road_probs {self.road_probs} must be 3 probabilities summing to 1 "
                             f"(for {ROAD_TYPES})")
        if not 0 <= self.max_neighbors <= 60:
            raise ValueError("max_neighbors must be within 0..60")

    @property
    def timing(self) -> Timing:
        return PRESETS[self.preset]


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _unit(theta: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(theta), np.sin(theta)], -1)


def _arc_offset(theta0: np.ndarray, kappa: np.ndarray, length: np.ndarray) -> np.ndarray:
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


class _Agents:
    """Per-agent parameters of one sub-batch of scenes, all arrays [S, A]."""

    def __init__(self, s_count: int, a: int):
        z = lambda dtype=np.float64: np.zeros((s_count, a), dtype)  # noqa: E731
        self.active = z(bool)
        self.kind = np.full((s_count, a), _VEHICLE, np.int64)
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
    def concat(cls, parts: list[_Agents]) -> _Agents:
        """Stack the scenes of several sub-batches with the same agent count."""
        out = cls.__new__(cls)
        for name in vars(parts[0]):
            setattr(out, name, np.concatenate([getattr(p, name) for p in parts], axis=0))
        return out


class SyntheticGenerator:
    """Generates chunks of scenes for one split; `chunk(i)` is deterministic in (config, split, i)."""

    GROUP = 64  # scenes simulated together (sorted by size within a chunk)

    def __init__(self, cfg: SyntheticConfig, split: str):
        self.cfg = cfg
        self.split = split
        self.timing = cfg.timing
        self.sub = max(1, int(round(self.timing.dt / SIM_DT)))
        self.sim_dt = self.timing.dt / self.sub

    # ----------------------------------------------------------------------------- public
    def chunk(self, index: int) -> list[Scene]:
        cfg = self.cfg
        start = index * cfg.chunk_size
        count = min(cfg.chunk_size, cfg.num_scenes - start)
        if count <= 0:
            return []
        rng = np.random.default_rng([cfg.seed, SPLIT_CODES.get(self.split, 9), index])
        roads = rng.choice(3, size=count, p=np.asarray(cfg.road_probs))
        n_nb = self._neighbour_counts(rng, count)
        scenes: list[Scene | None] = [None] * count
        # Simulate scenes of similar size together: each group is padded to its own largest
        # agent count, so a few dense scenes do not make every scene pay for 61 agents.
        by_size = np.argsort(n_nb, kind="stable")
        for g in range(0, count, self.GROUP):
            idx = by_size[g:g + self.GROUP]
            ids = [f"synthetic-{self.split}-{start + i:07d}" for i in idx]
            for i, scene in zip(idx, self._generate(rng, roads[idx], n_nb[idx], ids)):
                scenes[i] = scene
        return scenes  # type: ignore[return-value]

    # ----------------------------------------------------------------------------- sampling
    def _neighbour_counts(self, rng, count: int) -> np.ndarray:
        cfg = self.cfg
        lam = rng.uniform(*cfg.mean_neighbors_range, size=count)
        dense = rng.random(count) < cfg.dense_scene_prob
        lam = np.where(dense, rng.uniform(35, 60, size=count), lam)
        n = rng.poisson(lam)
        n = np.where(rng.random(count) < cfg.empty_scene_prob, 0, n)
        return np.clip(n, 0, cfg.max_neighbors)

    def _generate(self, rng, roads: np.ndarray, n_nb: np.ndarray, ids: list[str]) -> list[Scene]:
        tm = self.timing
        a = int(n_nb.max()) + 1
        t0 = WARMUP_S + (tm.t_hist - 1) * tm.dt  # current time since the start of the simulation
        parts, maneuvers, order = [], [], []
        for road in range(3):
            sel = np.flatnonzero(roads == road)
            if sel.size == 0:
                continue
            ag = _Agents(sel.size, a)
            ag.active[:] = np.arange(a)[None] < (n_nb[sel] + 1)[:, None]
            if ROAD_TYPES[road] == "intersection":
                maneuvers.append(self._setup_intersection(rng, ag, t0))
            else:
                maneuvers.append(self._setup_road(rng, ag, t0, curved=ROAD_TYPES[road] == "curve"))
            parts.append(ag)
            order.append(sel)
        ag = _Agents.concat(parts)
        sel = np.concatenate(order)
        self._setup_common(rng, ag, t0)
        xy, heading = self._simulate(ag)  # [S, A, T, 2] clean, local road frame
        scenes = self._observe(rng, ag, xy, heading, np.concatenate(maneuvers), [ids[i] for i in sel])
        out: list[Scene | None] = [None] * len(ids)
        for i, scene in zip(sel, scenes):
            out[i] = scene
        return out  # type: ignore[return-value]

    def _setup_common(self, rng, ag: _Agents, t0: float) -> None:
        """Speeds, driver parameters, braking events and lateral wander shared by all roads."""
        cfg, tm = self.cfg, self.timing
        s_count, a = ag.s.shape
        ped = ag.kind == _PEDESTRIAN
        cyc = ag.kind == _CYCLIST
        ag.v0 = np.where(ped, rng.uniform(0.8, 1.7, (s_count, a)),
                         np.where(cyc, rng.uniform(3.5, 7.0, (s_count, a)),
                                  rng.uniform(7.0, 16.0, (s_count, a))))
        ag.v0[:, 0] = rng.uniform(6.0, 15.0, s_count)  # the target is always a vehicle
        ag.v = ag.v0 * rng.uniform(0.7, 1.0, (s_count, a))
        ag.headway = rng.uniform(1.0, 2.0, (s_count, a))
        ag.wander_amp = np.where(ped, 0.3, 0.15) * rng.random((s_count, a))
        ag.wander_freq = rng.uniform(0.05, 0.25, (s_count, a))
        ag.wander_phase = rng.uniform(0, 2 * np.pi, (s_count, a))
        # A hard-braking vehicle somewhere ahead: a random non-target vehicle brakes to 0-30 %
        # of its desired speed at a time within the prediction horizon; followers react via IDM.
        horizon = tm.t_fut * tm.dt
        brake_scene = rng.random(s_count) < cfg.hard_brake_prob
        t_b = t0 + rng.uniform(-0.5, 0.6 * horizon, s_count)
        cand = ag.active & (ag.kind == _VEHICLE)
        cand[:, 0] = False
        # prefer agents in the target's lane group and just ahead of it: weight by proximity
        ahead = (ag.group == ag.group[:, :1]) & (ag.s > ag.s[:, :1])
        score = np.where(cand, rng.random((s_count, a)) + 2.0 * ahead, -1.0)
        pick = np.argmax(score, axis=1)
        rows = np.flatnonzero(brake_scene & (score.max(1) >= 0))
        ag.brake_time[rows, pick[rows]] = t_b[rows]
        ag.brake_factor[rows, pick[rows]] = rng.uniform(0.0, 0.3, rows.size)

    def _sample_slots(self, rng, free: np.ndarray, ag: _Agents) -> np.ndarray:
        """Choose distinct candidate slots for the neighbours of each scene.

        free: [S, n_slots] bool, slots not blocked by the target. Returns [S, A-1] slot indices;
        entries for inactive agents are arbitrary.
        """
        keys = np.where(free, rng.random(free.shape), 2.0)
        order = np.argsort(keys, axis=1)
        return order[:, : ag.s.shape[1] - 1]

    def _setup_road(self, rng, ag: _Agents, t0: float, curved: bool) -> np.ndarray:
        """Straight or curved multi-lane road with oncoming lanes; target keeps or changes lane."""
        tm = self.timing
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
        slots = self._sample_slots(rng, exists & ~blocked, ag)  # [S, A-1]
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
        c_pos = _arc_offset(np.zeros_like(l_anchor), np.broadcast_to(kc, l_anchor.shape), l_anchor)
        c_head = kc * l_anchor
        normal = _unit(c_head + np.pi / 2)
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
        ped = (u < self.cfg.pedestrian_prob) & ag.active
        cyc = (u >= self.cfg.pedestrian_prob) & (u < self.cfg.pedestrian_prob + self.cfg.cyclist_prob) & ag.active
        ped[:, 0] = cyc[:, 0] = False
        ag.kind = np.where(ped, _PEDESTRIAN, np.where(cyc, _CYCLIST, _VEHICLE))
        side = n_lanes[:, None] * w[:, None] + 2.0
        ag.anchor = np.where(ped[..., None], c_pos + (np.where(direction == 0, -side, side))[..., None] * normal,
                             ag.anchor)
        ag.group = np.where(ped, 1000 + np.arange(a)[None], ag.group)
        # the target's lane change starts near the current time (history barely shows it)
        horizon = tm.t_fut * tm.dt
        delta = np.where(choice == 1, 1.0, np.where(choice == 2, -1.0, 0.0)) * w
        ag.lc_start[:, 0] = np.where(choice > 0, t0 + rng.uniform(-0.3, 0.35 * horizon, s_count), np.inf)
        ag.lc_dur[:, 0] = rng.uniform(3.0, 5.0, s_count)
        ag.lc_delta[:, 0] = delta
        # some neighbours change lane too, where a lane exists on that side
        nb_lc = (rng.random((s_count, a)) < 0.1) & (ag.kind == _VEHICLE) & ag.active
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

    def _setup_intersection(self, rng, ag: _Agents, t0: float) -> np.ndarray:
        """4-way junction: arms 0..3 approach with heading arm*pi/2; straight / left / right."""
        cfg, tm = self.cfg, self.timing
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
        horizon = tm.t_fut * tm.dt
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
        slots = self._sample_slots(rng, exists & ~blocked, ag)
        arm = np.concatenate([t_arm[:, None], ar[slots]], 1)
        lane = np.concatenate([t_lane[:, None], la[slots]], 1)
        s0 = np.concatenate([s_target[:, None], offsets[po[slots]] + rng.uniform(-2, 2, (s_count, a - 1))], 1)
        ag.active[:, 1:] &= np.take_along_axis(exists & ~blocked, slots, 1)
        move = np.concatenate([choice[:, None], rng.choice(3, (s_count, a - 1), p=[0.5, 0.25, 0.25])], 1)
        theta = arm * (np.pi / 2)
        off = (lane + 0.5) * w[:, None]  # right of the centreline
        hb = half[:, None]
        u, n = _unit(theta), _unit(theta + np.pi / 2)
        ag.anchor = -hb[..., None] * u - off[..., None] * n
        ag.theta0 = theta
        r_left, r_right = hb + off, np.maximum(hb - off, 2.0)
        ag.kappa = np.where(move == 1, 1.0 / r_left, np.where(move == 2, -1.0 / r_right, 0.0))
        ag.arc_len = np.where(move == 1, np.pi / 2 * r_left, np.where(move == 2, np.pi / 2 * r_right, 0.0))
        ag.s = s0
        ag.group = arm * 8 + lane
        # pedestrians on the corner sidewalks, walking along the arm
        ped = (rng.random((s_count, a)) < cfg.pedestrian_prob) & ag.active
        ped[:, 0] = False
        ag.kind = np.where(ped, _PEDESTRIAN, _VEHICLE)
        ped_off = (n_lanes[:, None] * w[:, None] + 2.0)
        ag.anchor = np.where(ped[..., None], -hb[..., None] * u - ped_off[..., None] * n, ag.anchor)
        ag.kappa = np.where(ped, 0.0, ag.kappa)
        ag.arc_len = np.where(ped, 0.0, ag.arc_len)
        ag.group = np.where(ped, 1000 + np.arange(a)[None], ag.group)
        # signals: arms 0/2 and 1/3 alternate; the target's arm starts red with some probability
        red_target = rng.random(s_count) < cfg.red_light_prob
        t_green = t0 + rng.uniform(-1.0, horizon, s_count)
        target_parity = t_arm % 2
        red_arm = (arm % 2 == target_parity[:, None]) == red_target[:, None]
        # the other phase is red until the target's green (or, if the target is green, for a while)
        until = np.where(red_target, t_green, t0 + horizon + 10.0)
        ag.red_until = np.where(red_arm & ~ped, until[:, None], -np.inf)
        return maneuver

    # ----------------------------------------------------------------------------- dynamics
    def _simulate(self, ag: _Agents) -> tuple[np.ndarray, np.ndarray]:
        """IDM along each path; returns clean positions [S, A, T, 2] and headings [S, A, T]."""
        tm = self.timing
        n_rec = tm.t_hist + tm.t_fut
        warm = int(round(WARMUP_S / self.sim_dt))
        n_steps = warm + (n_rec - 1) * self.sub + 1
        s_count, a = ag.s.shape
        a_max, b_comf, s_min, a_lat = 1.5, 2.0, 2.0, 2.5
        ped = ag.kind == _PEDESTRIAN
        follower = ag.active & ~ped
        abs_k = np.abs(ag.kappa)
        v_curve = np.where(abs_k > 1e-9, np.sqrt(a_lat / np.maximum(abs_k, 1e-9)), np.inf)
        s_rec = np.empty((s_count, a, n_rec))
        rec_steps = warm + np.arange(n_rec) * self.sub
        rows = np.arange(s_count)[:, None]
        s, v = ag.s.copy(), ag.v.copy()
        leader = np.zeros((s_count, a), np.int64)
        has_leader = np.zeros((s_count, a), bool)
        red_active = np.isfinite(ag.red_until) & (ag.red_until > 0)
        brake_v0 = ag.v0 * ag.brake_factor
        v_curve_sq = v_curve ** 2
        inv_sqrt_ab = 1.0 / (2 * np.sqrt(a_max * b_comf))
        rec = 0
        for step in range(n_steps):
            t = step * self.sim_dt
            if step == rec_steps[rec]:
                s_rec[:, :, rec] = s
                rec += 1
                if rec == n_rec:
                    break
            if step % LEADER_EVERY == 0:
                # Who follows whom changes only through lane changes and entries, so the leaders
                # are re-derived every LEADER_EVERY steps: sort by (lane, s) within each scene
                # and take the next agent in the same lane. The lane switches halfway through a
                # lane change.
                frac = _smoothstep((t - ag.lc_start) / ag.lc_dur)
                group = ag.group + np.round(ag.lc_delta * frac / ag.lane_width).astype(np.int64)
                key = np.where(follower, group * 1e6 + s, np.inf)
                order = np.argsort(key, axis=1)
                g_o = np.where(np.take_along_axis(follower, order, 1),
                               np.take_along_axis(group, order, 1), -1)
                same = np.zeros((s_count, a), bool)
                same[:, :-1] = (g_o[:, 1:] == g_o[:, :-1]) & (g_o[:, :-1] >= 0)
                nxt = np.empty_like(order)
                nxt[:, :-1] = order[:, 1:]
                nxt[:, -1] = order[:, -1]
                leader[rows, order] = nxt
                has_leader[rows, order] = same
            gap = np.where(has_leader, np.take_along_axis(s, leader, 1) - s - VEHICLE_LENGTH, np.inf)
            v_lead = np.where(has_leader, np.take_along_axis(v, leader, 1), 0.0)
            # red light: a stopped virtual leader at the stop line, if the agent can still stop
            d_stop = -1.5 - s
            red = red_active & (t < ag.red_until) & (d_stop > 0.5) & (d_stop * 10.0 > v * v) & (d_stop < gap)
            gap = np.where(red, d_stop, gap)
            v_lead = np.where(red, 0.0, v_lead)
            # desired speed: braking events and slowing for curves ahead
            v0 = np.where(t >= ag.brake_time, brake_v0, ag.v0)
            allowed = np.where(s < 0, np.sqrt(v_curve_sq + 2.4 * np.maximum(-s, 0.0)),
                               np.where(s <= ag.arc_len, v_curve, np.inf))
            v0 = np.maximum(np.minimum(v0, allowed), 0.1)
            s_star = s_min + v * ag.headway + v * (v - v_lead) * inv_sqrt_ab
            ratio = np.maximum(s_star, 0) / np.maximum(gap, 0.1)  # 0 without a leader (gap = inf)
            acc = np.clip(a_max * (1 - (v / v0) ** 4 - ratio * ratio), -9.0, a_max)
            v_new = np.where(ped, ag.v0, np.maximum(v + acc * self.sim_dt, 0.0))
            s = s + 0.5 * (v + v_new) * self.sim_dt
            v = v_new
        # lateral offsets (lane changes and wander) are kinematic: evaluate them at the recorded times
        t_rec = (rec_steps * self.sim_dt)[None, None, :]
        frac = _smoothstep((t_rec - ag.lc_start[..., None]) / ag.lc_dur[..., None])
        lat_rec = (ag.lateral[..., None] + ag.lc_delta[..., None] * frac
                   + ag.wander_amp[..., None] * np.sin(2 * np.pi * ag.wander_freq[..., None] * t_rec
                                                        + ag.wander_phase[..., None]))
        return path_pose(ag.anchor[:, :, None, :], ag.theta0[..., None], ag.kappa[..., None],
                         ag.arc_len[..., None], s_rec, lateral=lat_rec)

    # ----------------------------------------------------------------------------- sensing
    def _observe(self, rng, ag: _Agents, xy, heading, maneuver, ids) -> list[Scene]:
        cfg, tm = self.cfg, self.timing
        s_count, a, t_total, _ = xy.shape
        t_h = tm.t_hist
        # Compact the active agents to the front (target stays at 0) so padding is at the end.
        kind, active = ag.kind, ag.active
        if (np.diff(active.astype(np.int8), axis=1) > 0).any():  # a gap before a real agent
            order = np.argsort(~active, axis=1, kind="stable")
            take = lambda arr: np.take_along_axis(arr, order.reshape(order.shape + (1,) * (arr.ndim - 2)), 1)  # noqa: E731
            xy, heading, kind, active = take(xy), take(heading), take(kind), take(active)
        n_agents = active.sum(1)
        valid = np.repeat(active[..., None], t_total, -1)
        # late entries: first k history steps unobserved (neighbours only)
        late = (rng.random((s_count, a)) < cfg.late_entry_rate) & active
        late[:, 0] = False
        first = np.where(late, rng.integers(1, t_h, (s_count, a)), 0)
        valid[:, :, :t_h] &= np.arange(t_h)[None, None] >= first[..., None]
        # early exits: neighbours leave somewhere in the future
        gone = (rng.random((s_count, a)) < cfg.early_exit_rate) & active
        gone[:, 0] = False
        last = np.where(gone, rng.integers(t_h, t_total, (s_count, a)), t_total)
        valid &= np.arange(t_total)[None, None] < last[..., None]
        # observation noise and outlier spikes on histories only
        obs = xy.copy()
        sigma = rng.uniform(*cfg.noise_std_range, (s_count, 1, 1, 1))
        obs[:, :, :t_h] += sigma * rng.standard_normal((s_count, a, t_h, 2))
        spike = rng.random((s_count, a, t_h)) < cfg.outlier_rate
        spike[:, 0, -1] = False  # the target's current position defines the frame
        mag = rng.uniform(*cfg.outlier_magnitude, (s_count, a, t_h))
        ang = rng.uniform(0, 2 * np.pi, (s_count, a, t_h))
        obs[:, :, :t_h] += (spike * mag)[..., None] * _unit(ang)
        # a random city-scale placement of the whole scene
        rot = rng.uniform(-np.pi, np.pi, s_count)
        shift = rng.uniform(-3000.0, 3000.0, (s_count, 2))
        c, s_ = np.cos(rot)[:, None, None], np.sin(rot)[:, None, None]
        gx = c * obs[..., 0] - s_ * obs[..., 1] + shift[:, None, None, 0]
        gy = s_ * obs[..., 0] + c * obs[..., 1] + shift[:, None, None, 1]
        glob = np.stack([gx, gy], -1)
        true_heading = heading[:, 0, t_h - 1] + rot
        return scenes_from_tracks(
            glob, valid, n_agents, kind, t_hist=t_h, dt=tm.dt, scene_ids=ids,
            maneuver=maneuver, heading_fallback=true_heading,
        )


class SyntheticSource(SceneSource):
    """The embedded default: per split, `num_scenes` procedurally generated scenes.

    Args mirror `conf/data/synthetic.yaml`: a preset ("argoverse" 10 Hz 20/30 or "nuscenes"
    2 Hz 5/12), scene counts per split and the generator knobs of `SyntheticConfig`.
    """

    name = "synthetic"

    def __init__(self, preset: str = "argoverse", num_scenes: dict | None = None, seed: int = 0,
                 **generator):
        counts = dict(num_scenes or {"train": 1000, "val": 200, "test": 200})
        self.configs = {
            split: SyntheticConfig(preset=preset, num_scenes=int(n), seed=seed, **generator)
            for split, n in counts.items()
        }
        self.timing = PRESETS[preset]

    def _cfg(self, split: str) -> SyntheticConfig:
        if split not in self.configs:
            raise KeyError(f"synthetic data has no split {split!r}; configured: {list(self.configs)}")
        return self.configs[split]

    def work_units(self, split: str) -> list[int]:
        cfg = self._cfg(split)
        return list(range(-(-cfg.num_scenes // cfg.chunk_size)))

    def load_unit(self, split: str, unit: int) -> list[Scene]:
        return SyntheticGenerator(self._cfg(split), split).chunk(int(unit))

    def fingerprint(self, split: str) -> dict:
        return {"source": self.name, "split": split, "generator_version": 2, **asdict(self._cfg(split))}
