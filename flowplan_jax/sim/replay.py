"""Closed-loop log replay: the ego drives with a planner, the other vehicles replay their logs.

For an episode (file, vehicle, t0) the ego starts from that vehicle's logged state at t0;
every other vehicle replays its log (non-reactive), or, with `SimConfig.reactive`, follows
its logged path at a pace set by an IDM w.r.t. the vehicle ahead on it, the ego included
(`sim.reactive`: it replays its log exactly while no leader is closer than in the log). At
each 0.1 s step k the scene is rebuilt in the *simulated* ego frame, the planner is called
and the first control of its plan (`SimConfig.control`, `sim.control`: as planned or with
the bounded lane-tracking correction) is executed through the kinematic bicycle
(`dynamics.rollout_bicycle`, one step).

Host side (numpy, `build_episodes`): per episode, fixed shapes plus masks, in the
**episode frame** (the ego frame at t0: origin at the logged ego position, +x along its
logged heading, so step 0's scene equals `data.scenes.build_scene`'s frame):

- the ego's logged history (H+1 states) and its controls (the same dynamics inverse as the
  data scenes), the logged future from t0 (S+T+1 states, extrapolated at constant velocity
  past the end of the log, `expert_valid` False there) and its controls;
- a route polyline (R points `route_spacing` m apart, starting `route_behind` m behind the
  ego at t0), built with the data module's map matching and route following
  (`data.routes.lane_options`: the ego's lanelet at t0 continued through its successors, from
  the map alone) extended far enough for S steps of driving plus the scene
  window ahead; the left / right lane options of `lane_options` the same way
  (`side_routes`) and the speed limit of the ego's lanelet;
- the logged tracks of up to M candidate vehicles (those that come within
  `actor_radius + candidate_margin` m of the logged ego during the episode), time columns
  t0 - (Y-1) .. t0 + S + T (Y = 11 heading samples for the predictor's turn rate).

Device side (`simulate`, pure jnp): the episode is ONE `lax.scan` over S steps; a batch of
episodes is a `vmap` of it; `make_simulator` jits the pair once per (plan_fn, config). Scene
at step k (`scene_at`): history = the simulated states buffer (the logged history for the
steps before t0), history controls = the executed controls buffer; centerline = P route
points from `route_behind_scene` m behind the ego's projection, spaced like the data scenes
((behind + max(ahead_min, ahead_time * v)) / (P - 1), v the current simulated speed), by
linear interpolation on the uniform route; side lanes = the same window on each side
route from the ego's projection on it (masked where absent or ended); actors = the A
nearest vehicles present at t0 + k (the simulated ones in reactive mode)
within `actor_radius` (`lax.top_k`), with their logged futures and `predict.predict_actors`
hypotheses; expert = the logged ego future from t0 + k (metrics only; it is also what a
log-replaying planner executes). Steps past the end of the log (`step_valid` False) keep the
state frozen; metrics mask them out. Episode length: as long as the log allows, at most S.

A planner is any `plan_fn(scene, key, step) -> Decision` (pure, jittable); `planner_fn`
wraps `planner.plan` for every sampler.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.data.polylines import to_frame
from flowplan_jax.data.routes import lane_options, navigation_roads
from flowplan_jax.data.scenes import (
    YAW_HISTORY_STEPS,
    PreparedRecording,
    SceneConfig,
    SceneError,
    current_lanelet,
    track_at,
)
from flowplan_jax.dynamics import BicycleConfig, InverseConfig, invert_bicycle, rollout_bicycle
from flowplan_jax.geometry import (
    frame_xy,
    project_to_centerline,
    resample_polyline,
    wrap_angle,
)
from flowplan_jax.predict import predict_actors
from flowplan_jax.sim import reactive as reactive_agents
from flowplan_jax.sim.control import ControlConfig, executed_control
from flowplan_jax.sim.reactive import IDMConfig
from flowplan_jax.types import Scene, Trajectory

__all__ = [
    "Decision",
    "Episode",
    "Rollout",
    "SimConfig",
    "YAW_STEPS",
    "build_episodes",
    "episode_candidates",
    "initial_buffers",
    "make_simulator",
    "planner_fn",
    "replay_fn",
    "scene_at",
    "simulate",
    "stack_episodes",
    "with_actor_paths",
]

YAW_STEPS = YAW_HISTORY_STEPS  # Y: actor heading samples t0 - 1 s .. t0


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static parameters of the log-replay simulator (units: m, s).

    Attributes:
      scene: the scene shapes and windows (H, T, P, A, dt, actor_radius, route_behind,
        route_ahead_min, route_ahead_time, bicycle), as for the data scenes.
      max_steps: S, the longest episode (60 = 6 s).
      min_steps: an episode needs at least this many logged steps after t0.
      max_candidates: M, vehicles whose logs are kept per episode.
      candidate_margin: a vehicle is a candidate if it comes within
        `scene.actor_radius + candidate_margin` m of the logged ego during the episode.
      route_points, route_spacing: R and the spacing (m) of the episode route polyline.
      route_behind: route kept behind the ego at t0 (m), >= scene.route_behind.
      max_route_offset: the ego at t0 must be within this distance (m) of its route
        (the dataset's filter).
      inverse_iterations: Levenberg-Marquardt iterations of the dynamics inverse of the
        logged future (S+T steps need more than the data scenes' 2 s windows; otherwise
        `scene.inverse`). The history uses `scene.inverse` as is, so that step 0's scene
        equals the data scene.
      reactive: the other vehicles are reactive (`sim.reactive`: each keeps its logged
        path, an IDM sets its pace w.r.t. the vehicle ahead on it, the ego included; it
        replays its log exactly while no leader is closer than in the log). False: every
        vehicle replays its log.
      idm: the IDM parameters of the reactive vehicles.
      path_points: Q, points of each vehicle's logged path polyline (reactive mode).
      control: how a plan's first control is executed (`sim.control`: "plan" as is,
        "track" with the bounded lane-tracking correction).
    """

    scene: SceneConfig = SceneConfig()
    max_steps: int = 60
    min_steps: int = 20
    max_candidates: int = 48
    candidate_margin: float = 20.0
    route_points: int = 512
    route_spacing: float = 1.0
    route_behind: float = 20.0
    max_route_offset: float = 2.0
    inverse_iterations: int = 30
    reactive: bool = False
    idm: IDMConfig = IDMConfig()
    path_points: int = 128
    control: ControlConfig = ControlConfig()

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ValueError(f"SimConfig.max_steps must be >= 1, got {self.max_steps}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(
                f"SimConfig.min_steps must be in [1, max_steps], got {self.min_steps}"
            )
        if self.max_candidates < 1:
            raise ValueError("SimConfig.max_candidates must be >= 1")
        if self.route_points < 2 or not self.route_spacing > 0:
            raise ValueError("SimConfig: need route_points >= 2 and route_spacing > 0")
        if self.route_behind < self.scene.route_behind:
            raise ValueError("SimConfig.route_behind must be >= scene.route_behind")

    @property
    def num_columns(self) -> int:
        """G, actor time columns: t0 - (Y-1) .. t0 + S + T."""
        return YAW_STEPS + self.max_steps + self.scene.horizon_steps


