"""Map matching: a recording's lanelet graph and, per recorded vehicle, its lanelet per step.

Emission cost of a track point for lanelet i: 0.5 (dist / lane_sigma)^2 + 0.5 (dheading /
heading_sigma)^2 within `lane_tolerance` / `heading_tolerance` (inf outside); an off-map
state costs as much as a point at the tolerance. Transitions: stay / successor free (a
successor's successor 0.5, for short lanelets skipped within one step), lane change to a
same-direction neighbour `lane_change_cost`, off-map `off_map_cost`.

Two answers per track: `lanes`, the Viterbi path of the whole track (it uses the future:
for labels and navigation only), and `causal_lanes`, the filtered state at each step given
the track up to that step (what a car knows at t0).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from flowplan_jax.data.commonroad import Recording
from flowplan_jax.data.polylines import project, wrap_angle
from flowplan_jax.data.scene_config import SceneConfig, SceneError

__all__ = ["PreparedRecording", "prepare_recording"]


@dataclasses.dataclass
class PreparedRecording:
    """Per-recording precomputation shared by all its scenes.

    - `ids`: lanelet ids, index order; `lines`: centerline per index `(C, 2)`;
      `succ`, `pred`: successor / predecessor indices; `same_adj`: same-direction
      neighbour indices.
    - `times`: `(G,)` global time steps; `x, y, heading, speed`: `(V, G)` float64 (heading
      unwrapped per track); `present`: `(V, G)` bool; `vehicle_ids`: `(V,)`;
      `sizes`: `(V, 2)` length, width.
    - `lanes`: vehicle id -> `(N,)` matched lanelet index per track step (-1 off the map),
      the Viterbi path of the whole track (it sees the future: labels and navigation only).
    - `causal_lanes`: vehicle id -> `(N,)` the lanelet index at each step given the track
      up to that step only (the end state of the Viterbi path of the prefix).
    - `road`: `(C,)` road index per lanelet: lanelets joined by same-direction adjacency
      share one (the lanes of one carriageway piece).
    - `speed_limit`: `(C,)` m/s per lanelet from the map's signs, 0 where none.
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
    causal_lanes: dict[int, np.ndarray]
    road: np.ndarray
    speed_limit: np.ndarray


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
        dist, _, tangent = project(xy, line)
        dh = np.abs(wrap_angle(heading - tangent))
        cost = 0.5 * (dist / cfg.lane_sigma) ** 2 + 0.5 * (dh / cfg.heading_sigma) ** 2
        ok = (dist <= cfg.lane_tolerance) & (dh <= cfg.heading_tolerance)
        out[:, i] = np.where(ok, cost, np.inf)
    out[:, -1] = 0.5 * (cfg.lane_tolerance / cfg.lane_sigma) ** 2
    return out


def _causal(emis: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Per step, the most likely state `(N,)` (-1 = off map) given the steps up to it.

    This is the forward (filtering) pass of `_viterbi`: the arg-min of the forward cost at
    step k is the last state of the Viterbi path of steps 0..k, so it never depends on
    later observations.
    """
    num_states = emis.shape[1]
    off = num_states - 1
    cands = [np.flatnonzero(np.isfinite(row)) for row in emis]
    cost = emis[0, cands[0]]
    out = np.empty(len(emis), np.int64)
    out[0] = cands[0][int(np.argmin(cost))]
    for t in range(1, len(emis)):
        step = cost[:, None] + trans[np.ix_(cands[t - 1], cands[t])]
        cost = step.min(axis=0) + emis[t, cands[t]]
        out[t] = cands[t][int(np.argmin(cost))]
    return np.where(out == off, -1, out)


def _roads(same_adj: list[list[int]]) -> np.ndarray:
    """Connected components of the same-direction adjacency graph `(C,)`."""
    road = np.full(len(same_adj), -1, np.int64)
    for start in range(len(same_adj)):
        if road[start] >= 0:
            continue
        stack = [start]
        road[start] = start
        while stack:
            i = stack.pop()
            for j in same_adj[i]:
                if road[j] < 0:
                    road[j] = start
                    stack.append(j)
    return road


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
        causal_lanes={},
        road=_roads(same_adj),
        speed_limit=np.array([ll.speed_limit for ll in lanelets], np.float64),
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
            prep.causal_lanes[tr.id] = _causal(emis, trans)
    return prep
