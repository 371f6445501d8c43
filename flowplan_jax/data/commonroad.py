"""CommonRoad 2020a XML reader: lanelets and recorded vehicle tracks as plain numpy arrays.

Only the standard library's `xml.etree.ElementTree` is used (no `commonroad-io`, whose
protobuf pin conflicts with flax's orbax-checkpoint). Positions are in metres in the file's
map frame, angles in radians, time as integer steps of `Recording.dt` seconds (0.1 s for NGSIM).

A malformed file never yields silently wrong data: truncated XML, a missing required
element, a non-numeric, non-finite or out-of-range value (see `LIMITS`), a duplicate
lanelet or obstacle id and non-increasing time steps raise `CommonRoadError` (a
`ValueError`) whose message names the file and the element (with the lanelet / obstacle
id and state index). What is read is therefore finite and of a physically sane size (no
overflow downstream). References to lanelets that are not in the file are kept (maps cut
out of a larger one have them); the scene builder ignores them.
"""

from __future__ import annotations

import dataclasses
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

from flowplan_jax.data.polylines import arc_length, at_fractions, dedupe

__all__ = [
    "CommonRoadError",
    "Lanelet",
    "Recording",
    "Track",
    "centerline_from_bounds",
    "map_id_of",
    "location_of",
    "read_recording",
    "skip_file",
]


class CommonRoadError(ValueError):
    """A CommonRoad file is malformed; the message names the file and the element."""


# Largest accepted magnitude of each value (a file beyond them is malformed, not a scene):
# positions (m), box sizes (m), orientation (rad, unwrapped tracks allowed), velocity
# (m/s), acceleration (m/s^2), time steps (integer, 0 .. 10^5: 2.8 h at 0.1 s; the scene
# builder keeps dense per-step tables), ids and refs (int64 range), timeStepSize (s).
MIN_SIZE = 0.01  # smallest accepted box length / width (m)
LIMITS = {
    "x": 1e7,
    "y": 1e7,
    "length": 1e3,
    "width": 1e3,
    "orientation": 1e4,
    "velocity": 1e3,
    "acceleration": 1e4,
    "time": 1e5,
    "id": 2.0**62,
    "timeStepSize": 1e3,
}


@dataclasses.dataclass(frozen=True)
class Lanelet:
    """One lane piece.

    - `left`, `right`: `(N, 2)` / `(M, 2)` float64 bound polylines (m), in driving direction,
      consecutive duplicate points removed.
    - `centerline`: `(C, 2)` float64, the pointwise mean of both bounds resampled to the
      same normalised arc length (see `centerline_from_bounds`).
    - `predecessors`, `successors`: lanelet ids.
    - `adjacent_left` / `adjacent_right`: neighbour id or None; `*_same_dir`: True when the
      neighbour is driven in the same direction (`drivingDir="same"`).
    """

    id: int
    left: np.ndarray
    right: np.ndarray
    centerline: np.ndarray
    predecessors: tuple[int, ...]
    successors: tuple[int, ...]
    adjacent_left: int | None
    adjacent_left_same_dir: bool
    adjacent_right: int | None
    adjacent_right_same_dir: bool
    speed_limit: float = 0.0  # m/s, from a referenced speed-limit sign; 0 = none given


@dataclasses.dataclass(frozen=True)
class Track:
    """One recorded vehicle (the initial state followed by its trajectory states).

    - `length`, `width`: box size (m).
    - `time`: `(N,)` int64 time steps, strictly increasing.
    - `x`, `y` (m), `orientation` (rad), `velocity` (m/s), `acceleration` (m/s^2): `(N,)`
      float64, one value per time step. `acceleration` is optional in CommonRoad: when a
      track has none at all it is the central-difference derivative of `velocity`.
    """

    id: int
    type: str
    length: float
    width: float
    time: np.ndarray
    x: np.ndarray
    y: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray

    @property
    def num_steps(self) -> int:
        return int(self.time.shape[0])

    @property
    def is_contiguous(self) -> bool:
        """True when the time steps have no gaps."""
        return bool(np.all(np.diff(self.time) == 1))