@flax.struct.dataclass
class Episode:
    """One episode's host-prepared arrays in the episode frame (ego frame at t0).

    Shapes (H history, T horizon, S max steps, R route points, M candidates, G columns):

    - `history_states`: `(H+1, 6)` logged ego states t0-H .. t0 (TRAJECTORY_FIELDS order;
      acceleration / curvature from the dynamics inverse, as in the data scenes).
    - `history_controls`: `(H, 2)` acceleration (m/s^2), steering (rad).
    - `expert_states`: `(S+T+1, 6)` logged ego states from t0 (constant-velocity
      extrapolation past the log); `expert_controls`: `(S+T, 2)` their inverse;
      `expert_valid`: `(S+T+1,)` bool, True where logged.
    - `step_valid`: `(S,)` bool, step k -> k+1 is simulated (k + 1 <= logged length).
    - `ego_size`: `(2,)` length, width (m).
    - `route`: `(R, 2)` (m), `route_spacing` apart; `route_mask`: `(R,)` bool, valid prefix.
    - `actor_xyh`: `(M, G, 3)` logged x, y (m), heading (rad, continuous per track);
      `actor_speed`: `(M, G)` (m/s); `actor_present`: `(M, G)` bool; `actor_size`: `(M, 2)`.
      Column Y-1 is t0, column Y-1+k is step k.
    - `side_routes`: `(2, R, 2)` the left and right lane options at t0 (`lane_options`),
      resampled like `route`; `side_routes_mask`: `(2, R)` (all False: no such lane).
      `speed_limit`: `()` m/s of the ego's lanelet at t0 (0 = unknown).
    - `actor_path`: `(M, Q, 3)` each vehicle's logged path (x, y, heading) uniform in arc
      length, `actor_spacing` `(M,)` its spacing, `actor_path_s` `(M, G)` the logged arc
      length per column, `actor_vmax` `(M,)` the largest logged speed (reactive mode).

    The optional fields (default None: hand-built episodes) mean no side lanes, unknown
    speed limit and no reactive paths (`with_actor_paths` adds them).
    """

    history_states: Any
    history_controls: Any
    expert_states: Any
    expert_controls: Any
    expert_valid: Any
    step_valid: Any
    ego_size: Any
    route: Any
    route_mask: Any
    actor_xyh: Any
    actor_speed: Any
    actor_present: Any
    actor_size: Any
    side_routes: Any = None
    side_routes_mask: Any = None
    speed_limit: Any = None
    actor_path: Any = None
    actor_spacing: Any = None
    actor_path_s: Any = None
    actor_vmax: Any = None

    @property
    def num_steps(self) -> Any:
        """Logged episode length L (steps), `(...)` int."""
        return jnp.sum(jnp.asarray(self.step_valid, jnp.int32), axis=-1)


