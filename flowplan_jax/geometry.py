"""Planar geometry: polylines, Frenet projection, oriented boxes, rigid frames.

Conventions: SI units (m, rad), angles counter-clockwise from +x. A centerline is a
`(P, 2)` array of points ordered along the driving direction plus a `(P,)` bool mask
whose valid entries form a prefix (padding holds zeros). The Frenet coordinates of a
point are `s`, the arc length of its closest point on the polyline (segments, not just
vertices), and `d`, the signed lateral offset, positive to the LEFT of the driving
direction.

`remove_duplicate_points` and `resample_polyline` are host-side numpy (data preparation);
everything else is pure `jax.numpy`, jit/vmap friendly, finite for finite input and
differentiable where the planner cost uses it (sqrt and division are guarded at zero).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

_EPS = 1e-12  # m^2, guard for squared lengths
_BIG = 1e9  # "infinite" segment parameter for extrapolation beyond the polyline ends


# ----------------------------------------------------------------------------- helpers


def safe_norm(v: jnp.ndarray, axis: int = -1, eps: float = _EPS) -> jnp.ndarray:
    """Euclidean norm over `axis` with a finite (zero) gradient at the origin."""
    sq = jnp.sum(v * v, axis=axis)
    ok = sq > eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def compute_once(*arrays: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
    """Return `arrays` (same shape; float32 or int32) unchanged, but computed once into
    memory (a fusion boundary); derivatives pass through unchanged.

    XLA fuses producers into every consumer and re-evaluates them per output element:
    cos/sin feeding a broadcast, or a tree of minima feeding several gathers, are then
    recomputed many times (a 2-6x slowdown on CPU in this package's hot loops). XLA:CPU
    strips `lax.optimization_barrier` before fusion, but a reduction is always a fusion
    root, so a sum over a stacked zero slice materialises the values (exactly: x + 0 = x).
    The sum runs on the int32 bit patterns: XLA:CPU hands float reductions to its YNNPACK
    library kernels, which took 3-10x longer for these (the cost at N = 16: 0.28 -> 0.21 ms).
    """
    kinds = [jnp.asarray(a).dtype for a in arrays]
    if any(k not in (jnp.float32, jnp.int32) for k in kinds):
        raise TypeError(f"compute_once: expected float32 or int32 arrays, got {kinds}")
    return _materialise(*arrays)


@jax.custom_jvp
def _materialise(*arrays: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
    kinds = [a.dtype for a in arrays]
    bits = [jax.lax.bitcast_convert_type(a, jnp.int32) if k == jnp.float32 else a
            for a, k in zip(arrays, kinds, strict=True)]
    # The arrays on a new major axis (each result a contiguous block), the zero slice on a
    # new minor axis: that reduction is ~2x cheaper on XLA:CPU than one over a major axis.
    stacked = jnp.stack(bits, axis=0)
    stacked = jnp.sum(jnp.stack([stacked, jnp.zeros_like(stacked)], axis=-1), axis=-1)
    return tuple(
        jax.lax.bitcast_convert_type(stacked[i], jnp.float32) if k == jnp.float32
        else stacked[i] for i, k in enumerate(kinds)
    )


@_materialise.defjvp
def _materialise_jvp(primals, tangents):
    return _materialise(*primals), tuple(tangents)


def stable_partition(first: jnp.ndarray) -> jnp.ndarray:
    """The permutation `(n,)` int32 that lists the indices where `first` `(n,)` bool is
    True, then the others, each in their original order: `jnp.argsort(~first,
    stable=True)` from two prefix sums and a scatter (XLA:CPU's sort costs ~5-20 us even
    for n = 64, a cost every lane projection paid)."""
    first = jnp.asarray(first, bool)
    # Inclusive prefix sums as a log-depth scan of element-wise adds.
    before = jax.lax.associative_scan(jnp.add, first.astype(jnp.int32))
    count = before[-1]
    idx = jnp.arange(first.shape[0], dtype=jnp.int32)
    pos = jnp.where(first, before - 1, count + idx - before)
    return jnp.zeros_like(idx).at[pos].set(idx, unique_indices=True)


# Cody-Waite split of pi / 2 (the first two parts exact in float32, Cephes' sinf/cosf) and
# the minimax polynomials of sin and cos on [-pi/4, pi/4].
_PIO2 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_SIN_POLY = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS_POLY = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)


def safe_sinc(u: jnp.ndarray) -> jnp.ndarray:
    """`sin(pi u) / (pi u)` (1 at 0), like `jnp.sinc`, with a derivative that is right near 0.

    `jnp.sinc`'s float32 derivative is exact only at u = 0: near it the quotient rule's
    cancellation gives -inf at u = 1e-21 (and NaN through a rollout), about 8e4 at 7.5e-16
    and 2 % off at 1e-3, where the true value is about -pi^2 u / 3. Below |u| = 0.05 this
    takes the Taylor series 1 - x / 6 + x^2 / 120 - x^3 / 5040 in x = (pi u)^2 (next term
    (pi u)^8 / 362880 < 1e-12); the division runs on a placeholder there (double where), so
    both branches stay finite.
    """
    u = jnp.asarray(u)
    small = jnp.abs(u) < 0.05
    safe = jnp.where(small, 1.0, u)
    x = (jnp.pi * u) ** 2
    series = 1.0 - x / 6.0 * (1.0 - x / 20.0 * (1.0 - x / 42.0))
    return jnp.where(small, series, jnp.sin(jnp.pi * safe) / (jnp.pi * safe))


def sincos(angle: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """`(sin(angle), cos(angle))` (float32) from one shared range reduction.

    The angle (rad) is reduced to `r` in [-pi/4, pi/4] by the nearest multiple k of pi/2
    (three-part Cody-Waite), both polynomials are evaluated on r and swapped / negated by
    k mod 4. Within 1e-7 of float64 sin / cos (of the float32 input) for |angle| <= 1e4
    rad (headings are unwrapped angles of a few turns at most; `jnp.sin` is within 3e-8).
    Differentiable: the quadrant is piecewise constant and the polynomials' derivatives
    match cos / -sin to 3e-7.
    """
    x = jnp.asarray(angle, jnp.float32)
    k = jax.lax.stop_gradient(jnp.round(x * (2.0 / math.pi)))
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    r2 = r * r
    s = r + r * r2 * ((_SIN_POLY[0] * r2 + _SIN_POLY[1]) * r2 + _SIN_POLY[2])
    c = 1.0 - 0.5 * r2 + r2 * r2 * ((_COS_POLY[0] * r2 + _COS_POLY[1]) * r2 + _COS_POLY[2])
    q = k.astype(jnp.int32) & 3
    sin = jnp.where((q & 1) == 0, s, c)
    cos = jnp.where((q & 1) == 0, c, s)
    return jnp.where(q >= 2, -sin, sin), jnp.where((q == 1) | (q == 2), -cos, cos)


def wrap_angle(angle: jnp.ndarray) -> jnp.ndarray:
    """Wrap angles (rad) to [-pi, pi].

    `arctan2(sin a, cos a)`: a small angle keeps its relative precision (about one float32
    ulp), where `(a + pi) % 2 pi - pi` would round it to the spacing of pi (2.4e-7 rad),
    enough to move the Gauss-Newton solve of `dynamics.invert_bicycle` (its heading
    residuals are wrapped). The derivative is 1 everywhere.
    """
    angle = jnp.asarray(angle)
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def _cross(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """z-component of the 2-D cross product, `a x b`, over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


# ------------------------------------------------------------------- host-side polylines


def _as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: non-finite coordinates")
    return arr


def remove_duplicate_points(points: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Drop repeated points (zero-length segments) from a polyline (host numpy).

    Args:
      points: `(N, 2)` polyline (m).
      tol: a point closer than `tol` (m) to the last kept point is dropped.

    Returns:
      `(M, 2)` float64 polyline, M <= N, consecutive points more than `tol` apart
      (the first point is always kept).
    """
    arr = _as_points(points)
    if arr.shape[0] == 0:
        return arr
    keep = [0]
    last = arr[0]
    for i in range(1, arr.shape[0]):
        if np.hypot(*(arr[i] - last)) > tol:
            keep.append(i)
            last = arr[i]
    return arr[keep]


def resample_polyline(
    points: np.ndarray, num_points: int, spacing: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline at uniform arc length (host numpy).

    Duplicates are removed first. Without `spacing`, `num_points` points span the whole
    length (first and last point kept). With `spacing` (m), points lie `spacing` apart
    from the first point, as many as fit (at most `num_points`); the remaining rows are
    zeros with mask False. A polyline shorter than one `spacing` yields its two end
    points (a centerline always has at least 2 valid points).

    Args:
      points: `(N, 2)` polyline (m), ordered along the driving direction.
      num_points: P >= 2, the output length.
      spacing: optional point spacing (m), > 0.

    Returns:
      `(P, 2)` float32 points and `(P,)` bool mask (valid points first).

    Raises:
      ValueError: bad shape, non-finite input, fewer than 2 distinct points,
        `num_points < 2` or `spacing <= 0`.
    """
    if num_points < 2:
        raise ValueError(f"resample_polyline: num_points must be >= 2, got {num_points}")
    if spacing is not None and not (spacing > 0 and math.isfinite(spacing)):
        raise ValueError(f"resample_polyline: spacing must be positive, got {spacing}")
    pts = remove_duplicate_points(points)
    if pts.shape[0] < 2:
        raise ValueError(
            f"resample_polyline: need at least 2 distinct points, got {pts.shape[0]} "
            f"(from {np.shape(points)[0]} input points)"
        )
    seg = np.hypot(*(np.diff(pts, axis=0).T))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if spacing is None:
        s = np.linspace(0.0, total, num_points)
    else:
        n = min(num_points, int(np.floor(total / spacing + 1e-9)) + 1)
        s = np.arange(n) * spacing if n >= 2 else np.array([0.0, total])
    out = np.zeros((num_points, 2), np.float32)
    out[: len(s), 0] = np.interp(s, cum, pts[:, 0])
    out[: len(s), 1] = np.interp(s, cum, pts[:, 1])
    mask = np.zeros((num_points,), bool)
    mask[: len(s)] = True
    return out, mask


# ------------------------------------------------------------------------ jnp polylines


def arc_length(points: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Cumulative arc length of a masked polyline.

    Args:
      points: `(P, 2)` (m); mask: `(P,)` bool, valid prefix.

    Returns:
      `(P,)` arc length (m) at each point, 0 at the first, constant past the last valid.
    """
    seg_valid = mask[1:] & mask[:-1]
    seg = safe_norm(points[1:] - points[:-1]) * seg_valid
    return jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])


class _Segments:
    """Per-segment table of a centerline (S = P - 1 segments), built once per call."""

    def __init__(self, centerline: jnp.ndarray, mask: jnp.ndarray):
        centerline = jnp.asarray(centerline, jnp.float32)
        mask = jnp.asarray(mask, bool)
        if centerline.ndim != 2 or centerline.shape[-1] != 2:
            raise ValueError(f"centerline: expected shape (P, 2), got {centerline.shape}")
        if mask.shape != centerline.shape[:1]:
            raise ValueError(
                f"centerline_mask: expected shape {centerline.shape[:1]}, got {mask.shape}"
            )
        if centerline.shape[0] < 2:
            raise ValueError(f"centerline: need P >= 2 points, got {centerline.shape}")
        # Drop repeated points (zero-length segments) by moving them behind the valid
        # prefix, so every valid segment has a positive length.
        step = safe_norm(centerline[1:] - centerline[:-1])
        keep = mask & jnp.concatenate([jnp.ones((1,), bool), step > 1e-6])
        order = stable_partition(keep)
        centerline = centerline[order]
        mask = keep[order]
        self.points = centerline
        self.mask = mask
        self.num_valid = jnp.maximum(jnp.sum(mask.astype(jnp.int32)), 2)
        self.last = self.num_valid - 2  # index of the last valid segment
        a = centerline[:-1]
        e = centerline[1:] - a
        length = safe_norm(e)
        self.a = a  # (S, 2) segment starts
        self.e = e  # (S, 2) segment vectors
        self.length = length  # (S,)
        self.e_hat = e / jnp.maximum(length, 1e-6)[:, None]  # (S, 2) unit directions
        self.cum = arc_length(centerline, mask)  # (P,)

    def vertex_window(self) -> jnp.ndarray:
        """`(P, 8)`: row j holds vertices j, j + 1 and j + 2 with the arc lengths of the
        first two (x_j, y_j, s_j, x_j+1, y_j+1, s_j+1, x_j+2, y_j+2; past the array's end
        its last point repeats): segments j and j + 1 from one gather of 8 floats, their
        vectors and lengths recomputed from it. XLA:CPU gathers cost per element gathered:
        projecting 1024 x 21 points onto 3 lanes took 1.2-1.3x less time this way than with
        two gathered rows of a 9-float segment table."""
        pts, cum = self.points, self.cum
        ahead = lambda v, k: jnp.concatenate([v[k:], jnp.repeat(v[-1:], k, 0)], 0)  # noqa: E731
        x, y = pts[:, 0], pts[:, 1]
        return jnp.stack([x, y, cum, ahead(x, 1), ahead(y, 1), ahead(cum, 1), ahead(x, 2),
                          ahead(y, 2)], axis=-1)


class CenterlineLookup:
    """`project_to_centerline` and `frenet_to_cartesian` on one masked centerline, with its
    segment table and heading knots built once: for controllers that query the same line
    at every step of a `lax.scan` (built outside the scan, the tables are loop constants
    instead of being rebuilt, partition and cumsums included, on every step).

    `CenterlineLookup(c, m).project(p)` equals `project_to_centerline(p, c, m)` and
    `.to_cartesian(s, d)` equals `frenet_to_cartesian(s, d, c, m)` (they are the same code).
    """

    def __init__(self, centerline: jnp.ndarray, mask: jnp.ndarray):
        self.segments = _Segments(centerline, mask)
        self.mid, self.theta = _heading_knots(self.segments)

    def project(self, points: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Frenet `(s, d)` `(...)` of points `(..., 2)` (m); see `project_to_centerline`."""
        return _project(self.segments, points)

    def to_cartesian(
        self, s: jnp.ndarray, d: jnp.ndarray
    ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """xy `(..., 2)`, heading and curvature `(...)` at `(s, d)`; see
        `frenet_to_cartesian`."""
        return _to_cartesian(self.segments, self.mid, self.theta, s, d)


def project_to_centerline(
    points: jnp.ndarray, centerline: jnp.ndarray, mask: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Frenet coordinates `(s, d)` of points relative to a masked centerline.

    Algorithm (O(M * P) with a cheap inner loop, then O(M) refinement): the nearest
    valid vertex `i` is found from squared distances `|c_j|^2 - 2 p . c_j` (one fused
    multiply-add pass plus an argmin); the point is then projected exactly onto the two
    segments adjacent to `i` and the closer foot wins. For a polyline whose segments are
    short compared with its radius of curvature (e.g. `resample_polyline` output) this
    equals the exact closest point on the polyline. The first and last valid segments
    are extended to infinity, so a point before the start gets `s < 0` and one past the
    end `s > length` (progress stays monotone); padded points are never selected and
    repeated points (zero-length segments) are dropped inside (fixed shapes kept).

    `d = cross(e_hat, p - a)` when the foot lies inside the segment (a linear function
    with exact gradients); when the closest point is a vertex (outside of a bend),
    `d = sign * |p - vertex|` (continuous, gradient guarded at the vertex).

    Args:
      points: `(..., 2)` query points (m).
      centerline: `(P, 2)` (m); mask: `(P,)` bool, valid prefix, >= 2 valid points.

    Returns:
      s: `(...)` arc length (m) of the closest point; d: `(...)` signed lateral offset (m),
      positive to the left of the driving direction.
    """
    return CenterlineLookup(centerline, mask).project(points)


def _project(seg: _Segments, points: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """`project_to_centerline` on a prebuilt segment table."""
    points = jnp.asarray(points, jnp.float32)
    if points.shape[-1] != 2:
        raise ValueError(f"points: expected shape (..., 2), got {points.shape}")
    batch = points.shape[:-1]
    p = points.reshape(-1, 2)

    # Nearest valid vertex. argmin is slow on XLA:CPU, so the index is packed into the
    # low bits of the (non-negative, hence int-ordered) float32 squared distance and a
    # plain integer min is taken. This quantises distances to ~2^-(23-bits) relative,
    # enough to pick a nearest vertex (the exact projection follows).
    num_pts = seg.points.shape[0]
    bits = max(1, (num_pts - 1).bit_length())
    c = jnp.where(seg.mask[:, None], seg.points, 1e15)  # padding is never nearest
    # (P, M) layout, reduced by a tree of element-wise minima over row halves: XLA fuses
    # the whole tree into one vectorised loop (a `reduce` over P is ~3x slower on CPU).
    d2 = (c[:, :1] - p[None, :, 0]) ** 2 + (c[:, 1:] - p[None, :, 1]) ** 2  # (P, M)
    key = (jax.lax.bitcast_convert_type(d2, jnp.int32) & ~((1 << bits) - 1)) | jnp.arange(
        num_pts, dtype=jnp.int32
    )[:, None]
    while key.shape[0] > 1:  # static: log2(P) halvings
        half = (key.shape[0] + 1) // 2
        lo, hi = key[:half], key[half:]
        if hi.shape[0] < half:  # odd row count: carry the last row over
            hi = jnp.concatenate([hi, lo[-1:]], axis=0)
        key = jnp.minimum(lo, hi)
    (i,) = compute_once(key[0] & ((1 << bits) - 1))  # (M,) nearest vertex, one pass
    i = jax.lax.stop_gradient(i)

    # Segments i - 1 and i, clipped into the valid range: j0 = i - 1 (0 at the first
    # vertex, last - 1 at the final one, so the pair always holds the nearest vertex's
    # segments), j1 = j0 + 1 (dropped when it lies past the last valid segment).
    j0 = jnp.clip(i - 1, 0, jnp.maximum(seg.last - 1, 0))
    j1 = j0 + 1
    w = seg.vertex_window()[j0]  # (M, 8)
    s0, d0, q0 = _project_on_segment(p, j0, w[:, 0], w[:, 1], w[:, 2], w[:, 3], w[:, 4],
                                     seg.last)
    s1, d1, q1 = _project_on_segment(p, j1, w[:, 3], w[:, 4], w[:, 5], w[:, 6], w[:, 7],
                                     seg.last)
    take1 = (q1 < q0) & (j1 <= seg.last)
    s = jnp.where(take1, s1, s0)
    d = jnp.where(take1, d1, d0)
    return s.reshape(batch), d.reshape(batch)


def _project_on_segment(
    p: jnp.ndarray,
    j: jnp.ndarray,
    ax: jnp.ndarray,
    ay: jnp.ndarray,
    cum: jnp.ndarray,
    bx: jnp.ndarray,
    by: jnp.ndarray,
    last: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Project `p` `(M, 2)` onto segments `j` `(M,)` from `(ax, ay)` (arc length `cum`)
    to `(bx, by)`, each `(M,)` (m); the first segment extends backwards, the `last`
    forwards. Vector, length and direction as `_Segments` computes them.

    Returns s, d and the squared distance, each `(M,)`.
    """
    ex, ey = bx - ax, by - ay
    l2 = ex * ex + ey * ey
    ok_len = l2 > _EPS
    length = jnp.where(ok_len, jnp.sqrt(jnp.where(ok_len, l2, 1.0)), 0.0)  # safe_norm
    inv_l2 = 1.0 / jnp.maximum(l2, _EPS)
    inv_len = 1.0 / jnp.maximum(length, 1e-6)
    hx, hy = ex * inv_len, ey * inv_len
    wx = p[:, 0] - ax
    wy = p[:, 1] - ay
    t_raw = (wx * ex + wy * ey) * inv_l2
    lo = jnp.where(j == 0, -_BIG, 0.0)
    hi = jnp.where(j == last, _BIG, 1.0)
    t = jnp.clip(t_raw, lo, hi)
    rx = wx - t * ex  # foot -> point
    ry = wy - t * ey
    dist2 = rx * rx + ry * ry
    s = cum + t * length
    perp = (t_raw >= lo) & (t_raw <= hi)
    d_perp = hx * wy - hy * wx
    ok = dist2 > _EPS
    r_norm = jnp.where(ok, jnp.sqrt(jnp.where(ok, dist2, 1.0)), 0.0)
    d_vertex = jnp.sign(ex * wy - ey * wx) * r_norm
    d = jnp.where(perp, d_perp, d_vertex)
    return s, d, dist2


def frenet_to_cartesian(
    s: jnp.ndarray, d: jnp.ndarray, centerline: jnp.ndarray, mask: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Cartesian position of Frenet `(s, d)` and the centerline heading/curvature at `s`.

    Position: the point at arc length `s` on the polyline (the first/last segment extended
    beyond the ends) plus `d` along that segment's left normal, the exact inverse of
    `project_to_centerline` wherever the foot is inside a segment.

    Heading and curvature (smoothed, documented choice): each segment's heading is
    assigned to its midpoint arc length; `heading(s)` is the piecewise-linear
    interpolation of the unwrapped segment headings between midpoints (constant before
    the first and after the last midpoint), and `curvature(s) = dheading/ds`, piecewise
    constant `(theta_{j+1} - theta_j) / (m_{j+1} - m_j)` between midpoints and 0 outside.
    Repeated points (zero-length segments) are dropped first, as in the projection.

    Args:
      s: `(...)` arc length (m); d: `(...)` lateral offset (m), left positive.
      centerline: `(P, 2)` (m); mask: `(P,)` bool, valid prefix.

    Returns:
      xy `(..., 2)` (m), heading `(...)` (rad, unwrapped, continuous in s) and
      curvature `(...)` (1/m) of the centerline at `s`.
    """
    return CenterlineLookup(centerline, mask).to_cartesian(s, d)


def _heading_knots(seg: _Segments) -> tuple[jnp.ndarray, jnp.ndarray]:
    """`frenet_to_cartesian`'s heading interpolation knots: segment midpoint arc lengths
    `(S,)` (m, non-decreasing) and unwrapped segment headings `(S,)` (rad)."""
    num_seg = seg.a.shape[0]
    idx = jnp.arange(num_seg)
    cum_start = seg.cum[:-1]
    # Segment headings, degenerate/padded segments copy the last good one.
    good = (seg.length > 1e-6) & (idx <= seg.last)
    src = jax.lax.cummax(jnp.where(good, idx, 0), axis=0)
    e_src = seg.e[src]
    e_src = jnp.where(good[src][:, None], e_src, jnp.array([1.0, 0.0], jnp.float32))
    theta = jnp.arctan2(e_src[:, 1], e_src[:, 0])
    dtheta = wrap_angle(jnp.diff(theta))
    theta = jnp.concatenate([theta[:1], theta[0] + jnp.cumsum(dtheta)])
    # Midpoints, strictly increasing past the last valid segment (heading constant there).
    mid = cum_start + 0.5 * seg.length
    mid_last = mid[seg.last]
    mid = jnp.where(idx <= seg.last, mid, mid_last + (idx - seg.last).astype(jnp.float32))
    theta = jnp.where(idx <= seg.last, theta, theta[seg.last])
    mid = jax.lax.cummax(mid, axis=0)  # non-decreasing (jnp.interp guards equal knots)
    return mid, theta


def _to_cartesian(
    seg: _Segments, mid: jnp.ndarray, theta: jnp.ndarray, s: jnp.ndarray, d: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """`frenet_to_cartesian` on a prebuilt segment table and heading knots."""
    s = jnp.asarray(s, jnp.float32)
    d = jnp.broadcast_to(jnp.asarray(d, jnp.float32), s.shape)
    num_seg = seg.a.shape[0]
    cum_start = seg.cum[:-1]  # (S,)
    j = jnp.clip(jnp.searchsorted(cum_start, s, side="right") - 1, 0, seg.last)
    t_len = s - cum_start[j]
    pos = seg.a[j] + t_len[..., None] * seg.e_hat[j]
    normal = jnp.stack([-seg.e_hat[j][..., 1], seg.e_hat[j][..., 0]], axis=-1)
    xy = pos + d[..., None] * normal
    heading = jnp.interp(s, mid, theta)
    k = jnp.searchsorted(mid, s, side="right") - 1
    k_ok = (k >= 0) & (k < seg.last)
    kc = jnp.clip(k, 0, num_seg - 2)
    slope = (theta[kc + 1] - theta[kc]) / jnp.maximum(mid[kc + 1] - mid[kc], 1e-6)
    curvature = jnp.where(k_ok, slope, 0.0)
    return xy, heading, curvature


# ---------------------------------------------------------------------- oriented boxes


def _broadcast_boxes(
    center: jnp.ndarray, heading: jnp.ndarray, length: jnp.ndarray, width: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Explicitly broadcast box parameters to one batch shape (rank-promotion safe)."""
    center = jnp.asarray(center, jnp.float32)
    heading, length, width = (jnp.asarray(v, jnp.float32) for v in (heading, length, width))
    if center.shape[-1:] != (2,):
        raise ValueError(f"center: expected shape (..., 2), got {center.shape}")
    batch = jnp.broadcast_shapes(center.shape[:-1], heading.shape, length.shape, width.shape)
    return (
        jnp.broadcast_to(center, batch + (2,)),
        jnp.broadcast_to(heading, batch),
        jnp.broadcast_to(length, batch),
        jnp.broadcast_to(width, batch),
    )


def box_corners(
    center: jnp.ndarray, heading: jnp.ndarray, length: jnp.ndarray, width: jnp.ndarray
) -> jnp.ndarray:
    """Corners of oriented boxes, counter-clockwise from front-left.

    Args:
      center: `(..., 2)` (m); heading: `(...)` (rad); length, width: `(...)` (m)
        (broadcastable).

    Returns:
      `(..., 4, 2)`: front-left, rear-left, rear-right, front-right.
    """
    center, heading, length, width = _broadcast_boxes(center, heading, length, width)
    c, s = jnp.cos(heading), jnp.sin(heading)
    fwd = jnp.stack([c, s], axis=-1) * (0.5 * length)[..., None]
    left = jnp.stack([-s, c], axis=-1) * (0.5 * width)[..., None]
    return jnp.stack(
        [center + fwd + left, center - fwd + left, center - fwd - left, center + fwd - left],
        axis=-2,
    )


def boxes_overlap(
    corners_a: jnp.ndarray, corners_b: jnp.ndarray, tol: float = 1e-4
) -> jnp.ndarray:
    """Separating-axis test for two (batches of) rectangles.

    The candidate axes are the two edge directions of each box (normalised). The boxes
    are separated iff on some axis the projected intervals are apart by more than `tol`
    (m); touching boxes (gap <= `tol`, default 0.1 mm, above float32 round-off for
    coordinates within ~1 km) count as overlapping.

    Args:
      corners_a, corners_b: `(..., 4, 2)` (m), corners in order around each box (as from
        `box_corners`), broadcastable against each other.

    Returns:
      `(...)` bool, True where the boxes overlap or touch.
    """
    corners_a = jnp.asarray(corners_a)
    corners_b = jnp.asarray(corners_b)
    corners_a, corners_b = jnp.broadcast_arrays(corners_a, corners_b)

    def axes(c: jnp.ndarray) -> jnp.ndarray:
        edges = jnp.stack([c[..., 1, :] - c[..., 0, :], c[..., 2, :] - c[..., 1, :]], axis=-2)
        n = safe_norm(edges)[..., None]
        return jnp.where(n > 0, edges / jnp.maximum(n, 1e-12), 0.0)

    ax = jnp.concatenate([axes(corners_a), axes(corners_b)], axis=-2)  # (..., 4, 2)
    pa = jnp.einsum("...ki,...ji->...kj", ax, corners_a)  # (..., axis, corner)
    pb = jnp.einsum("...ki,...ji->...kj", ax, corners_b)
    separated = (pa.max(-1) < pb.min(-1) - tol) | (pb.max(-1) < pa.min(-1) - tol)
    return ~jnp.any(separated, axis=-1)


def box_circles(
    center: jnp.ndarray,
    heading: jnp.ndarray,
    length: jnp.ndarray,
    width: jnp.ndarray,
    num_circles: int = 3,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Equal circles covering an oriented box, centred on its longitudinal axis.

    The box is cut into `num_circles` equal slices along its length; each circle is the
    circumcircle of one slice: radius `sqrt((length / (2 C))^2 + (width / 2)^2)`, centres
    at `-length/2 + (i + 1/2) length / C` along the heading.

    Args:
      center: `(..., 2)` (m); heading, length, width: `(...)` (broadcastable).
      num_circles: C >= 1 (static).

    Returns:
      centers `(..., C, 2)` (m) and radius `(...)` (m).
    """
    if num_circles < 1:
        raise ValueError(f"box_circles: num_circles must be >= 1, got {num_circles}")
    center, heading, length, width = _broadcast_boxes(center, heading, length, width)
    frac = (jnp.arange(num_circles, dtype=jnp.float32) + 0.5) / num_circles - 0.5  # (C,)
    offset = length[..., None] * jnp.broadcast_to(frac, length.shape + frac.shape)  # (..., C)
    fwd = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)  # (..., 2)
    centers = center[..., None, :] + offset[..., None] * fwd[..., None, :]
    radius = jnp.sqrt((0.5 * length / num_circles) ** 2 + (0.5 * width) ** 2)
    return centers, radius


# -------------------------------------------------------------------------- rigid frames


def frame_xy(xy: jnp.ndarray, origin_xy: jnp.ndarray, origin_heading: jnp.ndarray) -> jnp.ndarray:
    """Points `(..., 2)` (m) in the frame at `origin_xy` `(2,)` with x along `origin_heading`:
    `R(-origin_heading) (xy - origin_xy)`."""
    xy = jnp.asarray(xy)
    c, s = jnp.cos(origin_heading), jnp.sin(origin_heading)
    dx = xy[..., 0] - origin_xy[..., 0]
    dy = xy[..., 1] - origin_xy[..., 1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def to_frame(
    xy: jnp.ndarray,
    heading: jnp.ndarray,
    origin_xy: jnp.ndarray,
    origin_heading: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Express poses in the frame at `origin_xy` with x-axis along `origin_heading`.

    `xy' = R(-origin_heading) (xy - origin_xy)`, `heading' = wrap(heading - origin_heading)`
    in [-pi, pi).

    Args:
      xy: `(..., 2)` (m); heading: `(...)` (rad); origin_xy: `(2,)`; origin_heading: `()`.

    Returns:
      xy `(..., 2)` and heading `(...)` in the new frame.
    """
    out = frame_xy(xy, origin_xy, origin_heading)
    return out, wrap_angle(jnp.asarray(heading) - origin_heading)


def project_to_lanes(
    points: jnp.ndarray, lanes: jnp.ndarray, masks: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """`project_to_centerline` of the same points onto L lanes, plus lane lengths/validity.

    Args:
      points: `(..., 2)` query points (m).
      lanes: `(L, P, 2)` reference lines (m); masks: `(L, P)` bool, a valid prefix per lane
        (fewer than 2 valid points = no such lane: its s, d are finite but meaningless).

    Returns:
      s, d: `(L, ...)` Frenet coordinates on each lane (end segments extended, as in
      `project_to_centerline`); length: `(L,)` arc length of each lane (m); valid: `(L,)`
      bool, the lane has at least 2 valid points.
    """
    lanes = jnp.asarray(lanes, jnp.float32)
    masks = jnp.asarray(masks, bool)
    if lanes.ndim != 3 or lanes.shape[-1] != 2 or masks.shape != lanes.shape[:2]:
        raise ValueError(
            f"project_to_lanes: expected lanes (L, P, 2) and masks (L, P), got "
            f"{lanes.shape} and {masks.shape}"
        )
    s, d = jax.vmap(project_to_centerline, in_axes=(None, 0, 0))(points, lanes, masks)
    length = jax.vmap(arc_length)(lanes, masks)[:, -1]
    valid = jnp.sum(masks.astype(jnp.int32), axis=-1) >= 2
    return s, d, length, valid