@dataclasses.dataclass(frozen=True)
class Recording:
    """One CommonRoad scenario file.

    - `benchmark_id`: e.g. `USA_US101-3_1_T-1`; `map_id`: e.g. `US101-3` (files sharing a
      map id share road geometry); `location`: e.g. `US101` or `Lanker`.
    - `dt`: time step size (s).
    - `lanelets`: id -> Lanelet; `vehicles`: id -> Track (recorded dynamic obstacles).
    """

    path: Path
    benchmark_id: str
    map_id: str
    location: str
    dt: float
    lanelets: dict[int, Lanelet]
    vehicles: dict[int, Track]


_BENCHMARK_RE = re.compile(r"^(?P<country>[A-Z]{2,3})_(?P<map>[A-Za-z0-9]+-\d+)_")


def map_id_of(name: str) -> str:
    """Map id of a benchmark id or file name: `USA_US101-3_1_T-1.xml` -> `US101-3`.

    Falls back to the name without its scene suffix when the pattern does not match.
    """
    stem = Path(name).name.removesuffix(".xml")
    match = _BENCHMARK_RE.match(stem)
    if match:
        return match.group("map")
    parts = stem.split("_")
    return parts[1] if len(parts) > 1 else stem


def location_of(name: str) -> str:
    """Location of a benchmark id or file name: `USA_US101-3_1_T-1` -> `US101`."""
    return map_id_of(name).rsplit("-", 1)[0]


