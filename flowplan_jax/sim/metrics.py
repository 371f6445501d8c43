"""Closed-loop metrics of a simulated episode (`replay.Rollout` against its `Episode`).

Per episode (pure jnp, vmap over episodes), over the L logged steps (`step_valid`):

- `collision` / `collision_time`: the ego box (`ego_size`, centred on the simulated x, y,
  along its heading) overlaps a logged vehicle box (`geometry.boxes_overlap`) at some step
  k = 1..L, at the same time (column Y-1+k), and the time k * dt of the first overlap
  (-1 when none). `expert_collision` is the same test for the logged ego track: the
  log-noise floor (video-tracked boxes sometimes overlap in the log itself).
  The other vehicles are the rollout's (`Rollout.actor_xyh`: reactive agents move) when
  it carries them, else the episode's log.
- `off_route` / `max_abs_offset` / `off_route_fraction`: the ego is off its route's road
  when its distance to the nearest *lane option* of the episode (the route's lane and the
  left / right lanes beside it at t0, `Episode.side_routes`) exceeds `lane_half_width` +
  `off_route_margin` (1.8 + 0.5 m: the centre of the car has left every lane option by
  more than a quarter of a car's width) at some step 0..L; the largest such distance (m);
  the fraction of steps 1..L off the route. A planner may change lanes without being off
  route; two lane changes away (beyond the options known at t0) count as off route.
- `lane_changes`: completed lane changes: the index of the ego's nearest lane option
  (current, left, right) is debounced (a new index counts once it has been held for
  `lane_change_hold` s, 1 s) and every change of the debounced index counts one.
- `progress`: route arc length s(L) - s(0) (m) driven; `expert_progress`: the same for the
  logged ego; `progress_ratio` = progress / expert_progress, defined (`progress_ratio_valid`)
  only where the expert moved at least `min_expert_progress` m.
- `jerk`: mean |a[k+1] - a[k]| / dt over k = 0..L-1 (m/s^3, includes the step from the
  logged acceleration at t0 to the first executed control); `lateral_acceleration`: mean
  |v^2 kappa| over steps 1..L (m/s^2); `mean_speed` (m/s) over steps 0..L.
- `num_fallbacks`: replans (of L) whose chosen plan was a safety fallback;
  `fallback_fraction` = num_fallbacks / L.
- `duration`: L * dt (s).

`aggregate` averages over a batch (rates for the booleans; the progress ratio over the
episodes where it is defined, mean and median).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax import geometry
from flowplan_jax.sim.replay import YAW_STEPS, Episode, Rollout

__all__ = [
    "MetricsConfig", "aggregate", "batch_metrics", "collisions", "episode_metrics",
    "lane_changes", "lane_distances",
]


@dataclasses.dataclass(frozen=True)
class MetricsConfig:
    """Static metric parameters.

    Attributes:
      dt: step (s).
      lane_half_width, off_route_margin: a distance to the nearest lane option above their
        sum (m) counts as off-route.
      lane_change_hold: a new nearest lane counts as a completed lane change once held for
        this long (s).
      min_expert_progress: the progress ratio is defined where the logged ego moved at
        least this far (m) along the route.
    """

    dt: float = 0.1
    lane_half_width: float = 1.8
    off_route_margin: float = 0.5
    lane_change_hold: float = 1.0
    min_expert_progress: float = 1.0


def collisions(
    ego_states: jnp.ndarray, episode: Episode, valid: jnp.ndarray, rollout: Rollout | None = None
) -> jnp.ndarray:
    """Per-step overlap of the ego box with any logged vehicle box.

    Args:
      ego_states: `(S+1, 6)` ego states (episode frame), step 0 = t0 (not tested).
      episode: one unbatched Episode; valid: `(S,)` bool, steps 1..S to test.
      rollout: where given and carrying `actor_xyh`, the simulated vehicles (reactive).

    Returns:
      `(S,)` bool, True at step k+1 (index k) where the boxes overlap.
    """
    num_s = ego_states.shape[0] - 1
    ego = geometry.box_corners(
        ego_states[1:, :2], ego_states[1:, 2], episode.ego_size[0], episode.ego_size[1]
    )  # (S, 4, 2)
    cols = slice(YAW_STEPS, YAW_STEPS + num_s)
    src = rollout if rollout is not None and rollout.actor_xyh is not None else episode
    xyh = src.actor_xyh[:, cols]  # (M, S, 3)
    present = src.actor_present[:, cols]
    actors = geometry.box_corners(
        xyh[..., :2], xyh[..., 2], episode.actor_size[:, None, 0], episode.actor_size[:, None, 1]
    )  # (M, S, 4, 2)
    overlap = geometry.boxes_overlap(ego[None], actors) & present  # (M, S)
    return jnp.any(overlap, axis=0) & valid


def _first_time(hit: jnp.ndarray, dt: float) -> jnp.ndarray:
    steps = jnp.arange(1, hit.shape[0] + 1, dtype=jnp.float32)
    first = jnp.min(jnp.where(hit, steps, jnp.inf))
    return jnp.where(jnp.any(hit), first * dt, -1.0)


def episode_metrics(
    rollout: Rollout, episode: Episode, config: MetricsConfig = MetricsConfig()
) -> dict[str, jnp.ndarray]:
    """Closed-loop metrics of one unbatched episode (see the module docstring).

    Returns:
      dict of scalars: collision, expert_collision, off_route (bool); collision_time (s,
      -1 if none); max_abs_offset (m); off_route_fraction; progress, expert_progress (m);
      progress_ratio (0 where undefined) and progress_ratio_valid (bool); jerk (m/s^3);
      lateral_acceleration (m/s^2); mean_speed (m/s); num_fallbacks (int32);
      fallback_fraction; duration (s).
    """
    states = jnp.asarray(rollout.states, jnp.float32)  # (S+1, 6)
    num_s = states.shape[0] - 1
    step_valid = jnp.asarray(episode.step_valid, bool)  # (S,)
    length = jnp.sum(step_valid.astype(jnp.int32))
    n = jnp.maximum(length, 1).astype(jnp.float32)
    expert = jnp.asarray(episode.expert_states, jnp.float32)[: num_s + 1]

    hit = collisions(states, episode, step_valid, rollout)
    expert_hit = collisions(expert, episode, step_valid)

    s, _ = geometry.project_to_centerline(states[:, :2], episode.route, episode.route_mask)
    s_exp, _ = geometry.project_to_centerline(expert[:, :2], episode.route, episode.route_mask)
    upto = jnp.concatenate([jnp.ones((1,), bool), step_valid])  # steps 0..L
    dist, lane = lane_distances(states[:, :2], episode)
    absd = jnp.where(upto, dist, 0.0)
    off = absd > config.lane_half_width + config.off_route_margin
    changes = lane_changes(lane, upto, max(1, int(round(config.lane_change_hold / config.dt))))
    prog = s[length] - s[0]
    exp_prog = s_exp[length] - s_exp[0]
    ratio_ok = exp_prog >= config.min_expert_progress
    ratio = jnp.where(ratio_ok, prog / jnp.where(ratio_ok, exp_prog, 1.0), 0.0)

    acc = states[:, 4]
    jerk_terms = jnp.where(step_valid, jnp.abs(jnp.diff(acc)), 0.0) / config.dt
    v = states[:, 3]
    lat = jnp.where(step_valid, jnp.abs(v[1:] ** 2 * states[1:, 5]), 0.0)
    num_fb = jnp.sum((jnp.asarray(rollout.is_fallback, bool) & step_valid).astype(jnp.int32))
    return {
        "collision": jnp.any(hit),
        "collision_time": _first_time(hit, config.dt),
        "expert_collision": jnp.any(expert_hit),
        "off_route": jnp.any(off),
        "max_abs_offset": jnp.max(absd),
        "off_route_fraction": jnp.sum(off[1:] & step_valid) / n,
        "progress": prog,
        "expert_progress": exp_prog,
        "progress_ratio": ratio,
        "progress_ratio_valid": ratio_ok,
        "jerk": jnp.sum(jerk_terms) / n,
        "lateral_acceleration": jnp.sum(lat) / n,
        "mean_speed": jnp.sum(jnp.where(upto, v, 0.0)) / (n + 1.0),
        "lane_changes": changes,
        "num_fallbacks": num_fb,
        "fallback_fraction": num_fb / n,
        "duration": length.astype(jnp.float32) * config.dt,
        "num_steps": length,
    }


def lane_distances(xy: jnp.ndarray, episode: Episode) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Distance `(N,)` (m) of points `(N, 2)` to the nearest lane option of the episode and
    that option's index `(N,)` int32 (0 the route's lane, 1 left, 2 right)."""
    lines = [jnp.asarray(episode.route, jnp.float32)]
    masks = [jnp.asarray(episode.route_mask, bool)]
    if episode.side_routes is not None:
        side = jnp.asarray(episode.side_routes, jnp.float32)
        smask = jnp.asarray(episode.side_routes_mask, bool)
        has = jnp.sum(smask.astype(jnp.int32), -1) >= 2
        side = jnp.where(has[:, None, None], side, lines[0][None])
        smask = jnp.where(has[:, None], smask, masks[0][None])
        lines += [side[0], side[1]]
        masks += [smask[0], smask[1]]
        valid = jnp.concatenate([jnp.ones((1,), bool), has])
    else:
        valid = jnp.ones((1,), bool)
    d = jnp.stack([jnp.abs(geometry.project_to_centerline(xy, ln, mk)[1])
                   for ln, mk in zip(lines, masks, strict=True)], -1)  # (N, L)
    d = jnp.where(valid, d, jnp.inf)
    return jnp.min(d, -1), jnp.argmin(d, -1).astype(jnp.int32)


