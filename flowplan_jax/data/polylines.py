"""Host-side (numpy, float64) polyline and frame utilities for building scenes from maps.

The jnp counterparts used under jit live in `flowplan_jax.geometry`; these are the
host versions for map matching and route assembly, where polylines have ragged lengths.
Polylines are `(N, 2)` arrays of points (m) in driving order.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "arc_length",
    "at_fractions",
    "crop",
    "dedupe",
    "dense",
    "frame_points",
    "project",
    "to_frame",
    "wrap_angle",
]


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi) (rad)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length `(N,)` (m) of a polyline `(N, 2)`, starting at 0."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def dedupe(points: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The polyline without consecutive points closer than `tol` (m)."""
    if len(points) < 2:
        return points
    keep = np.concatenate([[True], np.hypot(*np.diff(points, axis=0).T) > tol])
    return points[keep]


def at_fractions(points: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Points `(F, 2)` at the given fractions of the total arc length (clipped to [0, 1])."""
    s = arc_length(points)
    target = np.clip(fractions, 0.0, 1.0) * s[-1]
    return np.stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])], -1)


def dense(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    """The polyline resampled uniformly at about `step` m (at least its own vertex count)."""
    num = max(len(points), int(math.ceil(arc_length(points)[-1] / step)) + 1, 2)
    return at_fractions(points, np.linspace(0.0, 1.0, num))


def project(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point on a polyline `(S+1, 2)` for points `(N, 2)` (segments clamped).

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
    s_cum = arc_length(line)
    s = s_cum[j] + u[rows, j] * np.sqrt(seg_len2[j])
    heading = np.arctan2(ab[j, 1], ab[j, 0])
    return np.sqrt(dist2[rows, j]), s, heading


def crop(points: np.ndarray, start: float, end: float) -> np.ndarray:
    """The part of a polyline between arc lengths `start` and `end` (clamped to it)."""
    s = arc_length(points)
    start, end = max(start, 0.0), min(end, s[-1])
    inner = (s > start) & (s < end)
    ends = np.stack(
        [
            [np.interp(start, s, points[:, 0]), np.interp(start, s, points[:, 1])],
            [np.interp(end, s, points[:, 0]), np.interp(end, s, points[:, 1])],
        ]
    )
    return dedupe(np.concatenate([ends[:1], points[inner], ends[1:]]))


def to_frame(
    x: np.ndarray, y: np.ndarray, origin: tuple[float, float], theta0: float
) -> tuple[np.ndarray, np.ndarray]:
    """Map coordinates -> the frame with origin `origin` (m) and +x along `theta0` (rad)."""
    dx, dy = np.asarray(x) - origin[0], np.asarray(y) - origin[1]
    c, s = math.cos(theta0), math.sin(theta0)
    return c * dx + s * dy, -s * dx + c * dy


def frame_points(points: np.ndarray, origin: np.ndarray, theta0: float) -> np.ndarray:
    """`to_frame` of points `(..., 2)` (m), float64, returned stacked `(..., 2)`."""
    pts = np.asarray(points, np.float64)
    x, y = to_frame(pts[..., 0], pts[..., 1], (float(origin[0]), float(origin[1])), theta0)
    return np.stack([x, y], -1)
