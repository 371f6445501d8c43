"""`make_scene`: the planner's `Observation` from plain arrays in any world frame.

A user has the ego's recent states, a route polyline, the other vehicles' states and sizes
and maybe the neighbouring lanes, all in some world frame (UTM, a simulator's map frame,
...). `make_scene` turns them into the ego-frame `types.Observation` that
`planner.plan(params, obs, key, config)` reads, the same way `data.scenes` builds the
dataset's observations:

- **frame**: origin at the ego's current position, +x along its current heading; the
  history headings are unwrapped (continuous) and relative to the current one, actor
  headings are wrapped to [-pi, pi).
- **history**: the last H+1 rows of `ego_history`; `history_controls` `(H, 2)` recovered by
  `dynamics.invert_bicycle`; history acceleration / curvature at step i >= 1 are those
  controls (step 0 repeats the first), as in `data.scenes.finish_scenes`.
- **route and lanes**: each polyline is cropped around the ego's projection onto it, from
  `route_behind` m behind (or its start) to `max(route_ahead_min, route_ahead_time * v0)` m
  ahead (or its end), and sampled at the uniform spacing `(behind + ahead) / (P - 1)`;
  points past the end are masked (P = `config.num_centerline_points`). Extra `lanes` are
  the lane options: each goes left or right by the sign of its lateral offset from the
  route at the ego (positive = left); where several lie on one side the nearest is kept;
  a lane whose cropped part is 1 m or shorter is dropped (as the dataset does).
- **actors**: the vehicles within `config.actor_radius` m (centre distance), nearest first,
  padded or truncated to `config.max_actors`. Their predictions are
  `predict.predict_actors` without a heading history: the constant-turn-rate mode has
  turn rate 0, i.e. it equals the constant-velocity mode (the dataset estimates the turn
  rate from the last second of logged headings, which plain states do not carry).

Under `jax.jit` (fixed input shapes; one compile per shape) the whole construction is jnp.
Shapes are always checked (`ValueError` naming the argument and its shape); values are
checked when the inputs are concrete: non-finite values, a route shorter than 1 m or more
than `MAX_ROUTE_OFFSET` m from the ego, non-positive sizes and a negative speed limit raise
`ValueError`. Under an outer `jit` those checks cannot run and are the caller's
responsibility; the output stays finite anyway: non-finite route / lane / history rows
repeat the previous finite row, an actor row with a non-finite value is masked, a
non-finite `speed_limit` reads 0 (unknown). With concrete inputs the world coordinates are
moved to the ego in float64 on the host before the float32 device computation, so large
coordinates (UTM) lose no precision; under an outer `jit` subtract a nearby origin first.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.data.scene_config import SceneConfig
from flowplan_jax.dynamics import invert_bicycle
from flowplan_jax.geometry import frame_xy, wrap_angle
from flowplan_jax.predict import predict_actors
from flowplan_jax.types import EGO_LENGTH, EGO_WIDTH, NUM_SIDE_LANES, Observation, Trajectory

__all__ = ["MAX_ROUTE_OFFSET", "MIN_LANE_LENGTH", "make_scene"]

MAX_ROUTE_OFFSET = 20.0  # m: a concrete route farther from the ego is a frame mistake
MIN_LANE_LENGTH = 1.0  # m: a route shorter than this raises, a side lane is dropped
_END_TOL = 1e-3  # m: a station this close past a polyline's end still counts as on it


def make_scene(
    ego_history: Any,
    route: Any,
    actors: Any = None,
    actor_sizes: Any = None,
    *,
    lanes: Sequence[Any] | None = None,
    actor_mask: Any = None,
    ego_size: Any = (EGO_LENGTH, EGO_WIDTH),
    speed_limit: Any = 0.0,
    config: SceneConfig = SceneConfig(),
) -> Observation:
    """The planner's `Observation` (ego frame, float32 / bool) from world-frame arrays.

    Args:
      ego_history: `(N, 4)` x, y (m), heading (rad), speed (m/s) of the ego at dt = 0.1 s
        (`config.dt`), the last row now; N >= H + 1 (`config.history_steps` + 1), only the
        last H + 1 rows are used.
      route: `(M, 2)` the polyline the ego follows (its lane, continued along the route),
        M >= 2 points in driving order, any length and spacing.
      actors: optional `(A', 4)` x, y, heading, speed of the other vehicles now, any A'
        (A' = 0 or None: no actors).
      actor_sizes: `(A', 2)` length, width (m); required with `actors`.
      lanes: optional sequence of extra lane polylines `(M_i, 2)` (the lane options beside
        the route; None entries are skipped).
      actor_mask: optional `(A',)` bool, False for rows that are padding (their values may
        be anything, NaN included).
      ego_size: `(2,)` length, width (m) of the ego.
      speed_limit: `()` m/s, 0 = unknown.
      config: `data.scene_config.SceneConfig` (H, T, P, A, radius, route lengths, bicycle).

    Returns:
      An unbatched `types.Observation` with the shapes of `config` (K = 3 modes).

    Raises:
      ValueError naming the argument: wrong shape, non-finite values, a too-short route
      (see the module docstring for what is checked under `jit`).
    """
    h = config.history_steps
    hist = _shaped("ego_history", ego_history, (None, 4))
    if hist.shape[0] < h + 1:
        raise ValueError(
            f"ego_history: expected (H+1, 4) = ({h + 1}, 4) rows (x, y, heading, speed) or "
            f"more, got shape {hist.shape}"
        )
    hist = hist[hist.shape[0] - h - 1 :]
    route_arr = _shaped("route", route, (None, 2))
    if route_arr.shape[0] < 2:
        raise ValueError(f"route: expected (M, 2) with M >= 2 points, got {route_arr.shape}")
    lane_list = []
    for i, lane in enumerate(() if lanes is None else lanes):
        if lane is None:
            continue
        arr = _shaped(f"lanes[{i}]", lane, (None, 2))
        if arr.shape[0] < 2:
            raise ValueError(f"lanes[{i}]: expected (M, 2) with M >= 2 points, got {arr.shape}")
        lane_list.append((i, arr))
    if actors is None:
        if actor_sizes is not None:
            raise ValueError("actor_sizes: given without actors")
        act = np.zeros((0, 4), np.float32)
        sizes = np.zeros((0, 2), np.float32)
        amask = np.zeros((0,), bool)
    else:
        act = _shaped("actors", actors, (None, 4))
        if actor_sizes is None:
            raise ValueError(f"actor_sizes: required with actors {act.shape}, expected (A', 2)")
        sizes = _shaped("actor_sizes", actor_sizes, (act.shape[0], 2))
        amask = (
            np.ones((act.shape[0],), bool)
            if actor_mask is None
            else _shaped("actor_mask", actor_mask, (act.shape[0],))
        )
    if actors is None and actor_mask is not None:
        raise ValueError("actor_mask: given without actors")
    esize = _shaped("ego_size", ego_size, (2,))
    limit = _shaped("speed_limit", speed_limit, ())

    lane_arrs = [a for _, a in lane_list]
    inputs = [hist, route_arr, act, sizes, amask, esize, limit, *lane_arrs]
    if not any(isinstance(x, jax.core.Tracer) for x in inputs):
        _check_values(hist, route_arr, act, sizes, amask, esize, limit, lane_list)
        hist, route_arr, lane_arrs, act, sizes, amask = _host_inputs(
            hist, route_arr, lane_arrs, act, sizes, amask
        )
    else:
        lane_arrs = [jnp.asarray(a, jnp.float32) for a in lane_arrs]
    num = max([np.shape(a)[0] for a in lane_arrs], default=2)
    lane_stack = (
        jnp.stack([_pad_points(a, num) for a in lane_arrs])
        if lane_arrs
        else jnp.zeros((0, 2, 2), jnp.float32)
    )
    return _observation(
        jnp.asarray(hist, jnp.float32),
        jnp.asarray(route_arr, jnp.float32),
        lane_stack,
        jnp.asarray(act, jnp.float32),
        jnp.asarray(sizes, jnp.float32),
        jnp.asarray(amask).astype(bool),
        jnp.asarray(esize, jnp.float32),
        jnp.asarray(limit, jnp.float32),
        config=config,
    )


# ------------------------------------------------------------------------ validation


def _shaped(name: str, value: Any, shape: tuple[int | None, ...]) -> Any:
    """`value` as an array (tracers stay tracers) with `shape` (None = any length)."""
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(value)):
        arr = jnp.asarray(value)
    else:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name}: not an array ({err})") from None
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            raise ValueError(f"{name}: expected numbers, got dtype {arr.dtype}")
    got = tuple(np.shape(arr))
    if len(got) != len(shape) or any(
        s is not None and g != s for g, s in zip(got, shape, strict=True)
    ):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + (
            ",)" if len(shape) == 1 else ")"
        )
        raise ValueError(f"{name}: expected shape {want}, got {got}")
    return arr


def _finite(name: str, arr: np.ndarray, rows: np.ndarray | None = None) -> None:
    bad = ~np.isfinite(arr.astype(np.float64))
    if rows is not None:
        bad = bad & rows.reshape(rows.shape + (1,) * (bad.ndim - rows.ndim))
    if np.any(bad):
        where = np.argwhere(bad)[0].tolist()
        raise ValueError(f"{name}: non-finite value at index {where} (shape {arr.shape})")


def _length(points: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))


def _distance_to(points: np.ndarray, xy: np.ndarray) -> float:
    """Distance (m) of `xy` from the polyline `points` (segments clamped)."""
    a, ab = points[:-1], np.diff(points, axis=0)
    u = np.clip(np.sum((xy - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
    return float(np.min(np.hypot(*(a + u[:, None] * ab - xy).T)))


def _check_values(hist, route, act, sizes, amask, esize, limit, lane_list) -> None:
    """Value checks of concrete inputs (ValueError naming the argument)."""
    _finite("ego_history", hist)
    _finite("route", route)
    amask = amask.astype(bool)
    _finite("actors", act, amask)
    _finite("actor_sizes", sizes, amask)
    if np.any(sizes.astype(np.float64)[amask] <= 0):
        raise ValueError("actor_sizes: a length or width is not positive")
    _finite("ego_size", esize)
    if np.any(esize <= 0):
        raise ValueError(f"ego_size: length and width must be positive, got {esize.tolist()}")
    _finite("speed_limit", limit)
    if limit < 0:
        raise ValueError(f"speed_limit: must be >= 0 m/s (0 = unknown), got {float(limit)}")
    for i, lane in lane_list:
        _finite(f"lanes[{i}]", lane)
    route = route.astype(np.float64)
    length = _length(route)
    if length < MIN_LANE_LENGTH:
        raise ValueError(
            f"route: too short ({length:.3g} m along {route.shape[0]} points; at least "
            f"{MIN_LANE_LENGTH} m needed)"
        )
    offset = _distance_to(route, hist[-1, :2].astype(np.float64))
    if offset > MAX_ROUTE_OFFSET:
        raise ValueError(
            f"route: the ego is {offset:.1f} m from it (more than {MAX_ROUTE_OFFSET} m): the "
            "route and ego_history must be in the same world frame"
        )


def _bucket(n: int, least: int) -> int:
    """The next power of two >= max(n, least): eager calls with similar sizes share one
    compiled program."""
    return 1 << (max(int(n), least) - 1).bit_length()


def _host_inputs(hist, route, lanes, act, sizes, amask):
    """Concrete inputs moved to the ego frame in float64 (as `data.scenes` does; the jnp
    transform is then the identity) and padded to bucket sizes: polylines repeat their last
    point (zero-length segments change nothing), actors get masked rows, and there are
    always at least 2 lanes (a missing one is a single point: no lane)."""
    hist = hist.astype(np.float64)
    origin = hist[-1, :2].copy()
    theta0 = float(hist[-1, 2])
    c, s = np.cos(theta0), np.sin(theta0)

    def frame(xy):
        d = np.asarray(xy, np.float64) - origin
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)

    heading = np.unwrap(hist[:, 2])
    hist = np.concatenate([frame(hist[:, :2]), (heading - heading[-1])[:, None], hist[:, 3:]], -1)
    hist[-1, :3] = 0.0
    route = frame(route)
    num = _bucket(max([len(route)] + [len(a) for a in lanes]), 16)
    route = _pad_points(route, num)
    lanes = [_pad_points(frame(a), num) for a in lanes]
    lanes += [np.zeros((num, 2))] * max(0, NUM_SIDE_LANES - len(lanes))
    amask = amask.astype(bool)
    act = np.where(amask[:, None], act.astype(np.float64), 0.0)
    sizes = np.where(amask[:, None], sizes.astype(np.float64), 1.0)
    act = np.concatenate([frame(act[:, :2]), (act[:, 2:3] - theta0), act[:, 3:]], -1)
    rows = _bucket(len(act), 16)
    pad = rows - len(act)
    act = np.concatenate([act, np.zeros((pad, 4))])
    sizes = np.concatenate([sizes, np.ones((pad, 2))])
    amask = np.concatenate([amask, np.zeros((pad,), bool)])
    return hist, route, lanes, act, sizes, amask


def _pad_points(points: Any, num: int) -> Any:
    """A polyline `(M, 2)` with its last point repeated up to `num` rows (numpy or jnp)."""
    xp = jnp if isinstance(points, jax.Array) else np
    extra = num - points.shape[0]
    if extra <= 0:
        return points
    return xp.concatenate([points, xp.repeat(points[-1:], extra, axis=0)])


# ------------------------------------------------------------------------ jnp core


def _fill_forward(points: jnp.ndarray) -> jnp.ndarray:
    """Rows with a non-finite value replaced by the previous finite row (the first finite
    one before it; zeros where no row is finite)."""
    ok = jnp.all(jnp.isfinite(points), axis=-1)
    idx = jnp.arange(points.shape[0])
    last = jax.lax.cummax(jnp.where(ok, idx, -1))
    src = jnp.maximum(last, jnp.argmax(ok))
    return jnp.where(jnp.any(ok), points[src], 0.0)


def _project(points: jnp.ndarray, xy: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Arc length `()` of the closest point to `xy` `(2,)` on the polyline `(M, 2)`
    (segments clamped, zero-length segments never chosen) and the unit tangent `(2,)` of
    its segment."""
    a, ab = points[:-1], points[1:] - points[:-1]
    len2 = jnp.sum(ab * ab, -1)
    ok = len2 > 1e-12
    safe2 = jnp.where(ok, len2, 1.0)
    u = jnp.clip(jnp.sum((xy - a) * ab, -1) / safe2, 0.0, 1.0)
    d2 = jnp.sum((a + u[:, None] * ab - xy) ** 2, -1)
    j = jnp.argmin(jnp.where(ok, d2, jnp.inf))
    seg = jnp.sqrt(safe2) * ok
    cum = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(seg)])
    tangent = ab[j] / jnp.sqrt(safe2[j])
    return cum[j] + u[j] * seg[j], tangent