class Decision(NamedTuple):
    """What a planner returns at one step: controls `(T, 2)`, is_fallback (bool), the
    plan's cost (scalar, 0 when undefined) and optionally every candidate's path
    `(N, T+1, 2)` in the scene frame (for the animation)."""

    controls: Any
    is_fallback: Any
    cost: Any
    candidates: Any = None


@flax.struct.dataclass
class Rollout:
    """A simulated episode (episode frame).

    - `states`: `(S+1, 6)` simulated ego states, step 0 = the logged state at t0; frozen
      after the last valid step.
    - `controls`: `(S, 2)` executed controls; `is_fallback`: `(S,)` bool; `cost`: `(S,)`.
    - `plans`: `(S, T+1, 2)` each step's planned path (x, y) in the episode frame.
    - `actor_xyh`, `actor_speed`, `actor_present`: `(M, G, ...)` the other vehicles as
      simulated (the log in non-reactive mode); None: the episode's log.
    - `candidates`: `(S, N, T+1, 2)` every candidate path per step (episode frame) when the
      planner returns them, else None.
    """

    states: Any
    controls: Any
    is_fallback: Any
    cost: Any
    plans: Any
    actor_xyh: Any = None
    actor_speed: Any = None
    actor_present: Any = None
    candidates: Any = None


PlanFn = Callable[[Scene, jax.Array, jnp.ndarray], Decision]


# --------------------------------------------------------------------------- host side


@functools.lru_cache(maxsize=8)
def _jitted_inverse(bicycle: BicycleConfig, inverse: InverseConfig):
    def inv(states4: jnp.ndarray) -> jnp.ndarray:
        zeros = jnp.zeros_like(states4[..., 0])
        traj = Trajectory(states4[..., 0], states4[..., 1], states4[..., 2], states4[..., 3],
                          zeros, zeros)
        return invert_bicycle(traj, bicycle, inverse)

    return jax.jit(inv)


def _with_fields(states4: np.ndarray, controls: np.ndarray, current: np.ndarray, wheelbase: float):
    """`(N, 6)` states from `(N, 4)` states, `(N-1, 2)` controls and the step-0 control."""
    u = np.concatenate([current[None], controls], 0)
    return np.concatenate(
        [states4, u[:, :1], np.tan(u[:, 1:2]) / wheelbase], -1
    ).astype(np.float32)


def episode_candidates(
    prep: PreparedRecording, config: SimConfig = SimConfig()
) -> list[tuple[int, int]]:
    """(vehicle id, t0) of every vehicle whose track has H steps of history and at least
    `min_steps` after t0 = its first step + H (the longest episode each vehicle allows)."""
    h = config.scene.history_steps
    out = []
    for vid, tr in prep.recording.vehicles.items():
        if tr.num_steps >= h + 1 + config.min_steps and tr.is_contiguous:
            out.append((int(vid), int(tr.time[h])))
    return sorted(out)


