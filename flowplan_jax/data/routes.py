"""Lane options from the map at t0: the current lane's reference line and its neighbours.

What a car knows at t0 is the map, its own past and a navigation goal; it never knows where
or when it will change lanes. So the reference lines are built from the lanelet graph alone:

- **current lane**: the lanelet the ego occupies at t0 by causal map matching
  (`PreparedRecording.causal_lanes`: the matched state given the track up to t0), extended
  behind through predecessors and ahead through successors until `behind` / `ahead` metres
  around the ego are covered. Where a lanelet has several successors (a fork or a turn),
  navigation decides: the successor on a road (`PreparedRecording.road`, lanelets joined by
  same-direction adjacency) that the logged vehicle later drove on is preferred, then the
  straightest. Only the set of roads is used, never a lateral position or time, so moving
  the logged future sideways by a lane changes nothing (the test does exactly that).
- **left / right lanes**: the same-direction neighbours of the ego's lanelet, extended the
  same way; at a fork, a successor beside the current lane's chain is preferred.

Everything here is host numpy in map coordinates; `scenes.raw_scene` moves the lines to the
ego frame and resamples them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from flowplan_jax.data.mapmatch import PreparedRecording
from flowplan_jax.data.polylines import arc_length, crop, dedupe, dense, project, wrap_angle

__all__ = ["LaneOptions", "lane_options", "navigation_roads", "side_neighbours"]

_MAX_PIECES = 40  # guard against loops in a malformed lanelet graph


@dataclasses.dataclass
class LaneOptions:
    """Map-frame reference lines (float64 `(N, 2)`, cropped around the ego).

    - `current`: the ego's lane; `left`, `right`: the neighbours (None where there is none).
    - `lanelet`: index of the ego's lanelet; `current_lanelets`: lanelet ids along `current`.
    - `offset`: distance (m) of the ego from `current` at t0; `ahead`: route length (m)
      ahead of the ego (less than asked where the map ends).
    """

    current: np.ndarray
    left: np.ndarray | None
    right: np.ndarray | None
    lanelet: int
    current_lanelets: list[int]
    offset: float
    ahead: float


def side_neighbours(prep: PreparedRecording, index: int) -> tuple[int | None, int | None]:
    """Indices of the same-direction (left, right) neighbours of lanelet `index`."""
    ll = prep.recording.lanelets[prep.ids[index]]
    pos = {lid: i for i, lid in enumerate(prep.ids)}
    left = pos.get(ll.adjacent_left) if ll.adjacent_left_same_dir else None
    right = pos.get(ll.adjacent_right) if ll.adjacent_right_same_dir else None
    return left, right


def navigation_roads(prep: PreparedRecording, vehicle_id: int, k0: int) -> set[int]:
    """Roads (`prep.road` values) the vehicle's whole-track matching visits after step `k0`
    of its track: the navigation goal, at the resolution of roads, not lanes."""
    later = prep.lanes[vehicle_id][k0 + 1 :]
    return {int(prep.road[i]) for i in later if i >= 0}


def _direction(line: np.ndarray, at_end: bool) -> float:
    d = line[-1] - line[-2] if at_end else line[1] - line[0]
    return math.atan2(d[1], d[0])


def _pick(
    prep: PreparedRecording,
    current: int,
    options: list[int],
    forward: bool,
    prefer: list[set[int]],
) -> int:
    """One of `options` (successors if `forward`, else predecessors): the first preference
    set (of lanelet indices) that holds some, then the smallest change of direction."""
    for pref in prefer:
        chosen = [o for o in options if o in pref]
        if chosen:
            options = chosen
            break
    ref = _direction(prep.lines[current], at_end=forward)
    return min(
        options,
        key=lambda o: abs(wrap_angle(_direction(prep.lines[o], at_end=not forward) - ref)),
    )


def _chain(
    prep: PreparedRecording,
    start: int,
    xy: np.ndarray,
    behind: float,
    ahead: float,
    prefer: list[set[int]],
) -> tuple[np.ndarray, list[int]]:
    """Polyline (map frame) from `behind` m behind to `ahead` m ahead of the point `xy`
    `(2,)` along lanelet `start` and its predecessors / successors, and the lanelets used."""
    _, s_in, _ = project(xy[None], prep.lines[start])
    length = arc_length(prep.lines[start])[-1]
    pieces = [start]
    covered, head = float(s_in[0]), start
    while covered < behind + 5.0 and prep.pred[head] and len(pieces) < _MAX_PIECES:
        head = _pick(prep, head, prep.pred[head], forward=False, prefer=[])
        if head in pieces:
            break
        pieces.insert(0, head)
        covered += arc_length(prep.lines[head])[-1]
    covered, tail = length - float(s_in[0]), start
    while covered < ahead + 5.0 and prep.succ[tail] and len(pieces) < _MAX_PIECES:
        tail = _pick(prep, tail, prep.succ[tail], forward=True, prefer=prefer)
        if tail in pieces:
            break
        pieces.append(tail)
        covered += arc_length(prep.lines[tail])[-1]
    line = dedupe(np.concatenate([dense(prep.lines[p]) for p in pieces]))
    return line, pieces


def lane_options(
    prep: PreparedRecording,
    lanelet: int,
    xy: np.ndarray,
    behind: float,
    ahead: float,
    roads: frozenset[int] | set[int] = frozenset(),
) -> LaneOptions:
    """The lane options around the point `xy` `(2,)` (map frame, m) in lanelet `lanelet`.

    Args:
      prep: the prepared recording; lanelet: index of the ego's lanelet at t0.
      behind, ahead: metres of each line behind / ahead of the ego's projection.
      roads: navigation roads (`navigation_roads`) preferred at forks; empty = straightest.
    """
    road_lanelets = {i for i in range(len(prep.ids)) if int(prep.road[i]) in roads}
    line, pieces = _chain(prep, lanelet, xy, behind, ahead, [road_lanelets])
    dist, s_ego, _ = project(xy[None], line)
    current = crop(line, float(s_ego[0]) - behind, float(s_ego[0]) + ahead)
    total_ahead = float(min(arc_length(line)[-1] - s_ego[0], ahead))

    beside: set[int] = set()
    for p in pieces:
        beside.update(x for x in side_neighbours(prep, p) if x is not None)
    sides: list[np.ndarray | None] = []
    for neighbour in side_neighbours(prep, lanelet):
        if neighbour is None:
            sides.append(None)
            continue
        side, _ = _chain(prep, neighbour, xy, behind, ahead, [beside, road_lanelets])
        _, s_side, _ = project(xy[None], side)
        cropped = crop(side, float(s_side[0]) - behind, float(s_side[0]) + ahead)
        sides.append(cropped if len(cropped) >= 2 and arc_length(cropped)[-1] > 1.0 else None)
    return LaneOptions(
        current=current,
        left=sides[0],
        right=sides[1],
        lanelet=lanelet,
        current_lanelets=[prep.ids[p] for p in pieces],
        offset=float(dist[0]),
        ahead=total_ahead,
    )