def _cum_length(points: jnp.ndarray) -> jnp.ndarray:
    seg = jnp.sqrt(jnp.sum((points[1:] - points[:-1]) ** 2, -1))
    return jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(seg)])


def _at(points: jnp.ndarray, cum: jnp.ndarray, s: jnp.ndarray) -> jnp.ndarray:
    """Points at arc lengths `s` (clamped to the polyline)."""
    return jnp.stack([jnp.interp(s, cum, points[:, 0]), jnp.interp(s, cum, points[:, 1])], -1)


def _sample_lane(points, behind, ahead, spacing, num_points):
    """A polyline `(M, 2)` (ego frame) cropped around the ego's projection and sampled
    at `spacing` -> points `(P, 2)`, prefix mask `(P,)`, cropped length `()`."""
    cum = _cum_length(points)
    s_ego, _ = _project(points, jnp.zeros((2,)))
    start = jnp.maximum(s_ego - behind, 0.0)
    end = jnp.minimum(s_ego + ahead, cum[-1])
    i = jnp.arange(num_points, dtype=jnp.float32)
    stations = start + i * spacing
    mask = stations <= end + _END_TOL
    # Shorter than one spacing: its two end points (as `geometry.resample_polyline`).
    short = jnp.sum(mask) < 2
    stations = jnp.where(short & (i == 1), end, stations)
    mask = jnp.where(short, i < 2, mask)
    out = jnp.where(mask[:, None], _at(points, cum, jnp.minimum(stations, end)), 0.0)
    return out, mask, end - start