def _raw_episode(prep: PreparedRecording, vehicle_id: int, t0: int, config: SimConfig):
    scfg = config.scene
    rec = prep.recording
    track, k0 = track_at(rec, vehicle_id, t0)
    h, horizon, num_s = scfg.history_steps, scfg.horizon_steps, config.max_steps
    lo = k0 - h
    if lo < 0 or np.any(np.diff(track.time[lo : k0 + 1]) != 1):
        raise SceneError(f"{rec.path}: vehicle {vehicle_id} has no {h}-step history at {t0}")
    gaps = np.flatnonzero(np.diff(track.time[k0:]) != 1)
    last = k0 + (int(gaps[0]) if gaps.size else track.num_steps - 1 - k0)
    length = min(num_s, last - k0)
    if length < config.min_steps:
        raise SceneError(
            f"{rec.path}: vehicle {vehicle_id} has {length} logged steps after {t0}, "
            f"need {config.min_steps}"
        )
    origin = (float(track.x[k0]), float(track.y[k0]))
    theta = np.unwrap(track.orientation)
    theta0 = float(theta[k0])

    # Ego: history and the (extrapolated) future, episode frame.
    ex, ey = to_frame(track.x[lo : k0 + length + 1], track.y[lo : k0 + length + 1],
                          origin, theta0)
    eth = theta[lo : k0 + length + 1] - theta0
    ev = track.velocity[lo : k0 + length + 1].astype(np.float64)
    ex[h], ey[h], eth[h] = 0.0, 0.0, 0.0
    states = np.stack([ex, ey, eth, ev], -1)
    hist = states[: h + 1]
    fut = states[h:]
    extra = num_s + horizon - length
    if extra > 0:
        tl = np.arange(1, extra + 1) * scfg.dt
        xl, yl, thl, vl = fut[-1]
        ext = np.stack(
            [xl + vl * tl * np.cos(thl), yl + vl * tl * np.sin(thl),
             np.full_like(tl, thl), np.full_like(tl, vl)], -1
        )
        fut = np.concatenate([fut, ext], 0)
    expert_valid = np.arange(num_s + horizon + 1) <= length

    # Route, extended for S steps of driving plus the scene window ahead.
    v_max = float(np.max(track.velocity[lo : k0 + length + 1])) + 5.0
    ahead_needed = (num_s + horizon) * scfg.dt * v_max + max(
        scfg.route_ahead_min, scfg.route_ahead_time * v_max
    ) + 10.0
    lanelet = current_lanelet(prep, vehicle_id, k0)
    options = lane_options(
        prep, lanelet, np.array(origin), config.route_behind, ahead_needed,
        navigation_roads(prep, vehicle_id, k0),
    )
    if options.offset > config.max_route_offset:
        raise SceneError(
            f"{rec.path}: vehicle {vehicle_id} at {t0} is {options.offset:.2f} m off its route"
        )
    cropped = options.current
    if len(cropped) < 2:
        raise SceneError(f"{rec.path}: vehicle {vehicle_id} at {t0}: degenerate route")
    route_ids = options.current_lanelets
    cx, cy = to_frame(cropped[:, 0], cropped[:, 1], origin, theta0)
    route_xy, route_mask = resample_polyline(
        np.stack([cx, cy], -1), config.route_points, spacing=config.route_spacing
    )
    side_xy = np.zeros((2, config.route_points, 2), np.float32)
    side_mask = np.zeros((2, config.route_points), bool)
    for i, line in enumerate((options.left, options.right)):
        if line is None:
            continue
        lx, ly = to_frame(line[:, 0], line[:, 1], origin, theta0)
        pts, msk = resample_polyline(
            np.stack([lx, ly], -1), config.route_points, spacing=config.route_spacing
        )
        if msk.sum() >= 2:
            side_xy[i], side_mask[i] = pts, msk

    # Candidate vehicles over columns t0 - (Y-1) .. t0 + S + T.
    col0 = t0 - int(prep.times[0])
    cols = np.arange(col0 - (YAW_STEPS - 1), col0 + num_s + horizon + 1)
    num_cols = len(prep.times)
    cvalid = (cols >= 0) & (cols < num_cols)
    cc = np.clip(cols, 0, num_cols - 1)
    present = prep.present[:, cc] & cvalid[None]
    present[prep.vehicle_row[vehicle_id]] = False
    # Distance to the logged ego over the logged episode.
    ego_cols = slice(YAW_STEPS - 1, YAW_STEPS + length)
    gx = prep.x[:, cc][:, ego_cols]
    gy = prep.y[:, cc][:, ego_cols]
    ego_x = track.x[k0 : k0 + length + 1]
    ego_y = track.y[k0 : k0 + length + 1]
    d = np.hypot(gx - ego_x[None], gy - ego_y[None])
    d = np.where(present[:, ego_cols], d, np.inf).min(1)
    cand = np.flatnonzero(d <= scfg.actor_radius + config.candidate_margin)
    cand = cand[np.argsort(d[cand], kind="stable")][: config.max_candidates]
    m, g = config.max_candidates, config.num_columns
    actor_xyh = np.zeros((m, g, 3))
    actor_speed = np.zeros((m, g))
    actor_present = np.zeros((m, g), bool)
    actor_size = np.zeros((m, 2))
    n = len(cand)
    if n:
        ax, ay = to_frame(prep.x[cand][:, cc], prep.y[cand][:, cc], origin, theta0)
        ath = prep.heading[cand][:, cc] - theta0
        pm = present[cand]
        actor_xyh[:n] = np.where(pm[..., None], np.stack([ax, ay, ath], -1), 0.0)
        actor_speed[:n] = np.where(pm, prep.speed[cand][:, cc], 0.0)
        actor_present[:n] = pm
        actor_size[:n] = prep.sizes[cand]

    raw = {
        "hist4": hist,
        "fut4": fut,
        "expert_valid": expert_valid,
        "step_valid": np.arange(num_s) < length,
        "ego_size": np.array([track.length, track.width]),
        "route": route_xy,
        "route_mask": route_mask,
        "side_routes": side_xy,
        "side_routes_mask": side_mask,
        "speed_limit": np.float64(prep.speed_limit[lanelet]),
        "actor_xyh": actor_xyh,
        "actor_speed": actor_speed,
        "actor_present": actor_present,
        "actor_size": actor_size,
    }
    meta = {
        "file": rec.path.name,
        "map_id": rec.map_id,
        "location": rec.location,
        "vehicle_id": int(vehicle_id),
        "t0": int(t0),
        "num_steps": int(length),
        "ego_speed": float(track.velocity[k0]),
        "route_lanelets": route_ids,
        "route_offset_m": options.offset,
        "num_candidates": int(n),
        "origin": origin,
        "theta0": theta0,
    }
    return raw, meta