def _derivative(values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """d values / d t by central differences (one-sided at the ends); zeros for one sample."""
    if len(values) < 2:
        return np.zeros_like(values)
    return np.gradient(values, times)


def centerline_from_bounds(left: np.ndarray, right: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Lane centerline `(C, 2)` from its bounds `(N, 2)`, `(M, 2)` (m).

    Both bounds are resampled at the same normalised arc-length fractions (about one point
    every `spacing` m along the longer bound, at least the bounds' own vertex count) and
    averaged pointwise.
    """
    length = max(arc_length(left)[-1], arc_length(right)[-1])
    num = max(len(left), len(right), int(math.ceil(length / spacing)) + 1, 2)
    fractions = np.linspace(0.0, 1.0, num)
    center = 0.5 * (at_fractions(left, fractions) + at_fractions(right, fractions))
    return dedupe(center)


_STATE_FIELDS = ("x", "y", "orientation", "velocity", "acceleration", "time")


class _Reader:
    """Parses one file; every lookup names the file and element on failure."""

    def __init__(self, path: Path, dt: float = 0.1):
        self.path = path
        self.dt = dt
        self.speed_limits: dict[int, float] = {}  # sign id -> m/s, read before the lanelets

    def fail(self, where: str, what: str) -> CommonRoadError:
        return CommonRoadError(f"{self.path}: {where}: {what}")

    def child(self, elem: ET.Element, tag: str, where: str) -> ET.Element:
        found = elem.find(tag)
        if found is None:
            raise self.fail(where, f"missing required element <{tag}>")
        return found

    def number(self, elem: ET.Element, tag: str, where: str, limit: str | None = None) -> float:
        """The finite number in `<tag>` (`|value| <= LIMITS[limit]` when given)."""
        found = elem.find(tag)
        if found is None:
            raise self.fail(where, f"missing required element <{tag}>")
        text = (found.text or "").strip()
        try:
            value = float(text)
        except ValueError:
            raise self.fail(where, f"<{tag}> is not a number: {text[:40]!r}") from None
        if not math.isfinite(value):
            raise self.fail(where, f"<{tag}> is not finite: {text[:40]!r}")
        if limit is not None and abs(value) > LIMITS[limit]:
            raise self.fail(where, f"<{tag}> is out of range (|value| <= {LIMITS[limit]:g}): "
                                   f"{text[:40]!r}")
        return value

    def integer_attr(self, elem: ET.Element, attr: str, where: str) -> int:
        text = elem.get(attr)
        try:
            value = int(text)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise self.fail(
                where, f"<{elem.tag}> has no integer {attr} attribute: {str(text)[:40]!r}"
            ) from None
        if abs(value) > LIMITS["id"]:
            raise self.fail(where, f"<{elem.tag}> {attr} is out of range: {text[:40]!r}")
        return value

    def ref(self, elem: ET.Element, where: str) -> int:
        return self.integer_attr(elem, "ref", where)

    def elem_id(self, elem: ET.Element, where: str) -> int:
        return self.integer_attr(elem, "id", where)

    def polyline(self, bound: ET.Element, where: str) -> np.ndarray:
        points = bound.findall("point")
        if len(points) < 2:
            raise self.fail(where, f"<{bound.tag}> needs at least 2 <point> elements")
        xy = np.empty((len(points), 2), np.float64)
        for i, p in enumerate(points):
            xy[i, 0] = self.number(p, "x", f"{where} <{bound.tag}> point {i}", "x")
            xy[i, 1] = self.number(p, "y", f"{where} <{bound.tag}> point {i}", "y")
        return xy

    def lanelet(self, elem: ET.Element) -> Lanelet:
        lid = self.elem_id(elem, "<lanelet>")
        where = f"<lanelet id={lid}>"
        left = dedupe(self.polyline(self.child(elem, "leftBound", where), where))
        right = dedupe(self.polyline(self.child(elem, "rightBound", where), where))
        if len(left) < 2 or len(right) < 2:
            raise self.fail(where, "a bound has zero length")
        adj = {}
        for side in ("adjacentLeft", "adjacentRight"):
            a = elem.find(side)
            if a is None:
                adj[side] = (None, False)
            else:
                direction = a.get("drivingDir", "same")
                if direction not in ("same", "opposite"):
                    what = f"<{side}> drivingDir must be same/opposite: {direction!r}"
                    raise self.fail(where, what)
                adj[side] = (self.ref(a, where), direction == "same")
        refs = [self.ref(e, where) for e in elem.findall("trafficSignRef")]
        return Lanelet(
            id=lid,
            left=left,
            right=right,
            centerline=centerline_from_bounds(left, right),
            predecessors=tuple(self.ref(e, where) for e in elem.findall("predecessor")),
            successors=tuple(self.ref(e, where) for e in elem.findall("successor")),
            adjacent_left=adj["adjacentLeft"][0],
            adjacent_left_same_dir=adj["adjacentLeft"][1],
            adjacent_right=adj["adjacentRight"][0],
            adjacent_right_same_dir=adj["adjacentRight"][1],
            speed_limit=min(
                (self.speed_limits[r] for r in refs if r in self.speed_limits), default=0.0
            ),
        )

    def state(self, elem: ET.Element, where: str) -> tuple[float, ...]:
        # Fast path (one pass over the children, plain-tag lookups): every field present and
        # a finite number; acceleration may be absent. Anything else takes the checked path.
        texts: dict[str, str | None] = {"acceleration": "nan"}
        for child in elem:
            tag = child.tag
            if tag == "position":
                point = child.find("point")
                if point is None:
                    return self.state_checked(elem, where)
                texts["x"], texts["y"] = point.findtext("x"), point.findtext("y")
            else:
                texts[tag] = child.findtext("exact")
        try:
            values = [float(texts[k]) for k in _STATE_FIELDS]  # type: ignore[arg-type]
        except (KeyError, TypeError, ValueError):
            return self.state_checked(elem, where)
        x, y, theta, v, a, t = values
        if not (  # nan / inf / out of range anywhere: the checked path names the field
            abs(x) <= LIMITS["x"] and abs(y) <= LIMITS["y"]
            and abs(theta) <= LIMITS["orientation"] and abs(v) <= LIMITS["velocity"]
            and (math.isnan(a) or abs(a) <= LIMITS["acceleration"])
            and 0 <= t <= LIMITS["time"]
        ):
            return self.state_checked(elem, where)
        if t != int(t):
            raise self.fail(f"{where} <time>", f"time step must be an integer, got {t}")
        return tuple(values)

    def state_checked(self, elem: ET.Element, where: str) -> tuple[float, ...]:
        """Element-by-element parse of a state, raising a precise error."""
        point = self.child(self.child(elem, "position", where), "point", f"{where} <position>")
        x = self.number(point, "x", f"{where} <position>", "x")
        y = self.number(point, "y", f"{where} <position>", "y")
        values = [x, y]
        for tag in ("orientation", "velocity", "acceleration", "time"):
            sub = elem.find(tag)
            if sub is None and tag == "acceleration":
                values.append(math.nan)  # optional in CommonRoad; derived from velocity later
                continue
            if sub is None:
                raise self.fail(where, f"missing required element <{tag}>")
            values.append(self.number(sub, "exact", f"{where} <{tag}>", tag))
        t = values[-1]
        if t != int(t):
            raise self.fail(f"{where} <time>", f"time step must be an integer, got {t}")
        if t < 0:
            raise self.fail(f"{where} <time>", f"time step must be >= 0, got {t:g}")
        return tuple(values)

    def obstacle(self, elem: ET.Element) -> Track:
        oid = self.elem_id(elem, "<dynamicObstacle>")
        where = f"<dynamicObstacle id={oid}>"
        kind = (self.child(elem, "type", where).text or "").strip()
        rect = self.child(self.child(elem, "shape", where), "rectangle", f"{where} <shape>")
        length = self.number(rect, "length", f"{where} <rectangle>", "length")
        width = self.number(rect, "width", f"{where} <rectangle>", "width")
        if length < MIN_SIZE or width < MIN_SIZE:  # (a subnormal size is 0 in float32)
            raise self.fail(f"{where} <rectangle>",
                            f"length and width must be at least {MIN_SIZE} m: {length}, {width}")
        rows = [self.state(self.child(elem, "initialState", where), f"{where} <initialState>")]
        traj = elem.find("trajectory")
        if traj is not None:
            for i, s in enumerate(traj.findall("state")):
                rows.append(self.state(s, f"{where} <trajectory> state {i}"))
        arr = np.asarray(rows, np.float64)
        time = arr[:, 5].astype(np.int64)
        if np.any(np.diff(time) <= 0):
            raise self.fail(f"{where} <trajectory>", "time steps are not strictly increasing")
        missing = np.isnan(arr[:, 4])
        if np.all(missing):
            arr[:, 4] = _derivative(arr[:, 3], time * self.dt)
        elif np.any(missing):
            i = int(np.argmax(missing))
            state = "<initialState>" if i == 0 else f"<trajectory> state {i - 1}"
            raise self.fail(f"{where} {state}", "missing <acceleration> (others have one)")
        return Track(
            id=oid,
            type=kind,
            length=length,
            width=width,
            time=time,
            x=arr[:, 0],
            y=arr[:, 1],
            orientation=arr[:, 2],
            velocity=arr[:, 3],
            acceleration=arr[:, 4],
        )


def _truncation_error(path: Path, err: ET.ParseError) -> CommonRoadError:
    """Name the innermost element left open when the parser failed."""
    stack: list[str] = []
    try:
        for event, elem in ET.iterparse(path, events=("start", "end")):
            if event == "start":
                ident = elem.get("id")
                stack.append(f"<{elem.tag} id={ident}>" if ident else f"<{elem.tag}>")
            else:
                stack.pop()
    except ET.ParseError:
        pass
    line, col = getattr(err, "position", (0, 0))
    inside = " inside " + " > ".join(stack[-3:]) if stack else ""
    return CommonRoadError(
        f"{path}: malformed or truncated XML at line {line}, column {col}{inside}: {err}"
    )


SPEED_LIMIT_SIGNS = ("R2-1", "274")  # US MUTCD R2-1 and German 274: value in m/s


def _speed_limit_signs(root: ET.Element) -> dict[int, float]:
    """Sign id -> speed limit (m/s) of every `<trafficSign>` with a speed-limit element
    whose `<additionalValue>` is a positive finite number (others are ignored: signs are
    optional for planning)."""
    out: dict[int, float] = {}
    for sign in root.findall("trafficSign"):
        for element in sign.findall("trafficSignElement"):
            kind = (element.findtext("trafficSignID") or "").strip()
            try:
                value = float(element.findtext("additionalValue") or "nan")
                sid = int(sign.get("id", ""))
            except ValueError:
                continue
            if kind in SPEED_LIMIT_SIGNS and math.isfinite(value) and value > 0:
                out[sid] = min(value, out.get(sid, math.inf))
    return out


def skip_file(path: str | Path, err: BaseException) -> dict[str, str]:
    """Report a file a folder loader leaves out: one `warning: skipping PATH: REASON` line
    on stderr; returns the record `{"file": NAME, "error": REASON}` (REASON without the
    leading `PATH: ` of a `CommonRoadError` message)."""
    from flowplan_jax.cli import warn

    path = Path(path)
    text = " ".join(str(err).split())
    for prefix in (f"{path}: ", f"{path.name}: "):
        text = text.removeprefix(prefix)
    text = text or type(err).__name__
    warn(f"skipping {path}: {text}")
    return {"file": path.name, "error": text}


_Item = TypeVar("_Item", Lanelet, Track)


def _by_id(
    reader: _Reader, root: ET.Element, tag: str, parse: Callable[[ET.Element], _Item], what: str
) -> dict[int, _Item]:
    """id -> parsed element for every `<tag>` child of `root`; a repeated id is an error."""
    items: dict[int, _Item] = {}
    for elem in root.findall(tag):
        item = parse(elem)
        if item.id in items:
            raise reader.fail(f"<{tag} id={item.id}>", f"duplicate {what} id")
        items[item.id] = item
    return items


def read_recording(path: str | Path) -> Recording:
    """Parse one CommonRoad 2020a XML file into a `Recording`.

    Every `<lanelet>` and `<dynamicObstacle>` is read; traffic lights, signs,
    intersections and the planning problem are ignored. Raises `CommonRoadError` naming the
    file and element for truncated XML, a missing required element (bounds, position,
    orientation, velocity, acceleration, time, shape) or a non-numeric value.
    """
    path = Path(path)
    if not path.is_file():
        raise CommonRoadError(f"{path}: no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise _truncation_error(path, err) from None
    reader = _Reader(path)
    if root.tag != "commonRoad":
        raise reader.fail(f"<{root.tag}>", "root element must be <commonRoad>")
    dt_text = root.get("timeStepSize")
    try:
        dt = float(dt_text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise reader.fail("<commonRoad>", f"timeStepSize is not a number: {dt_text!r}") from None
    if not (0 < dt <= LIMITS["timeStepSize"]):
        raise reader.fail("<commonRoad>", f"timeStepSize must be positive: {dt_text!r}")
    reader.dt = dt
    reader.speed_limits = _speed_limit_signs(root)
    benchmark_id = root.get("benchmarkID") or path.stem
    lanelets = _by_id(reader, root, "lanelet", reader.lanelet, "lanelet")
    if not lanelets:
        raise reader.fail("<commonRoad>", "missing required element <lanelet>")
    vehicles = _by_id(reader, root, "dynamicObstacle", reader.obstacle, "obstacle")
    return Recording(
        path=path,
        benchmark_id=benchmark_id,
        map_id=map_id_of(benchmark_id),
        location=location_of(benchmark_id),
        dt=dt,
        lanelets=lanelets,
        vehicles=vehicles,
    )