@functools.partial(jax.jit, static_argnames="config")
def _observation(hist, route, lanes, act, sizes, amask, esize, limit, *, config: SceneConfig):
    p, num_a = config.num_centerline_points, config.max_actors
    hist = _fill_forward(hist)
    origin, theta0 = hist[-1, :2], hist[-1, 2]
    heading = jnp.unwrap(hist[:, 2])
    xy = frame_xy(hist[:, :2], origin, theta0).at[-1].set(0.0)
    heading = (heading - heading[-1]).at[-1].set(0.0)
    speed = hist[:, 3]
    zeros = jnp.zeros_like(speed)
    controls = invert_bicycle(
        Trajectory(xy[:, 0], xy[:, 1], heading, speed, zeros, zeros), config.bicycle,
        config.inverse,
    )
    accel = jnp.concatenate([controls[:1, 0], controls[:, 0]])
    curv = jnp.tan(jnp.concatenate([controls[:1, 1], controls[:, 1]])) / config.bicycle.wheelbase
    history = Trajectory(xy[:, 0], xy[:, 1], heading, speed, accel, curv)

    # Route and lane options, sampled at one spacing fixed by the ego's speed.
    behind = config.route_behind
    ahead = jnp.maximum(config.route_ahead_min, config.route_ahead_time * speed[-1])
    spacing = (behind + ahead) / (p - 1)
    route_e = frame_xy(_fill_forward(route), origin, theta0)
    centerline, cmask, _ = _sample_lane(route_e, behind, ahead, spacing, p)
    side_lanes = jnp.zeros((NUM_SIDE_LANES, p, 2), jnp.float32)
    side_mask = jnp.zeros((NUM_SIDE_LANES, p), bool)
    if lanes.shape[0]:
        s_route, tangent = _project(route_e, jnp.zeros((2,)))
        foot_route = _at(route_e, _cum_length(route_e), s_route)
        pts, masks, offsets, valid = [], [], [], []
        for lane in lanes:
            lane_e = frame_xy(_fill_forward(lane), origin, theta0)
            lp, lm, length = _sample_lane(lane_e, behind, ahead, spacing, p)
            s_lane, _ = _project(lane_e, jnp.zeros((2,)))
            foot = _at(lane_e, _cum_length(lane_e), s_lane) - foot_route
            pts.append(lp)
            masks.append(lm)
            offsets.append(tangent[0] * foot[1] - tangent[1] * foot[0])  # + = left
            valid.append(length > MIN_LANE_LENGTH)
        pts, masks = jnp.stack(pts), jnp.stack(masks)
        offsets, valid = jnp.stack(offsets), jnp.stack(valid)
        for side, sign in enumerate((1.0, -1.0)):  # left, right
            here = valid & (sign * offsets > 0)
            k = jnp.argmin(jnp.where(here, jnp.abs(offsets), jnp.inf))
            any_here = jnp.any(here)
            side_lanes = side_lanes.at[side].set(jnp.where(any_here, pts[k], 0.0))
            side_mask = side_mask.at[side].set(masks[k] & any_here)

    # Actors: within the radius, nearest first, padded / truncated to A.
    if act.shape[0] < num_a:
        pad = num_a - act.shape[0]
        act = jnp.concatenate([act, jnp.zeros((pad, 4), act.dtype)])
        sizes = jnp.concatenate([sizes, jnp.ones((pad, 2), sizes.dtype)])
        amask = jnp.concatenate([amask, jnp.zeros((pad,), bool)])
    finite = jnp.all(jnp.isfinite(act), -1) & jnp.all(jnp.isfinite(sizes), -1)
    act = jnp.where(finite[:, None], act, 0.0)
    dist = jnp.sqrt(jnp.sum((act[:, :2] - origin) ** 2, -1))
    keep = amask & finite & (dist <= config.actor_radius)
    order = jnp.argsort(jnp.where(keep, dist, jnp.inf), stable=True)[:num_a]
    a_mask = keep[order]
    a_xy = frame_xy(act[order, :2], origin, theta0)
    a_heading = wrap_angle(act[order, 2] - theta0)
    actor_state = jnp.concatenate([a_xy, a_heading[:, None], act[order, 3:4]], -1)
    actor_state = jnp.where(a_mask[:, None], actor_state, 0.0)
    actor_size = jnp.where(a_mask[:, None], sizes[order], 0.0)
    predictions, probs = predict_actors(
        actor_state, a_mask, horizon=config.horizon_steps, dt=config.dt
    )
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Observation(
        history=jax.tree_util.tree_map(f32, history),
        history_controls=f32(controls),
        ego_size=f32(esize),
        centerline=f32(centerline),
        centerline_mask=cmask,
        side_lanes=f32(side_lanes),
        side_lanes_mask=side_mask,
        speed_limit=jnp.where(jnp.isfinite(limit), jnp.maximum(limit, 0.0), 0.0),
        actor_state=f32(actor_state),
        actor_size=f32(actor_size),
        actor_mask=a_mask,
        predictions=f32(predictions),
        prediction_probs=f32(probs),
    )
