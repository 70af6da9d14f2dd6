"""Driver behaviour of the synthetic data set (`mfp.data.sources.synthetic`): desired speeds,
headways, hard-braking events and lateral wander, then the Intelligent Driver Model (IDM) along
each agent's path against the agent ahead in the same lane and against red lights.

The simulation loops over time steps only, with numpy operations over [scenes, agents].
"""

from __future__ import annotations

import numpy as np

from mfp.data.sources.synthetic_roads import (
    CYCLIST,
    PEDESTRIAN,
    VEHICLE,
    Agents,
    path_pose,
    smoothstep,
)

WARMUP_S = 1.0  # simulated before the first history step so IDM transients settle
VEHICLE_LENGTH = 4.5
LEADER_EVERY = 5  # simulation steps between re-derivations of who follows whom


def assign_drivers(rng, ag: Agents, t0: float, horizon: float, hard_brake_prob: float) -> None:
    """Speeds, driver parameters, braking events and lateral wander shared by all roads."""
    s_count, a = ag.s.shape
    ped = ag.kind == PEDESTRIAN
    cyc = ag.kind == CYCLIST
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
    brake_scene = rng.random(s_count) < hard_brake_prob
    t_b = t0 + rng.uniform(-0.5, 0.6 * horizon, s_count)
    cand = ag.active & (ag.kind == VEHICLE)
    cand[:, 0] = False
    # prefer agents in the target's lane group and just ahead of it: weight by proximity
    ahead = (ag.group == ag.group[:, :1]) & (ag.s > ag.s[:, :1])
    score = np.where(cand, rng.random((s_count, a)) + 2.0 * ahead, -1.0)
    pick = np.argmax(score, axis=1)
    rows = np.flatnonzero(brake_scene & (score.max(1) >= 0))
    ag.brake_time[rows, pick[rows]] = t_b[rows]
    ag.brake_factor[rows, pick[rows]] = rng.uniform(0.0, 0.3, rows.size)


def simulate(ag: Agents, n_rec: int, sub: int, sim_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """IDM along each path; returns clean positions [S, A, T, 2] and headings [S, A, T]."""
    warm = int(round(WARMUP_S / sim_dt))
    n_steps = warm + (n_rec - 1) * sub + 1
    s_count, a = ag.s.shape
    a_max, b_comf, s_min, a_lat = 1.5, 2.0, 2.0, 2.5
    ped = ag.kind == PEDESTRIAN
    follower = ag.active & ~ped
    abs_k = np.abs(ag.kappa)
    v_curve = np.where(abs_k > 1e-9, np.sqrt(a_lat / np.maximum(abs_k, 1e-9)), np.inf)
    s_rec = np.empty((s_count, a, n_rec))
    rec_steps = warm + np.arange(n_rec) * sub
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
        t = step * sim_dt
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
            frac = smoothstep((t - ag.lc_start) / ag.lc_dur)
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
        v_new = np.where(ped, ag.v0, np.maximum(v + acc * sim_dt, 0.0))
        s = s + 0.5 * (v + v_new) * sim_dt
        v = v_new
    # lateral offsets (lane changes and wander) are kinematic: evaluate them at the recorded times
    t_rec = (rec_steps * sim_dt)[None, None, :]
    frac = smoothstep((t_rec - ag.lc_start[..., None]) / ag.lc_dur[..., None])
    lat_rec = (ag.lateral[..., None] + ag.lc_delta[..., None] * frac
               + ag.wander_amp[..., None] * np.sin(2 * np.pi * ag.wander_freq[..., None] * t_rec
                                                    + ag.wander_phase[..., None]))
    return path_pose(ag.anchor[:, :, None, :], ag.theta0[..., None], ag.kappa[..., None],
                     ag.arc_len[..., None], s_rec, lateral=lat_rec)
