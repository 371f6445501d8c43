"""Reactive log-replay agents: each logged vehicle keeps its logged path, IDM sets its pace.

As Waymax's IDM sim agents, but anchored to the log. Every candidate vehicle i of an
episode moves along its own logged path (its logged positions as a polyline parameterised
by arc length, `actor_paths`), at an arc length sigma_i(k). Per 0.1 s step:

- **leaders**: every other vehicle j (the ego included) that is present, *ahead* along
  i's path (its centre projects beyond sigma_i) and inside i's *corridor*
  (|lateral distance to the path| < (w_i + w_j) / 2 + `corridor_margin`), with bumper gap
  g_ij = s_j - sigma_i - (l_i + l_j) / 2 below `lookahead` = max(`lookahead_min`,
  `lookahead_time` * v_i).
- **the log first**: while vehicle i is on its log, only a *constraining* leader counts:
  one whose simulated gap is smaller than its logged gap (the same pair at the same time in
  the log, +inf where j was not ahead in i's corridor in the log) by more than `gap_slack`
  (1 m; the logged corridor is `lateral_slack` = 0.5 m wider, so that a car at the corridor's
  edge does not flip in and out on centimetres of replay error).
  Without one, i replays its log exactly (position, heading and speed of the log column):
  a logged driver already reacted to the logged traffic, so the log is the best model of
  its behaviour while nothing differs. In particular, with the ego far away (or driving as
  logged) the whole traffic replays the log bit for bit.
- **IDM otherwise** (Treiber et al. 2000): a = a_max [1 - (v / v0)^delta - (s* / g)^2],
  s* = s0 + max(0, v T + v (v - v_l) / (2 sqrt(a_max b))), with the nearest constraining
  leader (or, once i lags behind its log, the nearest leader of any kind; the free-road
  term alone when there is none), clipped to [-`max_brake`, a_max]. The step advances
  sigma_i by (v + v') dt / 2 with v' = max(v + a dt, 0), but never beyond the logged arc
  length of the next column: a lagging vehicle catches up with its log (free-road IDM,
  v0 = its largest logged speed) and rejoins it, it never overtakes it.

Parameters (`IDMConfig`, the textbook highway values of Treiber & Kesting, "Traffic Flow
Dynamics", table 11.2, as in Waymax): v0 = the vehicle's largest logged speed in the
episode window (at least its current speed and 1 m/s), T = 1.5 s, s0 = 2 m, a_max =
1.5 m/s^2, b = 2.0 m/s^2, delta = 4; braking is clipped at 8 m/s^2 (a car's physical limit,
the ego's `BicycleConfig.min_accel`), since the IDM's (s*/g)^2 term is unbounded.

A lagging vehicle stays present while behind its log even where the log has ended (it
leaves the scene when it reaches the end of its logged path). Pure jnp inside the
episode's `lax.scan`, fixed shapes `(M, ...)`, vmappable over episodes.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.geometry import project_to_centerline

__all__ = ["IDMConfig", "actor_paths", "idm_acceleration", "path_pose", "reactive_step"]


@dataclasses.dataclass(frozen=True)
class IDMConfig:
    """IDM and leader-selection parameters (m, s); see the module docstring."""

    time_headway: float = 1.5  # T
    min_gap: float = 2.0  # s0
    max_accel: float = 1.5  # a_max
    comfort_brake: float = 2.0  # b
    delta: float = 4.0
    max_brake: float = 8.0
    corridor_margin: float = 0.5
    lookahead_min: float = 30.0
    lookahead_time: float = 4.0
    gap_slack: float = 1.0
    lateral_slack: float = 0.5


def actor_paths(
    actor_xyh: np.ndarray, actor_present: np.ndarray, num_points: int = 128
) -> dict[str, np.ndarray]:
    """Host numpy: each vehicle's logged path, uniform in arc length.

    Args:
      actor_xyh: `(M, G, 3)` logged x, y, heading per column; actor_present: `(M, G)`.
      num_points: Q path points.

    Returns:
      dict of `path` `(M, Q, 3)` x, y, heading at arc lengths j * spacing; `spacing`
      `(M,)` (m); `path_s` `(M, G)` logged arc length per column (0 before the first
      present column, held through gaps and after the last). A vehicle that moves less than
      1 m (or is padding) gets a 1 m straight path along its heading.
    """
    m, g, _ = actor_xyh.shape
    path = np.zeros((m, num_points, 3), np.float32)
    spacing = np.ones((m,), np.float32) / (num_points - 1)
    path_s = np.zeros((m, g), np.float32)
    for i in range(m):
        cols = np.flatnonzero(actor_present[i])
        p0 = actor_xyh[i, cols[0]] if cols.size else np.zeros(3)
        if cols.size:
            xy = actor_xyh[i, cols, :2].astype(np.float64)
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
            col_s = np.zeros(g)
            col_s[cols] = cum
            path_s[i] = np.maximum.accumulate(col_s)
            total = cum[-1]
        else:
            total = 0.0
        if total >= 1.0:
            s = np.linspace(0.0, total, num_points)
            keep = np.concatenate([[True], np.diff(cum) > 1e-9])
            for f in range(3):
                path[i, :, f] = np.interp(s, cum[keep], actor_xyh[i, cols[keep], f])
            spacing[i] = total / (num_points - 1)
        else:
            t = np.linspace(0.0, 1.0, num_points)
            path[i, :, 0] = p0[0] + t * np.cos(p0[2])
            path[i, :, 1] = p0[1] + t * np.sin(p0[2])
            path[i, :, 2] = p0[2]
    return {"path": path, "spacing": spacing, "path_s": path_s}


def path_pose(path: jnp.ndarray, spacing: jnp.ndarray, s: jnp.ndarray) -> jnp.ndarray:
    """x, y, heading `(3,)` at arc length `s` on a uniform path `(Q, 3)` (clamped to it)."""
    q = path.shape[0]
    u = jnp.clip(s / spacing, 0.0, q - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, q - 2)
    frac = u - i0
    return path[i0] * (1.0 - frac) + path[i0 + 1] * frac


def idm_acceleration(
    v: jnp.ndarray, v0: jnp.ndarray, gap: jnp.ndarray, v_lead: jnp.ndarray,
    has_lead: jnp.ndarray, config: IDMConfig,
) -> jnp.ndarray:
    """IDM acceleration (m/s^2), clipped to [-max_brake, max_accel]; free road where
    `has_lead` is False."""
    c = config
    v = jnp.maximum(v, 0.0)
    free = 1.0 - (v / jnp.maximum(v0, 1e-3)) ** c.delta
    s_star = c.min_gap + jnp.maximum(
        0.0, v * c.time_headway + v * (v - v_lead) / (2.0 * jnp.sqrt(c.max_accel * c.comfort_brake))
    )
    inter = (s_star / jnp.maximum(gap, 0.1)) ** 2
    a = c.max_accel * (free - jnp.where(has_lead, inter, 0.0))
    return jnp.clip(a, -c.max_brake, c.max_accel)


def _pair_gaps(points, sizes, present, paths, path_mask, sigma, own_size, ahead_ok, margin):
    """Bumper gaps `(M, J)` of J objects on each of the M paths (+inf where not a leader)."""
    s, d = jax.vmap(lambda pth: project_to_centerline(points, pth, path_mask))(paths)
    half_w = 0.5 * (own_size[:, None, 1] + sizes[None, :, 1])
    gap = s - sigma[:, None] - 0.5 * (own_size[:, None, 0] + sizes[None, :, 0])
    lead = (
        present[None, :] & ahead_ok & (s > sigma[:, None])
        & (jnp.abs(d) < half_w + margin)
    )
    return jnp.where(lead, gap, jnp.inf)


def reactive_step(
    state: dict[str, Any],
    ep: Any,
    col: jnp.ndarray,
    ego_now: jnp.ndarray,
    ego_logged: jnp.ndarray,
    config: IDMConfig,
    dt: float,
    ego_present: jnp.ndarray = True,
) -> dict[str, Any]:
    """Advance the vehicles from column `col` to `col + 1` (one episode, unbatched).

    Args:
      state: dict with `sigma` `(M,)` arc length, `speed` `(M,)`, `on_log` `(M,)` bool and
        the buffers `xyh` `(M, G, 3)`, `speed_buf` `(M, G)`, `present` `(M, G)` (the log,
        overwritten column by column with the simulation).
      ep: the Episode (logged arrays, paths, sizes, `actor_vmax`).
      col: int column of the current time; ego_now: the simulated ego state `(6,)` now;
        ego_logged: the logged ego state `(>=4,)` at the same time; ego_present: False
        past the episode's end (the frozen ego is then no leader).

    Returns:
      The updated state (buffers written at column `col + 1`).
    """
    m = ep.actor_size.shape[0]
    paths = ep.actor_path[..., :2]  # (M, Q, 2)
    qmask = jnp.ones(paths.shape[1], bool)
    take = lambda a: jax.lax.dynamic_index_in_dim(a, col, 1, keepdims=False)  # noqa: E731
    take1 = lambda a: jax.lax.dynamic_index_in_dim(a, col + 1, 1, keepdims=False)  # noqa: E731
    xyh_now = take(state["xyh"])
    present_now = take(state["present"])
    sigma, v, on_log = state["sigma"], state["speed"], state["on_log"]

    # Objects: the M vehicles then the ego; simulated and logged positions.
    sizes = jnp.concatenate([ep.actor_size, ep.ego_size[None]], 0)
    sim_pts = jnp.concatenate([xyh_now[:, :2], ego_now[None, :2]], 0)
    sim_v = jnp.concatenate([v, jnp.maximum(ego_now[3:4], 0.0)], 0)
    ego_on = jnp.reshape(jnp.asarray(ego_present, bool), (1,))
    sim_present = jnp.concatenate([present_now, ego_on], 0)
    log_pts = jnp.concatenate([take(ep.actor_xyh)[:, :2], ego_logged[None, :2]], 0)
    log_present = jnp.concatenate([take(ep.actor_present), ego_on], 0)
    not_self = ~jnp.eye(m, m + 1, dtype=bool)
    follower = present_now[:, None] & not_self

    gap = _pair_gaps(sim_pts, sizes, sim_present, paths, qmask, sigma, ep.actor_size,
                     follower, config.corridor_margin)
    log_follower = take(ep.actor_present)[:, None] & not_self
    log_gap = _pair_gaps(log_pts, sizes, log_present, paths, qmask, take(ep.actor_path_s),
                         ep.actor_size, log_follower,
                         config.corridor_margin + config.lateral_slack)
    lookahead = jnp.maximum(config.lookahead_min, config.lookahead_time * v)
    near = gap < lookahead[:, None]
    constraining = near & (~on_log[:, None] | (gap < log_gap - config.gap_slack))
    g_use = jnp.where(constraining, gap, jnp.inf)
    j = jnp.argmin(g_use, axis=1)
    has_lead = jnp.any(constraining, axis=1)
    lead_gap = jnp.take_along_axis(g_use, j[:, None], 1)[:, 0]
    v0 = jnp.maximum(jnp.maximum(ep.actor_vmax, v), 1.0)
    a = idm_acceleration(v, v0, jnp.where(has_lead, lead_gap, 1e3), sim_v[j], has_lead, config)
    v_idm = jnp.maximum(v + a * dt, 0.0)
    s_idm = sigma + 0.5 * (v + v_idm) * dt

    cap = take1(ep.actor_path_s)
    follow_log = (on_log & ~has_lead) | (s_idm >= cap)
    new_sigma = jnp.where(follow_log, cap, s_idm)
    new_v = jnp.where(follow_log, take1(ep.actor_speed), v_idm)
    pose = jax.vmap(path_pose)(ep.actor_path, ep.actor_spacing, new_sigma)
    new_xyh = jnp.where(follow_log[:, None], take1(ep.actor_xyh), pose)
    new_present = take1(ep.actor_present) | (~follow_log & present_now)
    upd = lambda buf, val: jax.lax.dynamic_update_index_in_dim(buf, val, col + 1, 1)  # noqa: E731
    return {
        "sigma": new_sigma,
        "speed": new_v,
        "on_log": follow_log,
        "xyh": upd(state["xyh"], new_xyh),
        "speed_buf": upd(state["speed_buf"], new_v),
        "present": upd(state["present"], new_present),
    }


def initial_state(ep: Any, col: int) -> dict[str, Any]:
    """The reactive state at column `col` (t0): everything on its log."""
    return {
        "sigma": jnp.asarray(ep.actor_path_s, jnp.float32)[:, col],
        "speed": jnp.asarray(ep.actor_speed, jnp.float32)[:, col],
        "on_log": jnp.ones(ep.actor_size.shape[0], bool),
        "xyh": jnp.asarray(ep.actor_xyh, jnp.float32),
        "speed_buf": jnp.asarray(ep.actor_speed, jnp.float32),
        "present": jnp.asarray(ep.actor_present, bool),
    }