def build_episodes(
    prep: PreparedRecording,
    pairs: Sequence[tuple[int, int]],
    config: SimConfig = SimConfig(),
    *,
    skip_errors: bool = True,
) -> tuple[Episode | None, list[dict]]:
    """Host-side episodes for (vehicle id, t0) pairs of one prepared recording.

    Args:
      prep: `data.scenes.prepare_recording` output (its config must equal `config.scene`
        up to the route length, which is extended here).
      pairs: (vehicle id, t0 global step) per episode.
      config: static simulator parameters.
      skip_errors: drop pairs that raise `SceneError` (else re-raise).

    Returns:
      An `Episode` of numpy arrays with a leading batch axis `(N, ...)` (None when no pair
      survives) and N meta dicts (file, vehicle_id, t0, num_steps, ...).
    """
    if prep.config.dt != config.scene.dt:
        raise ValueError(
            f"build_episodes: recording dt {prep.config.dt} != SimConfig.scene.dt "
            f"{config.scene.dt}"
        )
    raws, metas = [], []
    for vid, t0 in pairs:
        try:
            raw, meta = _raw_episode(prep, int(vid), int(t0), config)
        except SceneError:
            if not skip_errors:
                raise
            continue
        raws.append(raw)
        metas.append(meta)
    if not raws:
        return None, []
    bic = config.scene.bicycle
    hist4 = np.stack([r["hist4"] for r in raws]).astype(np.float32)
    fut4 = np.stack([r["fut4"] for r in raws]).astype(np.float32)
    inverse = config.scene.inverse
    hist_u = np.asarray(_jitted_inverse(bic, inverse)(hist4))
    fut_inverse = dataclasses.replace(inverse, num_iterations=config.inverse_iterations)
    fut_u = np.asarray(_jitted_inverse(bic, fut_inverse)(fut4))
    wb = bic.wheelbase
    history_states = np.stack(
        [_with_fields(hist4[i], hist_u[i], hist_u[i, 0], wb) for i in range(len(raws))]
    )
    expert_states = np.stack(
        [_with_fields(fut4[i], fut_u[i], hist_u[i, -1], wb) for i in range(len(raws))]
    )
    f32 = lambda k: np.stack([r[k] for r in raws]).astype(np.float32)  # noqa: E731
    b = lambda k: np.stack([r[k] for r in raws]).astype(bool)  # noqa: E731
    episodes = Episode(
        history_states=history_states,
        history_controls=hist_u.astype(np.float32),
        expert_states=expert_states,
        expert_controls=fut_u.astype(np.float32),
        expert_valid=b("expert_valid"),
        step_valid=b("step_valid"),
        ego_size=f32("ego_size"),
        route=f32("route"),
        route_mask=b("route_mask"),
        actor_xyh=f32("actor_xyh"),
        actor_speed=f32("actor_speed"),
        actor_present=b("actor_present"),
        actor_size=f32("actor_size"),
        side_routes=f32("side_routes"),
        side_routes_mask=b("side_routes_mask"),
        speed_limit=f32("speed_limit"),
    )
    return with_actor_paths(episodes, config.path_points), metas


def with_actor_paths(episodes: Episode, num_points: int = 128) -> Episode:
    """The episodes (numpy, batched `(N, ...)` or one) with the reactive agents' logged
    paths (`reactive.actor_paths`) and largest logged speeds filled in."""
    xyh = np.asarray(episodes.actor_xyh)
    present = np.asarray(episodes.actor_present)
    speed = np.asarray(episodes.actor_speed)
    if xyh.ndim == 3:
        paths = reactive_agents.actor_paths(xyh, present, num_points)
        vmax = np.where(present, speed, 0.0).max(-1).astype(np.float32)
        return episodes.replace(actor_path=paths["path"], actor_spacing=paths["spacing"],
                                actor_path_s=paths["path_s"], actor_vmax=vmax)
    parts = [reactive_agents.actor_paths(xyh[i], present[i], num_points)
             for i in range(xyh.shape[0])]
    return episodes.replace(
        actor_path=np.stack([p["path"] for p in parts]),
        actor_spacing=np.stack([p["spacing"] for p in parts]),
        actor_path_s=np.stack([p["path_s"] for p in parts]),
        actor_vmax=np.where(present, speed, 0.0).max(-1).astype(np.float32),
    )


def stack_episodes(batches: Sequence[Episode]) -> Episode:
    """Concatenate batched episodes along the leading axis (numpy)."""
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *batches)


# --------------------------------------------------------------------------- device side


