"""Ego-frame planning scenes from a recording: one `Scene` per (file, vehicle, t0).

The ego is one recorded vehicle; its state at t0 defines the frame (origin at its logged
position, +x along its logged orientation). Per scene, the **observation** (what the
planner reads) is a function of the map and of the recording up to t0 only:

- **history**: the logged states t0 - H*dt .. t0 (x, y, heading, speed from the log);
  `history_controls` `(H, 2)` from `dynamics.invert_bicycle` (`SceneConfig.inverse`);
  history acceleration / curvature at step i >= 1 are those controls (step 0 repeats the
  first control).
- **lanes** (`data.routes.lane_options`): the reference line of the lanelet the ego
  occupies at t0 (causal map matching), continued through its successors (at forks: the
  roads the vehicle later drove on, then the straightest), and the same-direction
  neighbours' lines (`side_lanes`: left, right), each from `route_behind` m behind the ego
  to `max(route_ahead_min, route_ahead_time * v0)` m ahead, resampled at a uniform spacing
  `(behind + ahead) / (P - 1)` (1.1 m at <= 20 m/s, 1.6 m at 30 m/s); where the map ends
  first the remaining points are masked. `speed_limit`: the ego lanelet's sign (0 = none).
- **actors**: every other vehicle recorded at t0 within `actor_radius` metres (centre
  distance), nearest first, up to A; their size, state at t0 and `predict.predict_actors`
  hypotheses (turn rate from their last 1 s of logged headings).

The **labels** (metrics and training targets only): the expert = the logged states
t0 .. t0 + T*dt with `expert_controls` `(T, 2)` from the dynamics inverse
(`expert.acceleration[t] = a_{t-1}`, `expert.curvature[t] = tan(delta_{t-1}) / L` for
t >= 1, step 0 the last history control, so the expert is costed like a rollout), and the
actors' logged futures (mask False where not recorded). `meta["lane_change"]` (a label
too) says whether the expert ends its 2 s closer to a side lane than to its current lane.

Building is host numpy (float64) except the control inverse and predictions (jitted, batched
over scenes by `finish_scenes`). `build_scene` is the one-scene entry point; the dataset
uses `prepare_recording` + `raw_scene` + `finish_scenes` to batch the jitted parts.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.data.commonroad import Recording
from flowplan_jax.data.mapmatch import PreparedRecording, prepare_recording
from flowplan_jax.data.polylines import project, to_frame, wrap_angle
from flowplan_jax.data.routes import lane_options, navigation_roads
from flowplan_jax.data.scene_config import SceneConfig, SceneError
from flowplan_jax.dynamics import invert_bicycle
from flowplan_jax.geometry import resample_polyline
from flowplan_jax.predict import predict_actors
from flowplan_jax.types import NUM_SIDE_LANES, Scene, Trajectory

__all__ = [
    "PreparedRecording",
    "SceneBatch",
    "SceneConfig",
    "SceneError",
    "build_scene",
    "current_lanelet",
    "empty_scenes",
    "chunked",
    "finish_scenes",
    "invert_controls",
    "parse_scene_id",
    "predict_batch",
    "prepare_recording",
    "raw_scene",
    "scene_to_json",
    "stack_scenes",
    "track_at",
    "window_starts",
]

YAW_HISTORY_STEPS = 11  # actor heading samples (t0 - 1 s .. t0) for the turn-rate mode


@dataclasses.dataclass
class SceneBatch:
    """Scenes with a leading batch axis plus per-scene metadata.

    - `scenes`: a `Scene` whose numpy arrays have shape `(N, ...)` (float32 / bool).
    - `meta`: list of N dicts (file, vehicle_id, t0, location, map_id, ...).
    """

    scenes: Scene
    meta: list[dict]

    def __len__(self) -> int:
        return int(np.shape(self.scenes.actor_mask)[0])

    def scene(self, index: int) -> Scene:
        """The unbatched scene `index`."""
        return jax.tree_util.tree_map(lambda a: a[index], self.scenes)

    def subset(self, index: Any) -> SceneBatch:
        """A batch of the scenes at `index` (an int array, slice or bool mask)."""
        idx = np.arange(len(self))[index]
        return SceneBatch(
            scenes=jax.tree_util.tree_map(lambda a: a[idx], self.scenes),
            meta=[self.meta[int(i)] for i in idx],
        )


# --------------------------------------------------------------------------- scenes


def window_starts(num_steps: int, config: SceneConfig, stride: int) -> np.ndarray:
    """Track-step indices of t0 for windows with full history and future, `stride` apart."""
    first, last = config.history_steps, num_steps - 1 - config.horizon_steps
    if last < first:
        return np.zeros((0,), np.int64)
    return np.arange(first, last + 1, stride, dtype=np.int64)


def track_at(rec: Recording, vehicle_id: int, t0: int) -> tuple[Any, int]:
    """The track of `vehicle_id` and the index of global step `t0` in it.

    Raises `SceneError` naming the file when the vehicle or the step is missing.
    """
    if vehicle_id not in rec.vehicles:
        raise SceneError(f"{rec.path}: no dynamicObstacle with id {vehicle_id}")
    track = rec.vehicles[vehicle_id]
    where = np.flatnonzero(track.time == t0)
    if where.size == 0:
        raise SceneError(f"{rec.path}: vehicle {vehicle_id} is not recorded at step {t0}")
    return track, int(where[0])


def _ego_frame_lane(
    line: np.ndarray | None, origin: tuple[float, float], theta0: float, config: SceneConfig,
    spacing: float,
) -> tuple[np.ndarray, np.ndarray]:
    """A map-frame line -> `(P, 2)` ego-frame points at `spacing` m and its prefix mask."""
    p = config.num_centerline_points
    if line is None:
        return np.zeros((p, 2)), np.zeros((p,), bool)
    x, y = to_frame(line[:, 0], line[:, 1], origin, theta0)
    points, mask = resample_polyline(np.stack([x, y], -1), p, spacing=spacing)
    if mask.sum() < 2:
        return np.zeros((p, 2)), np.zeros((p,), bool)
    return points, mask


def _nearest_lane(xy: np.ndarray, lanes: list[tuple[np.ndarray, np.ndarray]]) -> int:
    """Index of the lane (ego-frame points, mask) nearest to `xy` `(2,)`."""
    best, best_d = 0, np.inf
    for i, (points, mask) in enumerate(lanes):
        if mask.sum() >= 2:
            d, _, _ = project(xy[None], points[mask])
            if d[0] < best_d:
                best, best_d = i, float(d[0])
    return best


def current_lanelet(prep: PreparedRecording, vehicle_id: int, k0: int) -> int:
    """Index of the ego's lanelet at track step `k0` by causal matching; where the ego is
    off the map at t0 (inside an unmapped intersection), the last lanelet it was matched to
    within the history window. Raises `SceneError` when there is none."""
    causal = prep.causal_lanes[vehicle_id]
    for k in range(k0, max(k0 - prep.config.history_steps, 0) - 1, -1):
        if causal[k] >= 0:
            return int(causal[k])
    raise SceneError(
        f"{prep.recording.path}: vehicle {vehicle_id} is off the map at track step {k0}"
    )


def raw_scene(prep: PreparedRecording, vehicle_id: int, t0: int) -> tuple[dict, dict]:
    """Host part of a scene: every `Scene` array except controls and predictions.

    Args:
      prep: `prepare_recording` output; vehicle_id: the ego's obstacle id; t0: global time
        step of the current state.

    Returns:
      `raw` dict of float64/bool numpy arrays (history/expert states, lanes, actors,
      actor yaw-rate history) and `meta` dict (file, vehicle_id, t0, location, ...).
      Raises `SceneError` when the window or the lanes cannot be built.
    """
    cfg = prep.config
    rec = prep.recording
    track, k0 = track_at(rec, vehicle_id, t0)
    h, horizon = cfg.history_steps, cfg.horizon_steps
    lo, hi = k0 - h, k0 + horizon
    if lo < 0 or hi >= track.num_steps or np.any(np.diff(track.time[lo : hi + 1]) != 1):
        raise SceneError(
            f"{rec.path}: vehicle {vehicle_id} does not cover steps {t0 - h}..{t0 + horizon}"
        )
    origin = (float(track.x[k0]), float(track.y[k0]))
    theta_unwrapped = np.unwrap(track.orientation)
    theta0 = float(theta_unwrapped[k0])

    ex, ey = to_frame(track.x[lo : hi + 1], track.y[lo : hi + 1], origin, theta0)
    eth = theta_unwrapped[lo : hi + 1] - theta0
    ev = track.velocity[lo : hi + 1]
    ex[h], ey[h], eth[h] = 0.0, 0.0, 0.0

    # Lanes: from the map, the ego's lanelet at t0 (causal matching) and navigation roads.
    lanelet = current_lanelet(prep, vehicle_id, k0)
    ahead = max(cfg.route_ahead_min, cfg.route_ahead_time * float(track.velocity[k0]))
    total = cfg.route_behind + ahead
    options = lane_options(
        prep, lanelet, np.array(origin), cfg.route_behind, ahead,
        navigation_roads(prep, vehicle_id, k0),
    )
    spacing = total / (cfg.num_centerline_points - 1)
    centerline, cmask = _ego_frame_lane(options.current, origin, theta0, cfg, spacing)
    if cmask.sum() < 2:
        raise SceneError(f"{rec.path}: vehicle {vehicle_id} at {t0}: degenerate route")
    sides = [
        _ego_frame_lane(line, origin, theta0, cfg, spacing)
        for line in (options.left, options.right)
    ]
    side_lanes = np.stack([s[0] for s in sides])
    side_mask = np.stack([s[1] for s in sides])

    # Actors.
    col = t0 - int(prep.times[0])
    ego_row = prep.vehicle_row[vehicle_id]
    present = prep.present[:, col].copy()
    present[ego_row] = False
    dx = prep.x[:, col] - origin[0]
    dy = prep.y[:, col] - origin[1]
    dist_a = np.hypot(dx, dy)
    cand = np.flatnonzero(present & (dist_a <= cfg.actor_radius))
    cand = cand[np.argsort(dist_a[cand], kind="stable")][: cfg.max_actors]
    num_a = cfg.max_actors
    actor_state = np.zeros((num_a, 4))
    actor_size = np.zeros((num_a, 2))
    actor_mask = np.zeros((num_a,), bool)
    actor_future = np.zeros((num_a, horizon, 3))
    actor_future_mask = np.zeros((num_a, horizon), bool)
    yaw_hist = np.zeros((num_a, YAW_HISTORY_STEPS))
    yaw_mask = np.zeros((num_a, YAW_HISTORY_STEPS), bool)
    num_cols = len(prep.times)
    n = len(cand)
    if n:
        ax, ay = to_frame(prep.x[cand, col], prep.y[cand, col], origin, theta0)
        ath_raw = prep.heading[cand, col] - theta0
        ath = wrap_angle(ath_raw)
        shift = (ath - ath_raw)[:, None]
        actor_state[:n] = np.stack([ax, ay, ath, prep.speed[cand, col]], -1)
        actor_size[:n] = prep.sizes[cand]
        actor_mask[:n] = True
        fcols = np.arange(col + 1, col + horizon + 1)
        fvalid = fcols < num_cols
        fc = np.minimum(fcols, num_cols - 1)
        fx, fy = to_frame(prep.x[cand][:, fc], prep.y[cand][:, fc], origin, theta0)
        fth = prep.heading[cand][:, fc] - theta0 + shift
        fmask = prep.present[cand][:, fc] & fvalid[None]
        actor_future[:n] = np.where(fmask[..., None], np.stack([fx, fy, fth], -1), 0.0)
        actor_future_mask[:n] = fmask
        hcols = np.arange(col - YAW_HISTORY_STEPS + 1, col + 1)
        hvalid = hcols >= 0
        hc = np.maximum(hcols, 0)
        hth = prep.heading[cand][:, hc] - theta0 + shift
        hmask = prep.present[cand][:, hc] & hvalid[None]
        yaw_hist[:n] = np.where(hmask, hth, 0.0)
        yaw_mask[:n] = hmask

    lanes = [(centerline, cmask), *sides]
    expert_lane = _nearest_lane(np.array([ex[-1], ey[-1]]), lanes)
    raw = {
        "history_states": np.stack([ex[: h + 1], ey[: h + 1], eth[: h + 1], ev[: h + 1]], -1),
        "expert_states": np.stack([ex[h:], ey[h:], eth[h:], ev[h:]], -1),
        "ego_size": np.array([track.length, track.width]),
        "centerline": centerline,
        "centerline_mask": cmask,
        "side_lanes": side_lanes,
        "side_lanes_mask": side_mask,
        "speed_limit": np.float64(prep.speed_limit[lanelet]),
        "actor_state": actor_state,
        "actor_size": actor_size,
        "actor_mask": actor_mask,
        "actor_future": actor_future,
        "actor_future_mask": actor_future_mask,
        "yaw_history": yaw_hist,
        "yaw_history_mask": yaw_mask,
    }
    meta = {
        "file": rec.path.name,
        "benchmark_id": rec.benchmark_id,
        "map_id": rec.map_id,
        "location": rec.location,
        "vehicle_id": int(vehicle_id),
        "t0": int(t0),
        "ego_speed": float(track.velocity[k0]),
        "route_lanelets": options.current_lanelets,
        "num_lanes": 1 + int(side_mask.any(-1).sum()),
        "lane_change": bool(expert_lane != 0),
        "expert_lane": ("current", "left", "right")[expert_lane],
        "route_ahead_m": options.ahead,
        "route_offset_m": options.offset,
        "num_actors": int(n),
    }
    return raw, meta


@functools.lru_cache(maxsize=8)
def _jitted_inverse(config: SceneConfig):
    bic = config.bicycle

    def inverse(states: jnp.ndarray) -> jnp.ndarray:
        zeros = jnp.zeros_like(states[..., 0])
        traj = Trajectory(states[..., 0], states[..., 1], states[..., 2], states[..., 3],
                          zeros, zeros)
        return invert_bicycle(traj, bic, config.inverse)

    return jax.jit(inverse)


@functools.lru_cache(maxsize=8)
def _jitted_predict(config: SceneConfig):
    def predict(actor_state, actor_mask, yaw_hist, yaw_mask):
        zero_xy = jnp.zeros(yaw_hist.shape + (2,), jnp.float32)
        history = jnp.concatenate([zero_xy, yaw_hist[..., None]], -1)
        return jax.vmap(
            lambda s, m, hh, hm: predict_actors(
                s, m, horizon=config.horizon_steps, dt=config.dt, history=hh, history_mask=hm
            )
        )(actor_state, actor_mask, history, yaw_mask)

    return jax.jit(predict)


def chunked(fn, arrays: list[np.ndarray], chunk: int) -> list[np.ndarray]:
    """Apply a jitted `fn` over the leading axis in chunks of exactly `chunk` rows (the last
    padded), so every call site shares one compiled shape."""
    num = len(arrays[0])
    outs: list[np.ndarray] = []
    for start in range(0, num, chunk):
        part = []
        for arr in arrays:
            arr = arr[start : start + chunk]
            if len(arr) < chunk:
                arr = np.concatenate([arr, np.repeat(arr[-1:], chunk - len(arr), axis=0)])
            part.append(arr.astype(bool if arr.dtype == bool else np.float32))
        res = fn(*part)
        res = res if isinstance(res, tuple) else (res,)
        take = min(chunk, num - start)
        if not outs:
            outs = [np.empty((num, *r.shape[1:]), r.dtype) for r in res]
        for out, r in zip(outs, res, strict=True):
            out[start : start + take] = np.asarray(r)[:take]
    return outs


def invert_controls(states: np.ndarray, config: SceneConfig, *, chunk: int = 64) -> np.ndarray:
    """`dynamics.invert_bicycle` of logged states `(N, S+1, 4)` (x, y, heading, speed) ->
    controls `(N, S, 2)` float32, jitted in chunks."""
    return chunked(_jitted_inverse(config), [states], chunk)[0]


def predict_batch(
    actor_state: np.ndarray,
    actor_mask: np.ndarray,
    yaw_history: np.ndarray,
    yaw_history_mask: np.ndarray,
    config: SceneConfig,
    *,
    chunk: int = 1024,
) -> tuple[np.ndarray, np.ndarray]:
    """`predict_actors` over scenes: `(N, A, 4)`, `(N, A)`, actor headings `(N, A, M)` (last
    at t0) and their mask -> predictions `(N, A, 3, T, 3)`, probs `(N, A, 3)` (float32)."""
    preds, probs = chunked(
        _jitted_predict(config), [actor_state, actor_mask, yaw_history, yaw_history_mask], chunk
    )
    return preds, probs


def _controls_to_fields(
    states: np.ndarray, controls: np.ndarray, current: np.ndarray, wheelbase: float
) -> Trajectory:
    """Trajectory `(N, S+1)` from states `(N, S+1, 4)`, controls `(N, S, 2)` and the step-0
    (acceleration, steering) `(N, 2)`."""
    accel = np.concatenate([current[:, None, 0], controls[..., 0]], -1)
    curv = np.tan(np.concatenate([current[:, None, 1], controls[..., 1]], -1)) / wheelbase
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return Trajectory(
        x=f32(states[..., 0]),
        y=f32(states[..., 1]),
        heading=f32(states[..., 2]),
        speed=f32(states[..., 3]),
        acceleration=f32(accel),
        curvature=f32(curv),
    )


def finish_scenes(raws: list[dict], config: SceneConfig, *, chunk: int = 64) -> Scene:
    """Batch the jitted parts (control inverse, predictions) of `raw_scene` outputs.

    Returns a `Scene` whose numpy arrays have a leading batch axis `(N, ...)` (float32/bool
    as `types.Scene` documents). Chunks of `chunk` scenes (the last padded) keep one compile;
    predictions always use chunks of 1024 (`predict_batch`), so that a cache that stores
    the actor headings and recomputes the predictions reproduces them bit for bit.
    """
    if not raws:
        raise SceneError("finish_scenes: no scenes")
    keys = list(raws[0])
    stacked = {k: np.stack([r[k] for r in raws]) for k in keys}
    hist_controls = invert_controls(stacked["history_states"], config, chunk=chunk)
    exp_controls = invert_controls(stacked["expert_states"], config, chunk=chunk)
    preds, probs = predict_batch(
        stacked["actor_state"],
        stacked["actor_mask"],
        stacked["yaw_history"],
        stacked["yaw_history_mask"],
        config,
    )
    wheelbase = config.bicycle.wheelbase
    history = _controls_to_fields(
        stacked["history_states"], hist_controls, hist_controls[:, 0], wheelbase
    )
    expert = _controls_to_fields(
        stacked["expert_states"], exp_controls, hist_controls[:, -1], wheelbase
    )
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    num = len(raws)
    side = stacked.get("side_lanes")
    return Scene.from_fields(
        side_lanes=f32(side) if side is not None else None,
        side_lanes_mask=stacked["side_lanes_mask"].astype(bool) if side is not None else None,
        speed_limit=f32(stacked.get("speed_limit", np.zeros(num))),
        history=history,
        history_controls=f32(hist_controls),
        ego_size=f32(stacked["ego_size"]),
        centerline=f32(stacked["centerline"]),
        centerline_mask=stacked["centerline_mask"].astype(bool),
        actor_state=f32(stacked["actor_state"]),
        actor_size=f32(stacked["actor_size"]),
        actor_mask=stacked["actor_mask"].astype(bool),
        predictions=f32(preds),
        prediction_probs=f32(probs),
        actor_future=f32(stacked["actor_future"]),
        actor_future_mask=stacked["actor_future_mask"].astype(bool),
        expert=expert,
        expert_controls=f32(exp_controls),
    )


def stack_scenes(scenes: list[Scene]) -> Scene:
    """Stack unbatched scenes into one with a leading batch axis (numpy)."""
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenes)


def build_scene(
    recording: Recording | PreparedRecording,
    vehicle_id: int,
    t0: int,
    config: SceneConfig = SceneConfig(),
) -> tuple[Scene, dict]:
    """One ego-frame `Scene` (unbatched, numpy float32/bool) and its meta dict.

    Args:
      recording: a `Recording` (prepared on the fly) or a `PreparedRecording` (reuse it when
        building many scenes of one file).
      vehicle_id: the ego's dynamicObstacle id; t0: global time step of "now".
      config: static scene parameters.

    Raises:
      SceneError (a ValueError) when the track does not cover t0 - H .. t0 + T or no route
      can be matched.
    """
    prep = recording if isinstance(recording, PreparedRecording) else None
    if prep is None or prep.config != config:
        rec = recording.recording if isinstance(recording, PreparedRecording) else recording
        prep = prepare_recording(rec, config)
    raw, meta = raw_scene(prep, vehicle_id, t0)
    batch = finish_scenes([raw], config)
    return jax.tree_util.tree_map(lambda a: a[0], batch), meta


def parse_scene_id(text: str) -> tuple[str, int, int]:
    """`FILE:VEHICLE:T0` -> (file, vehicle id, t0 step); ValueError naming the part."""
    parts = text.rsplit(":", 2)
    if len(parts) != 3:
        raise ValueError(f"--scene: expected FILE:VEHICLE:T0, got {text!r}")
    name, vehicle, t0 = parts
    try:
        return name, int(vehicle), int(t0)
    except ValueError:
        raise ValueError(f"--scene: VEHICLE and T0 must be integers, got {text!r}") from None


def scene_to_json(scene: Scene, meta: dict | None = None) -> dict[str, Any]:
    """`{"observation": {field: nested lists}, "labels": {...}, "meta": {...}}` of one scene.

    Field names are the Scene's own; nested pytrees are flattened with dotted names
    (`"history.x"`). Floats are the float32 values as Python floats, masks as booleans.
    """
    def flat(part: Any) -> dict[str, Any]:
        leaves = jax.tree_util.tree_flatten_with_path(part)[0]
        out = {}
        for path, leaf in leaves:
            name = ".".join(str(getattr(k, "name", k)) for k in path)
            out[name] = np.asarray(leaf).tolist()
        return out

    return {
        "observation": flat(scene.observation),
        "labels": flat(scene.labels),
        "meta": dict(meta or {}),
    }


def empty_scenes(config: SceneConfig = SceneConfig(), num: int = 0) -> Scene:
    """A batch of `num` all-zero scenes (float32 / bool) with the shapes of `config`."""
    h, t = config.history_steps, config.horizon_steps
    p, a = config.num_centerline_points, config.max_actors
    z = lambda *shape: np.zeros((num, *shape), np.float32)  # noqa: E731
    b = lambda *shape: np.zeros((num, *shape), bool)  # noqa: E731
    traj = lambda steps: Trajectory(*(z(steps) for _ in range(6)))  # noqa: E731
    return Scene.from_fields(
        side_lanes=z(NUM_SIDE_LANES, p, 2),
        side_lanes_mask=b(NUM_SIDE_LANES, p),
        speed_limit=z(),
        history=traj(h + 1),
        history_controls=z(h, 2),
        ego_size=z(2),
        centerline=z(p, 2),
        centerline_mask=b(p),
        actor_state=z(a, 4),
        actor_size=z(a, 2),
        actor_mask=b(a),
        predictions=z(a, 3, t, 3),
        prediction_probs=z(a, 3),
        actor_future=z(a, t, 3),
        actor_future_mask=b(a, t),
        expert=traj(t + 1),
        expert_controls=z(t, 2),
    )