def lane_changes(lane: jnp.ndarray, valid: jnp.ndarray, hold: int) -> jnp.ndarray:
    """Completed lane changes in a nearest-lane sequence `(N,)` (valid prefix `valid`): the
    settled lane starts as `lane[0]` and switches to a lane held for `hold` consecutive
    valid steps; every switch counts (int32)."""

    def body(carry, x):
        settled, cand, run, count = carry
        ln, ok = x
        run = jnp.where(ln == cand, run + 1, 1)
        cand = ln
        switch = ok & (run >= hold) & (cand != settled)
        count = count + switch.astype(jnp.int32)
        settled = jnp.where(switch, cand, settled)
        return (settled, cand, run, count), None

    init = (lane[0], lane[0], jnp.int32(0), jnp.int32(0))
    (_, _, _, count), _ = jax.lax.scan(body, init, (lane, valid))
    return count


@functools.lru_cache(maxsize=8)
def _batched(config: MetricsConfig):
    return jax.jit(jax.vmap(lambda r, e: episode_metrics(r, e, config)))


def batch_metrics(
    rollouts: Rollout, episodes: Episode, config: MetricsConfig = MetricsConfig()
) -> dict[str, np.ndarray]:
    """`episode_metrics` over a batch `(B, ...)` (jitted once per config), as numpy."""
    out = _batched(config)(rollouts, episodes)
    return {k: np.asarray(v) for k, v in out.items()}