def _route_window(
    route: jnp.ndarray, route_mask: jnp.ndarray, ego_xy: jnp.ndarray, speed: jnp.ndarray,
    config: SimConfig,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """P route points (episode frame) from `route_behind` m behind the ego's projection."""
    scfg = config.scene
    num_p = scfg.num_centerline_points
    sp = config.route_spacing
    s_ego, _ = project_to_centerline(ego_xy, route, route_mask)
    n_valid = jnp.maximum(jnp.sum(route_mask.astype(jnp.int32)), 2)
    length = (n_valid - 1).astype(jnp.float32) * sp
    ahead = jnp.maximum(scfg.route_ahead_min, scfg.route_ahead_time * jnp.maximum(speed, 0.0))
    spacing = (scfg.route_behind + ahead) / (num_p - 1)
    start = jnp.clip(s_ego - scfg.route_behind, 0.0, jnp.maximum(length - spacing, 0.0))
    s = start + jnp.arange(num_p, dtype=jnp.float32) * spacing
    mask = (s <= length + 1e-3) | (jnp.arange(num_p) < 2)
    u = jnp.clip(s, 0.0, length) / sp
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n_valid - 2)
    frac = jnp.clip(u - i0, 0.0, 1.0)[:, None]
    pts = route[i0] * (1.0 - frac) + route[i0 + 1] * frac
    return jnp.where(mask[:, None], pts, 0.0), mask


