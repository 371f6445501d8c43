"""Hand-made straight-road log-replay episodes (tests, demos): a road along +x, lanes 3.7 m
apart, an ego logged at constant speed and vehicles at constant speed."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from flowplan_jax.sim.replay import YAW_STEPS, Episode, SimConfig, with_actor_paths

__all__ = ["LANE_WIDTH", "straight_episode", "straight_states"]

LANE_WIDTH = 3.7  # m


def straight_states(x0: float, y0: float, v: float, steps: int, dt: float = 0.1) -> np.ndarray:
    """`(steps+1, 6)` states along +x at constant speed v from (x0, y0)."""
    t = np.arange(steps + 1) * dt
    out = np.zeros((steps + 1, 6), np.float32)
    out[:, 0] = x0 + v * t
    out[:, 1] = y0
    out[:, 3] = v
    return out


def straight_episode(
    config: SimConfig,
    actors: Sequence[tuple[float, float, float]] = (),
    *,
    ego_speed: float = 10.0,
    ego_y: float = 0.0,
    side_lanes: tuple[bool, bool] = (True, True),
    size: tuple[float, float] = (4.8, 1.9),
) -> Episode:
    """One unbatched Episode (numpy) on a straight road along +x.

    Args:
      config: shapes (S, T, H, R, M, route spacing).
      actors: (x0, y0, speed) of vehicles driving along +x at constant speed (t0 positions).
      ego_speed, ego_y: the logged ego (constant speed from (0, ego_y)); its route is the
        line y = ego_y.
      side_lanes: whether the left (y + 3.7) / right (y - 3.7) lanes exist.
      size: length, width of every vehicle (m).
    """
    scfg = config.scene
    h, horizon, s = scfg.history_steps, scfg.horizon_steps, config.max_steps
    dt = scfg.dt
    g, m, r = config.num_columns, config.max_candidates, config.route_points
    if len(actors) > m:
        raise ValueError(f"straight_episode: {len(actors)} actors > max_candidates {m}")
    xyh = np.zeros((m, g, 3), np.float32)
    speed = np.zeros((m, g), np.float32)
    present = np.zeros((m, g), bool)
    sizes = np.zeros((m, 2), np.float32)
    t = (np.arange(g) - (YAW_STEPS - 1)) * dt
    for i, (x0, y0, v) in enumerate(actors):
        xyh[i, :, 0] = x0 + v * t
        xyh[i, :, 1] = y0
        speed[i] = v
        present[i] = True
        sizes[i] = size
    route = np.zeros((r, 2), np.float32)
    route[:, 0] = np.arange(r) * config.route_spacing - config.route_behind
    route[:, 1] = ego_y
    side = np.stack([route + [0.0, LANE_WIDTH], route - [0.0, LANE_WIDTH]]).astype(np.float32)
    smask = np.stack([np.full((r,), side_lanes[0]), np.full((r,), side_lanes[1])])
    ep = Episode(
        history_states=straight_states(-ego_speed * h * dt, ego_y, ego_speed, h, dt),
        history_controls=np.zeros((h, 2), np.float32),
        expert_states=straight_states(0.0, ego_y, ego_speed, s + horizon, dt),
        expert_controls=np.zeros((s + horizon, 2), np.float32),
        expert_valid=np.ones((s + horizon + 1,), bool),
        step_valid=np.ones((s,), bool),
        ego_size=np.asarray(size, np.float32),
        route=route,
        route_mask=np.ones((r,), bool),
        actor_xyh=xyh,
        actor_speed=speed,
        actor_present=present,
        actor_size=sizes,
        side_routes=np.where(smask[..., None], side, 0.0).astype(np.float32),
        side_routes_mask=smask,
        speed_limit=np.float32(0.0),
    )
    return with_actor_paths(ep, config.path_points)