def aggregate(metrics: dict[str, np.ndarray]) -> dict[str, float]:
    """Aggregate per-episode metrics `(N,)` into floats (means; rates for booleans).

    `progress_ratio_mean` / `_median` are over the episodes where the ratio is defined;
    `collision_time_mean` over the colliding episodes (-1 when none collides).
    """
    m = {k: np.asarray(v) for k, v in metrics.items()}
    num = int(m["collision"].shape[0])
    if num == 0:
        raise ValueError("aggregate: no episodes")
    out: dict[str, float] = {"episodes": float(num)}
    for k in ("collision", "expert_collision", "off_route"):
        out[f"{k}_rate"] = float(np.mean(m[k]))
    for k in ("max_abs_offset", "off_route_fraction", "progress", "expert_progress", "jerk",
              "lateral_acceleration", "mean_speed", "lane_changes", "num_fallbacks",
              "fallback_fraction", "duration"):
        out[f"{k}_mean"] = float(np.mean(m[k]))
    ok = m["progress_ratio_valid"].astype(bool)
    out["progress_ratio_episodes"] = float(ok.sum())
    out["progress_ratio_mean"] = float(np.mean(m["progress_ratio"][ok])) if ok.any() else 0.0
    out["progress_ratio_median"] = float(np.median(m["progress_ratio"][ok])) if ok.any() else 0.0
    hit = m["collision"].astype(bool)
    out["collision_time_mean"] = float(np.mean(m["collision_time"][hit])) if hit.any() else -1.0
    out["fallback_steps"] = float(np.sum(m["num_fallbacks"]))
    out["steps"] = float(np.sum(m["num_steps"]))
    return out
