"""Ego-frame planning scenes from a recording: one `Scene` per (file, vehicle, t0).

The ego is one recorded vehicle; its state at t0 defines the frame (origin at its logged
position, +x along its logged orientation). Per scene:

- **history**: the logged states t0 - H*dt .. t0 (x, y, heading, speed from the log);
  `history_controls` `(H, 2)` from `dynamics.invert_bicycle`; history acceleration /
  curvature at step i >= 1 are those controls (step 0 repeats the first control).
- **expert**: the logged states t0 .. t0 + T*dt; `expert_controls` `(T, 2)` from the
  dynamics inverse; `expert.acceleration[t] = a_{t-1}` and `expert.curvature[t] =
  tan(delta_{t-1}) / L` for t >= 1, step 0 takes the last history control (the measured
  current values in rollout semantics), so the expert is costed like a rollout.
- **route centerline**: the ego is map-matched to lanelets over its whole track by a
  Viterbi search (emission: distance and heading misalignment to each lanelet centerline
  within `lane_tolerance` / `heading_tolerance`; transitions: stay / successor free, lane
  change to a same-direction neighbour `lane_change_cost`, off-map `off_map_cost`). The route
  follows the matched lanelets from t0 - H onward the way the logged track went (successors,
  lane changes, turns), then the straightest successors until it reaches
  `max(route_ahead_min, route_ahead_time * v0)` metres ahead of the ego; it starts
  `route_behind` metres behind (predecessors prepended where needed). A lane change switches
  lanes where the ego crossed and is smoothed into a smoothstep of the lateral offset over
  +-`lane_change_time * v` metres of arc length around that point (across lanelet ends).
  The polyline is cropped to [-behind, +ahead] and resampled at a uniform spacing
  `(behind + ahead) / (P - 1)` (1.1 m at <= 20 m/s, 1.6 m at 30 m/s); where the map ends
  first the remaining points are masked.
- **actors**: every other vehicle recorded at t0 within `actor_radius` metres (centre
  distance), nearest first, up to A; their size, state at t0, logged future (mask False
  where not recorded) and `predict.predict_actors` hypotheses (turn rate from their last 1 s
  of logged headings).

Building is host numpy (float64) except the control inverse and predictions (jitted, batched
over scenes by `finish_scenes`). `build_scene` is the one-scene entry point; the dataset
uses `prepare_recording` + `raw_scene` + `finish_scenes` to batch the jitted parts.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.data.commonroad import Recording
from flowplan_jax.dynamics import BicycleConfig, invert_bicycle
from flowplan_jax.geometry import resample_polyline
from flowplan_jax.predict import predict_actors
from flowplan_jax.types import (
    DT,
    HISTORY_STEPS,
    HORIZON_STEPS,
    MAX_ACTORS,
    NUM_CENTERLINE_POINTS,
    NUM_SIDE_LANES,
    Scene,
    Trajectory,
)

__all__ = [
    "PreparedRecording",
    "SceneBatch",
    "SceneConfig",
    "SceneError",
    "build_scene",
    "empty_scenes",
    "chunked",
    "finish_scenes",
    "invert_controls",
    "predict_batch",
    "prepare_recording",
    "raw_scene",
    "stack_scenes",
    "window_starts",
]

YAW_HISTORY_STEPS = 11  # actor heading samples (t0 - 1 s .. t0) for the turn-rate mode


class SceneError(ValueError):
    """A scene cannot be built (track too short, ego off the map, unknown vehicle)."""


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static parameters of scene building (units: m, s, rad).

    Attributes:
      history_steps, horizon_steps: H and T (steps of `dt`).
      num_centerline_points, max_actors: P and A.
      dt: recording step (s); must equal the file's time step.
      actor_radius: actors within this centre distance (m) of the ego at t0 are kept.
      route_behind: centerline length behind the ego (m).
      route_ahead_min, route_ahead_time: centerline length ahead of the ego,
        max(route_ahead_min, route_ahead_time * v0) (m; v0 the ego speed at t0).
      lane_tolerance, heading_tolerance: a track point matches a lanelet only within this
        distance (m) of its centerline and this heading misalignment (rad).
      lane_sigma, heading_sigma: scales of the matching emission cost
        0.5 (dist / lane_sigma)^2 + 0.5 (dheading / heading_sigma)^2.
      lane_change_cost, off_map_cost: Viterbi transition costs (successor / stay are 0).
      lane_change_time: the route blends two lanes over +- this many seconds of ego travel.
      bicycle: dynamics parameters of the control inverse.
    """

    history_steps: int = HISTORY_STEPS
    horizon_steps: int = HORIZON_STEPS
    num_centerline_points: int = NUM_CENTERLINE_POINTS
    max_actors: int = MAX_ACTORS
    dt: float = DT
    actor_radius: float = 50.0
    route_behind: float = 10.0
    route_ahead_min: float = 60.0
    route_ahead_time: float = 3.0
    lane_tolerance: float = 3.0
    heading_tolerance: float = 1.0
    lane_sigma: float = 0.5
    heading_sigma: float = 0.3
    lane_change_cost: float = 6.0
    off_map_cost: float = 8.0
    lane_change_time: float = 3.0
    bicycle: BicycleConfig = BicycleConfig()

    def __post_init__(self) -> None:
        for name in ("history_steps", "horizon_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"SceneConfig.{name} must be >= 1")
        if self.num_centerline_points < 2:
            raise ValueError("SceneConfig.num_centerline_points must be >= 2")
        if self.max_actors < 1:
            raise ValueError("SceneConfig.max_actors must be >= 1")
        for name in ("dt", "actor_radius", "route_ahead_min", "lane_tolerance", "lane_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SceneConfig.{name} must be positive")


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


# --------------------------------------------------------------------------- polylines


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _arc(points: np.ndarray) -> np.ndarray:
    seg = np.hypot(*np.diff(points, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def _dedupe(points: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    if len(points) < 2:
        return points
    keep = np.concatenate([[True], np.hypot(*np.diff(points, axis=0).T) > tol])
    return points[keep]


def _at_fractions(points: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    s = _arc(points)
    target = np.clip(fractions, 0.0, 1.0) * s[-1]
    return np.stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])], -1)


def _project(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point on a polyline `(S+1, 2)` for points `(N, 2)`.

    Returns distance `(N,)` (m), arc length `(N,)` (m) and tangent heading `(N,)` (rad) there.
    """
    a, b = line[:-1], line[1:]
    ab = b - a
    seg_len2 = np.maximum(np.sum(ab * ab, -1), 1e-12)
    rel = points[:, None, :] - a[None]
    u = np.clip(np.sum(rel * ab[None], -1) / seg_len2[None], 0.0, 1.0)  # (N, S)
    foot = a[None] + u[..., None] * ab[None]
    dist2 = np.sum((points[:, None, :] - foot) ** 2, -1)
    j = np.argmin(dist2, axis=1)
    rows = np.arange(len(points))
    s_cum = _arc(line)
    s = s_cum[j] + u[rows, j] * np.sqrt(seg_len2[j])
    heading = np.arctan2(ab[j, 1], ab[j, 0])
    return np.sqrt(dist2[rows, j]), s, heading


def _crop(points: np.ndarray, start: float, end: float) -> np.ndarray:
    """The part of a polyline between arc lengths `start` and `end` (clamped to it)."""
    s = _arc(points)
    start, end = max(start, 0.0), min(end, s[-1])
    inner = (s > start) & (s < end)
    ends = np.stack(
        [
            [np.interp(start, s, points[:, 0]), np.interp(start, s, points[:, 1])],
            [np.interp(end, s, points[:, 0]), np.interp(end, s, points[:, 1])],
        ]
    )
    return _dedupe(np.concatenate([ends[:1], points[inner], ends[1:]]))


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


# --------------------------------------------------------------------------- map matching


@dataclasses.dataclass
class PreparedRecording:
    """Per-recording precomputation shared by all its scenes.

    - `ids`: lanelet ids, index order; `lines`: centerline per index `(C, 2)`;
      `succ`, `pred`: successor / predecessor indices; `same_adj`: same-direction
      neighbour indices.
    - `times`: `(G,)` global time steps; `x, y, heading, speed`: `(V, G)` float64 (heading
      unwrapped per track); `present`: `(V, G)` bool; `vehicle_ids`: `(V,)`;
      `sizes`: `(V, 2)` length, width.
    - `lanes`: vehicle id -> `(N,)` matched lanelet index per track step (-1 off the map).
    """

    recording: Recording
    config: SceneConfig
    ids: list[int]
    lines: list[np.ndarray]
    succ: list[list[int]]
    pred: list[list[int]]
    same_adj: list[list[int]]
    times: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    present: np.ndarray
    vehicle_ids: np.ndarray
    vehicle_row: dict[int, int]
    sizes: np.ndarray
    lanes: dict[int, np.ndarray]


def _transition_matrix(prep: PreparedRecording) -> np.ndarray:
    """`(L+1, L+1)` Viterbi transition costs; index L is the off-map state."""
    cfg = prep.config
    num = len(prep.ids)
    trans = np.full((num + 1, num + 1), np.inf)
    for i in range(num):
        trans[i, i] = 0.0
        for j in prep.succ[i]:
            trans[i, j] = 0.0
            for k in prep.succ[j]:  # skipping a short lanelet within one step
                trans[i, k] = min(trans[i, k], 0.5)
        for j in prep.same_adj[i]:
            trans[i, j] = min(trans[i, j], cfg.lane_change_cost)
            for k in prep.succ[j]:
                trans[i, k] = min(trans[i, k], cfg.lane_change_cost)
        for j in prep.succ[i]:
            for k in prep.same_adj[j]:
                trans[i, k] = min(trans[i, k], cfg.lane_change_cost)
    trans[:num, num] = cfg.off_map_cost
    trans[num, :num] = cfg.off_map_cost
    trans[num, num] = 0.0
    return trans


def _emissions(prep: PreparedRecording, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """`(N, L+1)` emission costs of track points (inf outside the tolerances)."""
    cfg = prep.config
    out = np.full((len(xy), len(prep.ids) + 1), np.inf)
    for i, line in enumerate(prep.lines):
        dist, _, tangent = _project(xy, line)
        dh = np.abs(_wrap(heading - tangent))
        cost = 0.5 * (dist / cfg.lane_sigma) ** 2 + 0.5 * (dh / cfg.heading_sigma) ** 2
        ok = (dist <= cfg.lane_tolerance) & (dh <= cfg.heading_tolerance)
        out[:, i] = np.where(ok, cost, np.inf)
    out[:, -1] = 0.5 * (cfg.lane_tolerance / cfg.lane_sigma) ** 2
    return out


def _viterbi(emis: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Most likely state per step `(N,)` (-1 = off map) given `(N, L+1)` emissions."""
    num_steps, num_states = emis.shape
    off = num_states - 1
    cands = [np.flatnonzero(np.isfinite(row)) for row in emis]
    cost = emis[0, cands[0]]
    back: list[np.ndarray] = []
    for t in range(1, num_steps):
        step = cost[:, None] + trans[np.ix_(cands[t - 1], cands[t])]
        arg = np.argmin(step, axis=0)
        cost = step[arg, np.arange(len(cands[t]))] + emis[t, cands[t]]
        back.append(arg)
    state = np.empty(num_steps, np.int64)
    k = int(np.argmin(cost))
    state[-1] = cands[-1][k]
    for t in range(num_steps - 1, 0, -1):
        k = int(back[t - 1][k])
        state[t - 1] = cands[t - 1][k]
    return np.where(state == off, -1, state)


def prepare_recording(
    recording: Recording, config: SceneConfig = SceneConfig()
) -> PreparedRecording:
    """Index a recording: lanelet graph, dense time tables, map-matched lanelets per track."""
    if abs(recording.dt - config.dt) > 1e-9:
        raise SceneError(
            f"{recording.path}: timeStepSize {recording.dt} differs from SceneConfig.dt {config.dt}"
        )
    ids = sorted(recording.lanelets)
    index = {lid: i for i, lid in enumerate(ids)}
    lanelets = [recording.lanelets[lid] for lid in ids]
    lines = [ll.centerline for ll in lanelets]
    succ = [[index[s] for s in ll.successors if s in index] for ll in lanelets]
    pred = [[index[p] for p in ll.predecessors if p in index] for ll in lanelets]
    same_adj = []
    for ll in lanelets:
        adj = []
        if ll.adjacent_left is not None and ll.adjacent_left_same_dir and ll.adjacent_left in index:
            adj.append(index[ll.adjacent_left])
        if (
            ll.adjacent_right is not None
            and ll.adjacent_right_same_dir
            and ll.adjacent_right in index
        ):
            adj.append(index[ll.adjacent_right])
        same_adj.append(adj)

    tracks = list(recording.vehicles.values())
    if tracks:
        t_min = min(int(tr.time[0]) for tr in tracks)
        t_max = max(int(tr.time[-1]) for tr in tracks)
    else:
        t_min, t_max = 0, 0
    times = np.arange(t_min, t_max + 1)
    shape = (len(tracks), len(times))
    x, y, heading, speed = (np.zeros(shape) for _ in range(4))
    present = np.zeros(shape, bool)
    for row, tr in enumerate(tracks):
        cols = tr.time - t_min
        x[row, cols], y[row, cols] = tr.x, tr.y
        heading[row, cols] = np.unwrap(tr.orientation)
        speed[row, cols] = tr.velocity
        present[row, cols] = True
    prep = PreparedRecording(
        recording=recording,
        config=config,
        ids=ids,
        lines=lines,
        succ=succ,
        pred=pred,
        same_adj=same_adj,
        times=times,
        x=x,
        y=y,
        heading=heading,
        speed=speed,
        present=present,
        vehicle_ids=np.array([tr.id for tr in tracks], np.int64),
        vehicle_row={tr.id: row for row, tr in enumerate(tracks)},
        sizes=np.array([[tr.length, tr.width] for tr in tracks], np.float64).reshape(-1, 2),
        lanes={},
    )
    if tracks:
        trans = _transition_matrix(prep)
        xy_all = np.concatenate([np.stack([tr.x, tr.y], -1) for tr in tracks])
        th_all = np.concatenate([tr.orientation for tr in tracks])
        emis_all = _emissions(prep, xy_all, th_all)
        start = 0
        for tr in tracks:
            emis = emis_all[start : start + tr.num_steps]
            start += tr.num_steps
            prep.lanes[tr.id] = _viterbi(emis, trans)
    return prep


# --------------------------------------------------------------------------- routes


def _straightest(prep: PreparedRecording, current: int, options: list[int]) -> int:
    """The successor (or predecessor) whose direction deviates least from `current`'s."""
    line = prep.lines[current]
    ref = math.atan2(*(line[-1] - line[-2])[::-1])
    best, best_dev = options[0], np.inf
    for o in options:
        other = prep.lines[o]
        dev = abs(_wrap(math.atan2(*(other[1] - other[0])[::-1]) - ref))
        if dev < best_dev:
            best, best_dev = o, dev
    return best


def _dense(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    """The polyline resampled uniformly at about `step` m (at least its own vertex count)."""
    num = max(len(points), int(math.ceil(_arc(points)[-1] / step)) + 1, 2)
    return _at_fractions(points, np.linspace(0.0, 1.0, num))


def _left_normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals `(N, 2)` of a polyline `(N, 2)` (central-difference tangents);
    NaN for a single point (the caller fills it from a neighbour)."""
    if len(points) < 2:
        return np.full((len(points), 2), np.nan)
    tangent = np.gradient(points, axis=0)
    tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
    return np.stack([-tangent[:, 1], tangent[:, 0]], -1)


def _from_station(points: np.ndarray, start: float) -> np.ndarray:
    return _crop(points, start, _arc(points)[-1])


def _route_polyline(
    prep: PreparedRecording, lanes: np.ndarray, xy: np.ndarray, speed: np.ndarray, k0: int
) -> tuple[np.ndarray, list[int], bool]:
    """Route polyline in map coordinates (float64) for the track steps `lanes` (from t0-H).

    `xy`, `speed` are the track positions / speeds for the same steps; `k0` indexes t0 in
    them. The matched lanelets are chained (successors as they are; a lane change cuts the
    old lane and enters the new one where the ego crossed), extended with predecessors
    behind and the straightest successors ahead. Each lane change is then smoothed on the
    chained polyline: points within +-`lane_change_time * v` m (arc length) of the switch
    are shifted along the local normal by (smoothstep - step) times the lateral offset
    between the two lanes, which removes the jump even when the blend spans lanelet ends.
    Returns the polyline, the lanelet ids along it and whether it changes lane.
    """
    cfg = prep.config
    runs: list[tuple[int, int]] = []  # (lanelet index, first step)
    for k, lane in enumerate(lanes):
        if lane >= 0 and (not runs or runs[-1][0] != lane):
            runs.append((int(lane), k))
    if not runs:
        raise SceneError("the ego track matches no lanelet")

    # Pieces: [lanelet index, dense points, join] with join "succ" or ("lateral", o, half).
    def piece(idx: int) -> list[Any]:
        return [idx, _dense(prep.lines[idx]), "succ"]

    pieces: list[list[Any]] = [piece(runs[0][0])]
    behind, guard, head = 0.0, 0, runs[0][0]
    while behind < cfg.route_behind + 20.0 and prep.pred[head] and guard < 5:
        head = _straightest(prep, head, prep.pred[head]) if len(prep.pred[head]) > 1 else (
            prep.pred[head][0]
        )
        pieces.insert(0, piece(head))
        behind += _arc(prep.lines[head])[-1]
        guard += 1

    def lateral(to: int, kb: int) -> None:
        """Leave the last piece where the ego crossed (steps kb-1, kb) and enter `to`."""
        crossing = xy[max(kb - 1, 0) : kb + 1].mean(0, keepdims=True)
        last = pieces[-1][1]
        _, s_from, _ = _project(crossing, last)
        target = _dense(prep.lines[to])
        _, s_to, _ = _project(crossing, target)
        kept = _crop(last, 0.0, s_from[0]) if s_from[0] > 1e-6 else last[:1]
        entered = _from_station(target, s_to[0])
        if len(entered) < 2:
            entered = target[-2:]
        _, _, tangent = _project(kept[-1:], last)
        normal = np.array([-math.sin(tangent[0]), math.cos(tangent[0])])
        offset = float(np.dot(entered[0] - kept[-1], normal))
        half = max(cfg.lane_change_time * max(float(speed[kb]), 2.0), 5.0)
        pieces[-1][1] = kept
        pieces.append([to, entered, ("lateral", offset, half)])

    for (a, _), (b, kb) in zip(runs[:-1], runs[1:], strict=True):
        if b in prep.succ[a]:
            pieces.append(piece(b))
            continue
        mids = [m for m in prep.succ[a] if b in prep.succ[m]]
        if mids:
            pieces.append(piece(mids[0]))
            pieces.append(piece(b))
            continue
        if b in prep.same_adj[a]:
            lateral(b, kb)
            continue
        via = [m for m in prep.succ[a] if b in prep.same_adj[m]]
        if via:  # entered the successor, then changed lane
            pieces.append(piece(via[0]))
            lateral(b, kb)
            continue
        via = [m for m in prep.same_adj[a] if b in prep.succ[m]]
        if via:  # changed lane right at the lanelet end
            lateral(via[0], kb)
            pieces.append(piece(b))
            continue
        break  # disconnected (map gap): the route ends at the last connected lanelet

    # Extend ahead with the straightest successors.
    needed = max(cfg.route_ahead_min, cfg.route_ahead_time * float(speed[k0])) + 5.0
    _, s_ego, _ = _project(xy[k0 : k0 + 1], np.concatenate([p[1] for p in pieces]))
    ahead = sum(_arc(p[1])[-1] for p in pieces) - s_ego[0]
    tail, guard = pieces[-1][0], 0
    while ahead < needed and prep.succ[tail] and guard < 20:
        tail = _straightest(prep, tail, prep.succ[tail])
        pieces.append(piece(tail))
        ahead += _arc(prep.lines[tail])[-1]
        guard += 1

    # Chain: stations along the pieces (a lateral join adds no length), then smooth joins.
    points, stations, normals, owner = [], [], [], []
    station = 0.0
    for i, (_, pts, join) in enumerate(pieces):
        if i > 0 and join == "succ":
            station += float(np.hypot(*(pts[0] - points[-1][-1])))
        local = _arc(pts)
        points.append(pts)
        stations.append(station + local)
        normals.append(_left_normals(pts))
        owner.append(np.full(len(pts), i))
        station += local[-1]
    for i, n in enumerate(normals):  # single-point pieces borrow a neighbour's normal
        if np.isnan(n).any():
            other = normals[i + 1] if i + 1 < len(normals) else normals[i - 1]
            n[:] = other[0] if i + 1 < len(normals) else other[-1]
    pts_all = np.concatenate(points)
    st_all = np.concatenate(stations)
    n_all = np.nan_to_num(np.concatenate(normals))
    own = np.concatenate(owner)
    lane_change = False
    for i, (_, _, join) in enumerate(pieces):
        if join == "succ":
            continue
        lane_change = True
        _, offset, half = join
        switch = stations[i][0]
        w = _smoothstep((st_all - (switch - half)) / (2.0 * half))
        step = (own >= i).astype(float)
        pts_all = pts_all + ((w - step) * offset)[:, None] * n_all
    if lane_change:
        # Drop points that step backwards along the local direction (where the cut and the
        # entry point of a lane change do not line up exactly), so the route never loops.
        tangent = np.stack([n_all[:, 1], -n_all[:, 0]], -1)
        step_len = np.concatenate([[1.0], np.sum(np.diff(pts_all, axis=0) * tangent[1:], -1)])
        progress = np.cumsum(step_len)
        keep = progress >= np.maximum.accumulate(progress) - 1e-9
        keep[0] = True
        pts_all = pts_all[keep]
    route = _dedupe(pts_all)
    ids: list[int] = []
    for p in pieces:
        if not ids or ids[-1] != prep.ids[p[0]]:
            ids.append(prep.ids[p[0]])
    return route, ids, lane_change


# --------------------------------------------------------------------------- scenes


def window_starts(num_steps: int, config: SceneConfig, stride: int) -> np.ndarray:
    """Track-step indices of t0 for windows with full history and future, `stride` apart."""
    first, last = config.history_steps, num_steps - 1 - config.horizon_steps
    if last < first:
        return np.zeros((0,), np.int64)
    return np.arange(first, last + 1, stride, dtype=np.int64)


def _to_ego(x: np.ndarray, y: np.ndarray, origin: tuple[float, float], theta0: float):
    dx, dy = x - origin[0], y - origin[1]
    c, s = math.cos(theta0), math.sin(theta0)
    return c * dx + s * dy, -s * dx + c * dy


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


def raw_scene(prep: PreparedRecording, vehicle_id: int, t0: int) -> tuple[dict, dict]:
    """Host part of a scene: every `Scene` array except controls and predictions.

    Args:
      prep: `prepare_recording` output; vehicle_id: the ego's obstacle id; t0: global time
        step of the current state.

    Returns:
      `raw` dict of float64/bool numpy arrays (history/expert states, centerline, actors,
      actor yaw-rate history) and `meta` dict (file, vehicle_id, t0, location, ...).
      Raises `SceneError` when the window or the route cannot be built.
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

    ex, ey = _to_ego(track.x[lo : hi + 1], track.y[lo : hi + 1], origin, theta0)
    eth = theta_unwrapped[lo : hi + 1] - theta0
    ev = track.velocity[lo : hi + 1]
    ex[h], ey[h], eth[h] = 0.0, 0.0, 0.0

    # Route centerline.
    lanes = prep.lanes[vehicle_id][lo:]
    xy_track = np.stack([track.x[lo:], track.y[lo:]], -1)
    route, route_ids, lane_change = _route_polyline(
        prep, lanes, xy_track, track.velocity[lo:], h
    )
    dist, s_ego, _ = _project(xy_track[h : h + 1], route)
    ahead = max(cfg.route_ahead_min, cfg.route_ahead_time * float(track.velocity[k0]))
    total = cfg.route_behind + ahead
    cropped = _crop(route, s_ego[0] - cfg.route_behind, s_ego[0] + ahead)
    if len(cropped) < 2:
        raise SceneError(f"{rec.path}: vehicle {vehicle_id} at {t0}: degenerate route")
    cx, cy = _to_ego(cropped[:, 0], cropped[:, 1], origin, theta0)
    spacing = total / (cfg.num_centerline_points - 1)
    centerline, cmask = resample_polyline(
        np.stack([cx, cy], -1), cfg.num_centerline_points, spacing=spacing
    )
    route_ahead = float(min(_arc(route)[-1] - s_ego[0], ahead))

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
        ax, ay = _to_ego(prep.x[cand, col], prep.y[cand, col], origin, theta0)
        ath_raw = prep.heading[cand, col] - theta0
        ath = _wrap(ath_raw)
        shift = (ath - ath_raw)[:, None]
        actor_state[:n] = np.stack([ax, ay, ath, prep.speed[cand, col]], -1)
        actor_size[:n] = prep.sizes[cand]
        actor_mask[:n] = True
        fcols = np.arange(col + 1, col + horizon + 1)
        fvalid = fcols < num_cols
        fc = np.minimum(fcols, num_cols - 1)
        fx, fy = _to_ego(prep.x[cand][:, fc], prep.y[cand][:, fc], origin, theta0)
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

    raw = {
        "history_states": np.stack([ex[: h + 1], ey[: h + 1], eth[: h + 1], ev[: h + 1]], -1),
        "expert_states": np.stack([ex[h:], ey[h:], eth[h:], ev[h:]], -1),
        "ego_size": np.array([track.length, track.width]),
        "centerline": centerline,
        "centerline_mask": cmask,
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
        "route_lanelets": route_ids,
        "lane_change": bool(lane_change),
        "route_ahead_m": route_ahead,
        "route_offset_m": float(dist[0]),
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
        return invert_bicycle(traj, bic)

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
