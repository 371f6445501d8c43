"""Built-in synthetic scenes (no data folder needed), in the same `Scene` format.

Each scene is a multi-lane road (2-4 lanes of `LANE_WIDTH` m) whose reference line is a
circular arc of constant curvature kappa (half the scenes straight, kappa = 0, the others
1/R with R in [80, 400] m, either direction). Vehicles move in Frenet coordinates (s along
the reference line, d to its left):

- longitudinal: IDM (desired speed v_des in [8, 30] m/s, time headway 1.5 s, gap 2 m,
  a_max 1.5 m/s^2, b 2 m/s^2) behind the nearest vehicle ahead in the same lane;
- lateral: first-order tracking of the target lane centre, d' = clip(k (d* - d), +-1 m/s)
  with k = 0.8 1/s; a vehicle changes lane (target d* moves to a neighbour lane) at a
  random step with probability `LANE_CHANGE_PROB`, only into a free gap (nobody within
  15 m along s); vehicles merging into a lane count as leaders there.

Actors start at least 10 m (along s) from earlier vehicles of their lane, and actors that
come within a margin of touching the ego anywhere in the window are removed, so the expert
is a collision-free demonstration.

Cartesian position at (s, d) is ref(s) + d n(s); speed and heading follow from
(s' (1 - kappa d), d'). The ego (vehicle 0) is simulated for H + T steps around t0 and
becomes the expert; the others are the actors. As for real data the lanes are what the map
shows at t0: the centerline of the lane the ego is in at t0 and its neighbours (the side
lanes), from 10 m behind to max(60, 3 v0) m ahead; no lane change of the future leaks in
(`meta["lane_change"]`, a label, says whether the ego ends in another lane). Controls and
predictions come from `scenes.finish_scenes` (dynamics inverse,
`predict_actors`), exactly as for real data. Deterministic by seed (numpy Generator).
"""

from __future__ import annotations

import numpy as np

from flowplan_jax.data.scenes import SceneBatch, SceneConfig, finish_scenes
from flowplan_jax.geometry import resample_polyline
from flowplan_jax.types import EGO_LENGTH, EGO_WIDTH

__all__ = ["LANE_CHANGE_PROB", "LANE_WIDTH", "synthetic_scenes"]

LANE_WIDTH = 3.6  # m
LANE_CHANGE_PROB = 0.25
_YAW_STEPS = 11


