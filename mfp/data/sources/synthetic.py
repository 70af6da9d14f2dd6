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
simulation loops over time steps only, with numpy operations over [scenes, agents]. The road
layouts live in `synthetic_roads`, the drivers and the IDM simulation in `synthetic_traffic`;
this module samples the scenes, observes them (noise, outliers, entries and exits) and is the
source.

Choices left open: the target's current observed position is never an outlier
(it defines the frame; real benchmarks' current positions are tracked boxes); the heading
fallback for a target that has not moved is its true path heading (as a data set with yaw would
supply); the simulation runs at 10 Hz and is subsampled for the 2 Hz preset.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from mfp.data.batch import Scene
from mfp.data.sources.base import SceneSource, Timing
from mfp.data.sources.synthetic_roads import Agents, lay_out_intersection, lay_out_road, unit
from mfp.data.sources.synthetic_traffic import WARMUP_S, assign_drivers, simulate
from mfp.data.tracks import scenes_from_tracks

PRESETS: dict[str, Timing] = {
    "argoverse": Timing(dt=0.1, t_hist=20, t_fut=30),
    "nuscenes": Timing(dt=0.5, t_hist=5, t_fut=12),
}
ROAD_TYPES = ("straight", "curve", "intersection")
SPLIT_CODES = {"train": 0, "val": 1, "test": 2, "predict": 3}

SIM_DT = 0.1  # simulation step (s); coarser presets are subsampled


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
        cfg, tm = self.cfg, self.timing
        a = int(n_nb.max()) + 1
        t0 = WARMUP_S + (tm.t_hist - 1) * tm.dt  # current time since the start of the simulation
        horizon = tm.t_fut * tm.dt
        parts, maneuvers, order = [], [], []
        for road in range(3):
            sel = np.flatnonzero(roads == road)
            if sel.size == 0:
                continue
            ag = Agents(sel.size, a)
            ag.active[:] = np.arange(a)[None] < (n_nb[sel] + 1)[:, None]
            if ROAD_TYPES[road] == "intersection":
                maneuvers.append(lay_out_intersection(rng, ag, t0, horizon, cfg.pedestrian_prob,
                                                      cfg.red_light_prob))
            else:
                maneuvers.append(lay_out_road(rng, ag, t0, horizon, cfg.pedestrian_prob,
                                              cfg.cyclist_prob, curved=ROAD_TYPES[road] == "curve"))
            parts.append(ag)
            order.append(sel)
        ag = Agents.concat(parts)
        sel = np.concatenate(order)
        assign_drivers(rng, ag, t0, horizon, cfg.hard_brake_prob)
        # [S, A, T, 2] clean positions in the local road frame, and headings [S, A, T]
        xy, heading = simulate(ag, tm.t_hist + tm.t_fut, self.sub, self.sim_dt)
        scenes = self._observe(rng, ag, xy, heading, np.concatenate(maneuvers), [ids[i] for i in sel])
        out: list[Scene | None] = [None] * len(ids)
        for i, scene in zip(sel, scenes):
            out[i] = scene
        return out  # type: ignore[return-value]

    # ----------------------------------------------------------------------------- sensing
    def _observe(self, rng, ag: Agents, xy, heading, maneuver, ids) -> list[Scene]:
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
        obs[:, :, :t_h] += (spike * mag)[..., None] * unit(ang)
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