def _side_windows(
    episode: Episode, origin: jnp.ndarray, theta: jnp.ndarray, speed: jnp.ndarray,
    config: SimConfig,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The left / right lane windows `(2, P, 2)` in the current frame and masks `(2, P)`:
    each from `route_behind` m behind the ego's projection on that lane, like the route. A
    lane that is absent, or that ends before the ego's projection, is masked out."""
    num_p = config.scene.num_centerline_points
    if episode.side_routes is None:
        return jnp.zeros((2, num_p, 2), jnp.float32), jnp.zeros((2, num_p), bool)
    sides = jnp.asarray(episode.side_routes, jnp.float32)
    smask = jnp.asarray(episode.side_routes_mask, bool)
    has = jnp.sum(smask.astype(jnp.int32), -1) >= 2
    route = jnp.asarray(episode.route, jnp.float32)
    sides = jnp.where(has[:, None, None], sides, route[None])
    smask = jnp.where(has[:, None], smask, jnp.asarray(episode.route_mask, bool)[None])

    def one(line, mask):
        pts, m = _route_window(line, mask, origin, speed, config)
        s_ego, _ = project_to_centerline(origin, line, mask)
        length = (jnp.sum(mask.astype(jnp.int32)) - 1).astype(jnp.float32) * config.route_spacing
        return pts, m, s_ego <= length

    pts, m, inside = jax.vmap(one)(sides, smask)
    ok = has & inside
    m = m & ok[:, None]
    local = jax.vmap(lambda p: frame_xy(p, origin, theta))(pts)
    return jnp.where(m[..., None], local, 0.0), m


def scene_at(
    episode: Episode,
    states_buf: jnp.ndarray,
    controls_buf: jnp.ndarray,
    step: jnp.ndarray,
    config: SimConfig,
) -> Scene:
    """The Scene at step k in the frame of the simulated ego state `states_buf[H + k]`.

    Args:
      episode: one unbatched `Episode`.
      states_buf: `(H+1+S, 6)` ego states, index H + k = simulated step k (the logged
        history before); controls_buf: `(H+S, 2)` executed controls (logged before t0).
      step: k, int scalar (traced).
      config: static.

    Returns:
      An unbatched `Scene` (float32 / bool, padded entries zero).
    """
    scfg = config.scene
    h, horizon, num_a = scfg.history_steps, scfg.horizon_steps, scfg.max_actors
    ego = jax.lax.dynamic_index_in_dim(states_buf, h + step, 0, keepdims=False)
    origin, theta = ego[:2], ego[2]

    hist = jax.lax.dynamic_slice_in_dim(states_buf, step, h + 1, 0)
    hxy = frame_xy(hist[:, :2], origin, theta)
    history = Trajectory(hxy[:, 0], hxy[:, 1], hist[:, 2] - theta, hist[:, 3], hist[:, 4],
                         hist[:, 5])
    hist_u = jax.lax.dynamic_slice_in_dim(controls_buf, step, h, 0)

    route, rmask = _route_window(episode.route, episode.route_mask, origin, ego[3], config)
    centerline = jnp.where(rmask[:, None], frame_xy(route, origin, theta), 0.0)
    side_lanes, side_mask = _side_windows(episode, origin, theta, ego[3], config)
    speed_limit = (jnp.zeros((), jnp.float32) if episode.speed_limit is None
                   else jnp.asarray(episode.speed_limit, jnp.float32))

    # Actors: the A nearest present at t0 + k within actor_radius.
    col = YAW_STEPS - 1 + step
    xyh_now = jax.lax.dynamic_index_in_dim(episode.actor_xyh, col, 1, keepdims=False)  # (M, 3)
    present_now = jax.lax.dynamic_index_in_dim(episode.actor_present, col, 1, keepdims=False)
    dist = jnp.sqrt(jnp.sum((xyh_now[:, :2] - origin) ** 2, -1) + 1e-12)
    ok = present_now & (dist <= scfg.actor_radius)
    score = jnp.where(ok, -dist, -jnp.inf)
    k_top = min(num_a, score.shape[0])
    _, idx = jax.lax.top_k(score, k_top)
    if k_top < num_a:
        idx = jnp.concatenate([idx, jnp.zeros((num_a - k_top,), idx.dtype)])
    amask = ok[idx] & (jnp.arange(num_a) < k_top)
    sel_xyh = episode.actor_xyh[idx]  # (A, G, 3)
    sel_present = episode.actor_present[idx] & amask[:, None]
    now = xyh_now[idx]
    axy = frame_xy(now[:, :2], origin, theta)
    raw_h = now[:, 2] - theta
    ah = wrap_angle(raw_h)
    shift = ah - raw_h
    speed_now = jax.lax.dynamic_index_in_dim(episode.actor_speed, col, 1, keepdims=False)[idx]
    actor_state = jnp.concatenate([axy, ah[:, None], speed_now[:, None]], -1)
    actor_state = jnp.where(amask[:, None], actor_state, 0.0)
    fut = jax.lax.dynamic_slice_in_dim(sel_xyh, col + 1, horizon, 1)  # (A, T, 3)
    fmask = jax.lax.dynamic_slice_in_dim(sel_present, col + 1, horizon, 1)
    fut = jnp.concatenate(
        [frame_xy(fut[..., :2], origin, theta), (fut[..., 2] - theta + shift[:, None])[..., None]],
        -1,
    )
    fut = jnp.where(fmask[..., None], fut, 0.0)
    yaw = jax.lax.dynamic_slice_in_dim(sel_xyh[..., 2], step, YAW_STEPS, 1)  # (A, Y)
    ymask = jax.lax.dynamic_slice_in_dim(sel_present, step, YAW_STEPS, 1)
    yaw = jnp.where(ymask, yaw - theta + shift[:, None], 0.0)
    yaw_hist = jnp.concatenate([jnp.zeros(yaw.shape + (2,), jnp.float32), yaw[..., None]], -1)
    preds, probs = predict_actors(
        actor_state, amask, horizon=horizon, dt=scfg.dt, history=yaw_hist, history_mask=ymask
    )
    size = jnp.where(amask[:, None], episode.actor_size[idx], 0.0)

    # Expert: the logged ego future from t0 + k, in the current frame.
    exp = jax.lax.dynamic_slice_in_dim(episode.expert_states, step, horizon + 1, 0)
    exy = frame_xy(exp[:, :2], origin, theta)
    expert = Trajectory(exy[:, 0], exy[:, 1], exp[:, 2] - theta, exp[:, 3], exp[:, 4], exp[:, 5])
    exp_u = jax.lax.dynamic_slice_in_dim(episode.expert_controls, step, horizon, 0)

    return Scene.from_fields(
        history=history,
        history_controls=hist_u,
        ego_size=episode.ego_size,
        centerline=centerline,
        centerline_mask=rmask,
        side_lanes=side_lanes,
        side_lanes_mask=side_mask,
        speed_limit=speed_limit,
        actor_state=actor_state,
        actor_size=size,
        actor_mask=amask,
        predictions=preds,
        prediction_probs=probs,
        actor_future=fut,
        actor_future_mask=fmask,
        expert=expert,
        expert_controls=exp_u,
    )


def initial_buffers(episode: Episode, config: SimConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """States `(H+1+S, 6)` and controls `(H+S, 2)` buffers holding the logged history."""
    num_s = config.max_steps
    states = jnp.concatenate(
        [jnp.asarray(episode.history_states, jnp.float32), jnp.zeros((num_s, 6), jnp.float32)]
    )
    controls = jnp.concatenate(
        [jnp.asarray(episode.history_controls, jnp.float32), jnp.zeros((num_s, 2), jnp.float32)]
    )
    return states, controls


def simulate(episode: Episode, plan_fn: PlanFn, *, key: jax.Array, config: SimConfig) -> Rollout:
    """Drive one episode closed loop (one `lax.scan` over S steps; vmap for batches).

    Args:
      episode: one unbatched `Episode`.
      plan_fn: `plan_fn(scene, key, step) -> Decision`, pure and jittable.
      key: PRNG key, split once per step.
      config: static simulator parameters.

    Returns:
      The `Rollout`: simulated states `(S+1, 6)`, executed controls, fallback flags, costs
      and planned paths per step.
    """
    h = config.scene.history_steps
    bic = config.scene.bicycle
    states0, controls0 = initial_buffers(episode, config)
    if config.reactive and episode.actor_path is None:
        raise ValueError("simulate: reactive replay needs the episode's actor paths "
                         "(build_episodes or with_actor_paths)")
    agents0 = (reactive_agents.initial_state(episode, YAW_STEPS - 1) if config.reactive
               else None)

    def body(carry, step):
        states_buf, controls_buf, agents, k = carry
        k, sub = jax.random.split(k)
        ep = episode
        if agents is not None:
            ep = episode.replace(actor_xyh=agents["xyh"], actor_speed=agents["speed_buf"],
                                 actor_present=agents["present"])
        scene = scene_at(ep, states_buf, controls_buf, step, config)
        dec = plan_fn(scene, sub, step)
        current = states_buf[h + step]
        u = executed_control(scene, dec.controls, config.control)
        nxt = rollout_bicycle(current, u[None], bic).stack()[1]
        valid = episode.step_valid[step]
        nxt = jnp.where(valid, nxt, current)
        u = jnp.where(valid, u, 0.0)
        states_buf = jax.lax.dynamic_update_index_in_dim(states_buf, nxt, h + step + 1, 0)
        controls_buf = jax.lax.dynamic_update_index_in_dim(controls_buf, u, h + step, 0)
        if agents is not None:
            agents = reactive_agents.reactive_step(
                agents, episode, YAW_STEPS - 1 + step, current, episode.expert_states[step],
                config.idm, config.scene.dt, ego_present=valid,
            )
        # Planned path (and candidates) back to the episode frame.
        plan_traj = rollout_bicycle(current, jnp.asarray(dec.controls, jnp.float32), bic)
        out = (u, jnp.asarray(dec.is_fallback, bool) & valid,
               jnp.asarray(dec.cost, jnp.float32), plan_traj.xy)
        if dec.candidates is not None:
            out = out + (_to_episode_frame(jnp.asarray(dec.candidates, jnp.float32), current),)
        return (states_buf, controls_buf, agents, k), out

    steps = jnp.arange(config.max_steps, dtype=jnp.int32)
    (states_buf, _, agents, _), outs = jax.lax.scan(
        body, (states0, controls0, agents0, key), steps
    )
    u, fb, cost, plans = outs[:4]
    src = agents if agents is not None else {
        "xyh": episode.actor_xyh, "speed_buf": episode.actor_speed,
        "present": episode.actor_present,
    }
    return Rollout(
        states=states_buf[h:], controls=u, is_fallback=fb, cost=cost, plans=plans,
        actor_xyh=jnp.asarray(src["xyh"], jnp.float32),
        actor_speed=jnp.asarray(src["speed_buf"], jnp.float32),
        actor_present=jnp.asarray(src["present"], bool),
        candidates=outs[4] if len(outs) > 4 else None,
    )


def _to_episode_frame(xy: jnp.ndarray, state: jnp.ndarray) -> jnp.ndarray:
    """Points `(..., 2)` of the scene frame of `state` (x, y, heading, ...) -> episode frame."""
    c, s = jnp.cos(state[2]), jnp.sin(state[2])
    return jnp.stack([state[0] + c * xy[..., 0] - s * xy[..., 1],
                      state[1] + s * xy[..., 0] + c * xy[..., 1]], -1)


def make_simulator(
    plan_fn: PlanFn, config: SimConfig
) -> Callable[[Episode, jax.Array], Rollout]:
    """`run(episodes, key) -> Rollout`, jitted: vmap of `simulate` over a batch `(B, ...)`
    of episodes (one key split per episode). Compiles once per batch shape."""

    def run(episodes: Episode, key: jax.Array) -> Rollout:
        keys = jax.random.split(key, episodes.step_valid.shape[0])
        return jax.vmap(lambda e, k: simulate(e, plan_fn, key=k, config=config))(
            episodes, keys
        )

    return jax.jit(run)


def planner_fn(params: Any, planner_config: Any) -> PlanFn:
    """Wrap `planner.plan(params, scene, key, planner_config)` as a `PlanFn` (with every
    candidate's path in the Decision when `planner_config.return_candidates`)."""
    from flowplan_jax.planner import plan

    def fn(scene: Scene, key: jax.Array, step: jnp.ndarray) -> Decision:
        del step
        p = plan(params, scene, key, planner_config)
        cands = p.candidates.xy if p.candidates is not None else None
        return Decision(p.controls, p.is_fallback, p.cost, cands)

    return fn


def replay_fn(scene: Scene, key: jax.Array, step: jnp.ndarray) -> Decision:
    """A planner that executes the logged expert's controls (the log replayed open loop)."""
    del key, step
    return Decision(scene.expert_controls, jnp.asarray(False), jnp.float32(0.0))