def _ref(s: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference arc: x, y (m) and heading (rad) at arc length s, curvature kappa."""
    theta = kappa * s
    # x = sin(k s) / k, y = (1 - cos(k s)) / k, written with sinc to be exact at k = 0.
    half = 0.5 * theta
    chord = s * np.sinc(half / np.pi)
    return chord * np.cos(half), chord * np.sin(half), theta


def _cartesian(s, d, kappa):
    x, y, theta = _ref(s, kappa)
    return x - d * np.sin(theta), y + d * np.cos(theta), theta


def _lane_line(
    index: int, num_lanes: int, s_grid: np.ndarray, kappa: float, frame: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame centre line `(P, 2)` of lane `index` at stations `s_grid` `(P,)` and its
    mask (all False for a lane the road does not have); `frame` = (x0, y0, theta0)."""
    p = len(s_grid)
    if not 0 <= index < num_lanes:
        return np.zeros((p, 2)), np.zeros((p,), bool)
    rx, ry, _ = _cartesian(s_grid, np.full(p, (index + 0.5) * LANE_WIDTH), kappa)
    c, s = np.cos(frame[2]), np.sin(frame[2])
    dx, dy = rx - frame[0], ry - frame[1]
    route = np.stack([c * dx + s * dy, -s * dx + c * dy], -1)
    return resample_polyline(route, p)  # uniform, ~ total / (P - 1) apart


def _simulate(rng: np.random.Generator, num: int, config: SceneConfig):
    """Frenet simulation of `num` scenes; returns per-scene arrays over H+T+1 steps."""
    dt = config.dt
    steps = config.history_steps + config.horizon_steps + 1
    max_veh = 1 + min(config.max_actors, 8)
    lanes = rng.integers(2, 5, size=num)
    curved = rng.random(num) < 0.5
    radius = rng.uniform(80.0, 400.0, size=num)
    kappa = np.where(curved, rng.choice([-1.0, 1.0], size=num) / radius, 0.0)
    exists = np.zeros((num, max_veh), bool)
    exists[:, 0] = True
    n_act = rng.integers(2, max_veh, size=num)
    exists[:, 1:] = np.arange(1, max_veh)[None] <= n_act[:, None]
    lane = np.floor(rng.random((num, max_veh)) * lanes[:, None]).astype(np.int64)
    # Offsets from the ego at t0 (nearby, within the actor radius); the start positions are
    # shifted back by the speed difference over the history so that they hold at t0.
    s = rng.uniform(-35.0, 45.0, size=(num, max_veh))
    s[:, 0] = 0.0
    # Keep actors in the ego's lane clear of it.
    same = (lane == lane[:, :1]) & (np.abs(s) < 12.0)
    same[:, 0] = False
    s = np.where(same, np.sign(s + 1e-3) * 12.0 + s, s)
    v_des = rng.uniform(8.0, 30.0, size=(num, max_veh))
    v = np.clip(v_des * rng.uniform(0.7, 1.0, size=(num, max_veh)), 1.0, None)
    s = s - (v - v[:, :1]) * config.history_steps * dt
    # Drop an actor placed within 10 m (along s) of an earlier vehicle of its lane.
    same_lane = lane[:, :, None] == lane[:, None, :]
    close = np.abs(s[:, :, None] - s[:, None, :]) < 10.0
    earlier = np.tri(max_veh, k=-1, dtype=bool)[None]  # [i, j] = j < i
    exists &= ~np.any(same_lane & close & earlier & exists[:, None, :], axis=2)
    d = (lane + 0.5) * LANE_WIDTH + rng.normal(0.0, 0.15, size=(num, max_veh))
    target = lane.copy()
    change_step = np.where(
        rng.random((num, max_veh)) < LANE_CHANGE_PROB, rng.integers(0, steps, (num, max_veh)), -1
    )
    change_dir = rng.choice([-1, 1], size=(num, max_veh))
    is_ego = np.arange(max_veh)[None] == 0
    lengths = np.where(is_ego, EGO_LENGTH, rng.uniform(4.0, 5.5, (num, max_veh)))
    widths = np.where(is_ego, EGO_WIDTH, rng.uniform(1.7, 2.1, (num, max_veh)))

    out_s, out_d, out_sd, out_dd = (np.zeros((num, max_veh, steps)) for _ in range(4))
    out_lane_from = lane.copy()
    change_s = np.full((num, max_veh), np.nan)  # s where the lane boundary is crossed
    for t in range(steps):  # time recurrence of a host-side generator
        new_target = np.clip(target + change_dir, 0, lanes[:, None] - 1)
        # A lane change starts only into a free gap (nobody within 15 m along s).
        cur = np.floor(d / LANE_WIDTH)
        occupied = (
            (cur[:, None, :] == new_target[:, :, None])
            & (np.abs(s[:, None, :] - s[:, :, None]) < 15.0)
            & exists[:, None, :]
        )
        start = (change_step == t) & (new_target != target) & ~np.any(occupied, axis=2)
        target = np.where(start, new_target, target)
        # IDM leader in the same (current) lane.
        cur_lane = np.floor(d / LANE_WIDTH)
        gap = s[:, None, :] - s[:, :, None] - 0.5 * (lengths[:, None, :] + lengths[:, :, None])
        # Leaders: vehicles ahead in my lane or merging into it (their target lane).
        ahead = (
            (s[:, None, :] > s[:, :, None])
            & (
                (cur_lane[:, None, :] == cur_lane[:, :, None])
                | (target[:, None, :] == cur_lane[:, :, None])
            )
            & exists[:, None, :]
        )
        gap = np.where(ahead, gap, np.inf)
        j = np.argmin(gap, axis=2)
        g = np.take_along_axis(gap, j[..., None], 2)[..., 0]
        v_lead = np.take_along_axis(v, j, 1)
        s_star = 2.0 + v * 1.5 + v * (v - v_lead) / (2.0 * np.sqrt(1.5 * 2.0))
        ratio = np.maximum(s_star, 0.0) / np.maximum(g, 0.5)
        interact = np.where(np.isfinite(g), ratio**2, 0.0)
        acc = 1.5 * (1.0 - (v / v_des) ** 4 - interact)
        acc = np.clip(acc, -6.0, 1.5)
        d_target = (target + 0.5) * LANE_WIDTH
        d_dot = np.clip(0.8 * (d_target - d), -1.0, 1.0)
        out_s[..., t], out_d[..., t], out_sd[..., t], out_dd[..., t] = s, d, v, d_dot
        s = s + v * dt + 0.5 * np.maximum(acc, -v / dt) * dt * dt
        v = np.maximum(v + acc * dt, 0.0)
        d_next = d + d_dot * dt
        boundary = (np.maximum(lane, target)) * LANE_WIDTH  # between start and target lane
        crossed = (target != lane) & ((d - boundary) * (d_next - boundary) <= 0)
        change_s = np.where(crossed & np.isnan(change_s), s, change_s)
        d = d_next
    # The expert is a collision-free demonstration: drop actors that come within a margin
    # of touching the ego anywhere in the window (Frenet box test, 0.5 m / 0.3 m margins).
    near_s = np.abs(out_s - out_s[:, :1]) < 0.5 * (lengths[..., None] + lengths[:, :1, None]) + 0.5
    near_d = np.abs(out_d - out_d[:, :1]) < 0.5 * (widths[..., None] + widths[:, :1, None]) + 0.3
    touching = np.any(near_s & near_d, axis=-1)
    touching[:, 0] = False
    exists &= ~touching
    # A change that has not reached the boundary by the end: extrapolate at 1 m/s lateral.
    pending = (target != lane) & np.isnan(change_s)
    remaining = np.abs((np.maximum(lane, target)) * LANE_WIDTH - d)
    change_s = np.where(pending, s + v * remaining / 1.0, change_s)
    return {
        "kappa": kappa,
        "lanes": lanes,
        "exists": exists,
        "s": out_s,
        "d": out_d,
        "s_dot": out_sd,
        "d_dot": out_dd,
        "lane_from": out_lane_from,
        "target": target,
        "change_s": change_s,
        "size": np.stack([lengths, widths], -1),
    }


def synthetic_scenes(
    num_scenes: int, *, seed: int, config: SceneConfig = SceneConfig()
) -> SceneBatch:
    """`num_scenes` synthetic scenes, deterministic by `seed`.

    Returns a `SceneBatch` (numpy float32 / bool, leading axis `num_scenes`) with meta dicts
    (`file` = "synthetic", `vehicle_id` = scene index, `t0` = H, `location` = "synthetic",
    `curvature`, `num_lanes`, `lane_change`).
    """
    if num_scenes < 1:
        raise ValueError(f"synthetic_scenes: num_scenes must be >= 1, got {num_scenes}")
    rng = np.random.default_rng(seed)
    sim = _simulate(rng, num_scenes, config)
    h, horizon = config.history_steps, config.horizon_steps
    kappa = sim["kappa"][:, None, None]
    x, y, theta = _cartesian(sim["s"], sim["d"], kappa)
    v_long = sim["s_dot"] * (1.0 - kappa * sim["d"])
    heading = theta + np.arctan2(sim["d_dot"], np.maximum(v_long, 1e-3))
    speed = np.hypot(v_long, sim["d_dot"])
    ox, oy, oth = x[:, 0, h], y[:, 0, h], heading[:, 0, h]
    c, s_ = np.cos(oth)[:, None, None], np.sin(oth)[:, None, None]
    dx, dy = x - ox[:, None, None], y - oy[:, None, None]
    ex, ey = c * dx + s_ * dy, -s_ * dx + c * dy
    eth = heading - oth[:, None, None]
    raws, metas = [], []
    num_a = config.max_actors
    p = config.num_centerline_points
    for i in range(num_scenes):  # host-side packing of each scene's arrays
        ego = np.stack([ex[i, 0], ey[i, 0], eth[i, 0], speed[i, 0]], -1)
        ego[h, :3] = 0.0
        v0 = float(speed[i, 0, h])
        ahead = max(config.route_ahead_min, config.route_ahead_time * v0)
        s0 = sim["s"][i, 0, h]
        s_grid = np.linspace(s0 - config.route_behind, s0 + ahead, p)
        # Lanes from the map at t0: the lane the ego is in now and its neighbours.
        num_lanes = int(sim["lanes"][i])
        lane_now = int(np.clip(np.floor(sim["d"][i, 0, h] / LANE_WIDTH), 0, num_lanes - 1))
        frame = (ox[i], oy[i], oth[i])
        (centerline, cmask), left, right = (
            _lane_line(lane_now + k, num_lanes, s_grid, sim["kappa"][i], frame)
            for k in (0, 1, -1)  # current, left, right: d grows to the left
        )
        lane_end = int(np.clip(np.floor(sim["d"][i, 0, -1] / LANE_WIDTH), 0, num_lanes - 1))

        others = np.flatnonzero(sim["exists"][i, 1:]) + 1
        dist = np.hypot(ex[i, others, h], ey[i, others, h])
        others = others[dist <= config.actor_radius][:num_a]
        n = len(others)
        actor_state = np.zeros((num_a, 4))
        actor_size = np.zeros((num_a, 2))
        actor_mask = np.zeros(num_a, bool)
        fut = np.zeros((num_a, horizon, 3))
        fmask = np.zeros((num_a, horizon), bool)
        yaw = np.zeros((num_a, _YAW_STEPS))
        ymask = np.zeros((num_a, _YAW_STEPS), bool)
        if n:
            actor_state[:n] = np.stack(
                [ex[i, others, h], ey[i, others, h], eth[i, others, h], speed[i, others, h]], -1
            )
            actor_size[:n] = sim["size"][i, others]
            actor_mask[:n] = True
            fut[:n] = np.stack([ex[i, others, h + 1 :], ey[i, others, h + 1 :],
                                eth[i, others, h + 1 :]], -1)
            fmask[:n] = True
            yaw[:n] = eth[i, others, h - _YAW_STEPS + 1 : h + 1]
            ymask[:n] = True
        raws.append(
            {
                "history_states": ego[: h + 1],
                "expert_states": ego[h:],
                "ego_size": sim["size"][i, 0],
                "centerline": centerline,
                "centerline_mask": cmask,
                "side_lanes": np.stack([left[0], right[0]]),
                "side_lanes_mask": np.stack([left[1], right[1]]),
                "speed_limit": np.float64(0.0),
                "actor_state": actor_state,
                "actor_size": actor_size,
                "actor_mask": actor_mask,
                "actor_future": fut,
                "actor_future_mask": fmask,
                "yaw_history": yaw,
                "yaw_history_mask": ymask,
            }
        )
        metas.append(
            {
                "file": "synthetic",
                "benchmark_id": f"synthetic-{seed}",
                "map_id": "synthetic",
                "location": "synthetic",
                "vehicle_id": i,
                "t0": h,
                "ego_speed": v0,
                "curvature": float(sim["kappa"][i]),
                "num_lanes": int(sim["lanes"][i]),
                "lane_change": bool(lane_end != lane_now),
                "expert_lane": ("current", "left", "right")[
                    0 if lane_end == lane_now else (1 if lane_end > lane_now else 2)
                ],
                "num_actors": int(n),
            }
        )
    return SceneBatch(finish_scenes(raws, config), metas)
