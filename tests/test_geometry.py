"""Tests for flowplan_jax.geometry (hand-derived cases and float64 numpy references)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax import geometry as g


def _arc(radius: float, angle: float, num: int) -> np.ndarray:
    """Left-turning arc from the origin heading +x; centre of curvature at (0, radius)."""
    th = np.linspace(0.0, angle, num)
    return np.stack([radius * np.sin(th), radius - radius * np.cos(th)], -1).astype(np.float32)


def _np_project(points: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force float64 reference: closest point over all segments, ends extended."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    c = np.asarray(poly, np.float64)
    a, e = c[:-1], np.diff(c, axis=0)
    length = np.hypot(e[:, 0], e[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(length)])[:-1]
    w = p[:, None, :] - a[None]
    t = np.einsum("msi,si->ms", w, e) / (length**2)[None]
    lo = np.where(np.arange(len(a)) == 0, -np.inf, 0.0)
    hi = np.where(np.arange(len(a)) == len(a) - 1, np.inf, 1.0)
    t = np.clip(t, lo[None], hi[None])
    r = w - t[..., None] * e[None]
    dist = np.hypot(r[..., 0], r[..., 1])
    k = np.argmin(dist, axis=1)
    rows = np.arange(len(p))
    s = cum[k] + t[rows, k] * length[k]
    sign = np.sign(e[k, 0] * w[rows, k, 1] - e[k, 1] * w[rows, k, 0])
    return s, sign * dist[rows, k]


STRAIGHT = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]], np.float32)
STRAIGHT_MASK = np.ones(3, bool)
project = jax.jit(g.project_to_centerline)


# ------------------------------------------------------------------------- projection


def test_points_on_polyline_have_zero_offset_and_arc_length():
    poly = np.array([[0, 0], [3, 4], [6, 4], [6, 10]], np.float32)  # lengths 5, 3, 6
    mask = np.ones(4, bool)
    pts = np.array([[0, 0], [1.5, 2], [3, 4], [4.5, 4], [6, 4], [6, 7], [6, 10]], np.float32)
    s, d = project(pts, poly, mask)
    np.testing.assert_allclose(s, [0, 2.5, 5, 6.5, 8, 11, 14], atol=1e-5)
    np.testing.assert_allclose(d, 0.0, atol=1e-5)
    np.testing.assert_allclose(g.arc_length(poly, mask), [0, 5, 8, 14], atol=1e-5)


def test_sign_of_offset_left_positive():
    s, d = project(np.array([[5.0, 2.0], [5.0, -2.0]], np.float32), STRAIGHT, STRAIGHT_MASK)
    np.testing.assert_allclose(s, [5.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(d, [2.0, -2.0], atol=1e-6)
    # Driving along +y: the left is -x.
    up = np.array([[0.0, 0.0], [0.0, 10.0]], np.float32)
    s, d = project(np.array([[-1.0, 4.0], [3.0, 6.0]], np.float32), up, np.ones(2, bool))
    np.testing.assert_allclose(s, [4.0, 6.0], atol=1e-6)
    np.testing.assert_allclose(d, [1.0, -3.0], atol=1e-6)


def test_points_beyond_the_ends_extrapolate():
    pts = np.array([[-3.0, 1.0], [14.0, -2.0]], np.float32)
    s, d = project(pts, STRAIGHT, STRAIGHT_MASK)
    np.testing.assert_allclose(s, [-3.0, 14.0], atol=1e-6)
    np.testing.assert_allclose(d, [1.0, -2.0], atol=1e-6)
    # Progress stays monotone for a point moving straight past the end of an arc.
    poly = _arc(20.0, 1.0, 32)
    end_dir = poly[-1] - poly[-2]
    end_dir /= np.linalg.norm(end_dir)
    line = poly[-1] + np.linspace(-2.0, 10.0, 25)[:, None] * end_dir
    s, _ = project(line.astype(np.float32), poly, np.ones(32, bool))
    assert np.all(np.diff(np.asarray(s)) > 0)
    np.testing.assert_allclose(s[-1], 20.0 * 1.0 + 10.0, atol=0.05)


def test_masked_padding_is_ignored():
    poly = _arc(30.0, 0.8, 20)
    padded = np.zeros((64, 2), np.float32)
    padded[:20] = poly
    padded[20:] = [[0.0, 5.0]]  # garbage right next to the query points
    mask = np.zeros(64, bool)
    mask[:20] = True
    pts = np.array([[0.0, 4.0], [1.0, 5.0], [10.0, 3.0], [30.0, 20.0]], np.float32)
    s_ref, d_ref = project(pts, poly, np.ones(20, bool))
    s, d = project(pts, padded, mask)
    np.testing.assert_allclose(s, s_ref, atol=1e-5)
    np.testing.assert_allclose(d, d_ref, atol=1e-5)
    # Zero padding (the data convention) past the end.
    padded[20:] = 0.0
    s, d = project(pts, padded, mask)
    np.testing.assert_allclose(s, s_ref, atol=1e-5)


def test_projection_matches_bruteforce_reference():
    poly_raw = np.array([[0, 0], [20, 0], [40, 5], [60, 20], [70, 40]], np.float64)
    poly, mask = g.resample_polyline(poly_raw, 64)
    rng = np.random.default_rng(0)
    s_true = rng.uniform(-5, 100, 600)
    d_true = rng.uniform(-3, 3, 600)
    pts, _, _ = g.frenet_to_cartesian(s_true, d_true, poly, mask)
    pts = np.asarray(pts) + rng.normal(0, 0.3, (600, 2)).astype(np.float32)
    pts = pts.reshape(30, 20, 2)  # arbitrary leading shape
    s, d = project(pts, poly, mask)
    assert s.shape == (30, 20) and d.shape == (30, 20)
    s_ref, d_ref = _np_project(pts, poly)
    np.testing.assert_allclose(np.asarray(s).ravel(), s_ref, atol=2e-3)
    np.testing.assert_allclose(np.asarray(d).ravel(), d_ref, atol=2e-3)



@pytest.mark.parametrize("num_valid", [2, 3, 4, 7])
def test_projection_short_valid_prefix_matches_bruteforce(num_valid):
    """The two segments next to the nearest vertex at the first and the last valid vertex
    (and a single segment) on a padded bent line, against the float64 brute force."""
    rng = np.random.default_rng(num_valid)
    bent = np.array([[0, 0], [6, 0], [11, 3], [14, 8], [15, 14], [14, 20], [10, 25]],
                    np.float32)[:num_valid]
    padded = np.full((16, 2), [3.0, 4.0], np.float32)  # garbage among the query points
    padded[:num_valid] = bent
    mask = np.arange(16) < num_valid
    pts = rng.uniform(-12.0, 30.0, (400, 2)).astype(np.float32)
    s, d = project(pts, padded, mask)
    s_ref, d_ref = _np_project(pts, bent)
    # Exact within the documented domain: points nearer the line than its bends' radius
    # (here 6-7 m segments turning by up to ~0.6 rad: within 8 m of the line).
    near = np.abs(d_ref) < 8.0
    assert near.sum() > 150
    np.testing.assert_allclose(np.asarray(d)[near], d_ref[near], atol=1e-4)
    np.testing.assert_allclose(np.asarray(s)[near], s_ref[near], atol=1e-3)


def test_projection_gradient_matches_finite_differences():
    poly, mask = g.resample_polyline(_arc(25.0, 1.2, 40).astype(np.float64), 64)
    # Inside a segment (foot interior), on the outside of a bend near a vertex, beyond end.
    pts = np.array([[6.0, -1.5], [10.0, 3.0], [poly[10, 0], poly[10, 1] - 0.7]], np.float32)
    pts = np.concatenate([pts, (poly[39] + [3.0, 8.0])[None].astype(np.float32)])

    @jax.jit
    def sd(p):
        s, d = g.project_to_centerline(p, poly, mask)
        return jnp.stack([s, d])

    jac = np.asarray(jax.jit(jax.vmap(jax.jacobian(sd)))(jnp.asarray(pts)))  # (M, 2, 2)
    eps = 1e-2
    for m in range(len(pts)):
        for k in range(2):
            dp = np.zeros((2,), np.float32)
            dp[k] = eps
            num = (np.asarray(sd(pts[m] + dp)) - np.asarray(sd(pts[m] - dp))) / (2 * eps)
            np.testing.assert_allclose(jac[m, :, k], num, atol=2e-3, rtol=2e-3)


def test_projection_gradients_finite_on_the_line_and_degenerate_centerline():
    poly = np.array([[0, 0], [5, 0], [5, 0], [10, 0], [10, 0]], np.float32)  # duplicates
    mask = np.ones(5, bool)
    pts = jnp.array([[5.0, 0.0], [0.0, 0.0], [10.0, 0.0], [7.0, 0.0], [5.0, 1.0]])

    def f(p):
        s, d = g.project_to_centerline(p, poly, mask)
        return jnp.sum(s + d + d**2)

    val, grad = jax.jit(jax.value_and_grad(f))(pts)
    assert np.isfinite(val) and np.all(np.isfinite(grad))
    s, d = project(pts, poly, mask)
    np.testing.assert_allclose(s, [5, 0, 10, 7, 5], atol=1e-5)
    np.testing.assert_allclose(d, [0, 0, 0, 0, 1], atol=1e-5)


def test_projection_jit_does_not_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(p, c, m):
        return g.project_to_centerline(p, c, m)

    chex.clear_trace_counter()
    f(np.zeros((4, 2), np.float32), STRAIGHT, STRAIGHT_MASK)
    f(np.ones((4, 2), np.float32), STRAIGHT + 1.0, STRAIGHT_MASK)


def test_project_bad_shape_raises():
    with pytest.raises(ValueError, match="points"):
        g.project_to_centerline(np.zeros((4, 3), np.float32), STRAIGHT, STRAIGHT_MASK)
    with pytest.raises(ValueError, match="centerline_mask"):
        g.project_to_centerline(np.zeros((4, 2), np.float32), STRAIGHT, np.ones(4, bool))


# ------------------------------------------------------------------ resample / frenet


def test_resample_with_duplicates_gives_no_nan():
    raw = np.array([[0, 0], [0, 0], [3, 4], [3, 4], [3, 4], [6, 8]], np.float64)
    pts, mask = g.resample_polyline(raw, 11)
    assert pts.dtype == np.float32 and mask.all() and np.all(np.isfinite(pts))
    np.testing.assert_allclose(pts[:, 0], np.linspace(0, 6, 11), atol=1e-5)
    np.testing.assert_allclose(pts[:, 1], np.linspace(0, 8, 11), atol=1e-5)
    assert len(g.remove_duplicate_points(raw)) == 3


def test_resample_with_spacing_pads_with_zeros():
    raw = np.array([[0, 0], [10, 0], [10, 5.5]], np.float64)  # length 15.5
    pts, mask = g.resample_polyline(raw, 64, spacing=2.0)
    assert mask.sum() == 8 and mask[:8].all()  # s = 0, 2, ..., 14
    np.testing.assert_allclose(pts[5], [10.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(pts[7], [10.0, 4.0], atol=1e-5)
    assert np.all(pts[8:] == 0.0)
    few, fmask = g.resample_polyline(raw, 4, spacing=2.0)
    assert fmask.all()
    np.testing.assert_allclose(few[3], [6.0, 0.0], atol=1e-5)
    short, smask = g.resample_polyline(np.array([[0, 0], [0.5, 0]]), 5, spacing=2.0)
    assert smask.sum() == 2
    np.testing.assert_allclose(short[1], [0.5, 0.0])


def test_resample_bad_input_raises():
    with pytest.raises(ValueError, match="2 distinct"):
        g.resample_polyline(np.array([[1.0, 1.0], [1.0, 1.0]]), 10)
    with pytest.raises(ValueError, match="shape"):
        g.resample_polyline(np.zeros((5, 3)), 10)
    with pytest.raises(ValueError, match="non-finite"):
        g.resample_polyline(np.array([[0.0, 0.0], [np.nan, 1.0]]), 10)
    with pytest.raises(ValueError, match="spacing"):
        g.resample_polyline(np.array([[0.0, 0.0], [1.0, 1.0]]), 10, spacing=0.0)


def test_frenet_to_cartesian_inverts_projection():
    radius = 40.0
    poly = _arc(radius, 1.5, 64)
    mask = np.ones(64, bool)
    rng = np.random.default_rng(1)
    s = rng.uniform(-5, radius * 1.5 + 5, 300).astype(np.float32)
    d = rng.uniform(-3, 3, 300).astype(np.float32)
    xy, heading, curv = jax.jit(g.frenet_to_cartesian)(s, d, poly, mask)
    s2, d2 = project(xy, poly, mask)
    # Right of a left turn (outside of the bend) the foot is unique: exact inverse.
    out = d <= 0
    np.testing.assert_allclose(np.asarray(s2)[out], s[out], atol=2e-4)
    np.testing.assert_allclose(np.asarray(d2)[out], d[out], atol=2e-4)
    # Inside the bend, near a vertex the neighbouring segment can be closer: the error is
    # bounded by |d| times the turn angle per segment.
    turn = 1.5 / 63
    inside = ~out
    err_s = np.abs(np.asarray(s2) - s)[inside]
    assert np.all(err_s <= np.abs(d[inside]) * turn + 2e-4)
    np.testing.assert_allclose(np.asarray(d2)[inside], d[inside], atol=2e-3)
    # Heading/curvature of the arc (inside the smoothed region): s / R and 1 / R.
    inner = (s > 2) & (s < radius * 1.5 - 2)
    np.testing.assert_allclose(np.asarray(heading)[inner], s[inner] / radius, atol=2e-3)
    np.testing.assert_allclose(np.asarray(curv)[inner], 1.0 / radius, rtol=1e-3)
    # Beyond the ends: straight extension, zero curvature, end heading.
    total = float(g.arc_length(poly, mask)[-1])
    xy_end, h_end, c_end = g.frenet_to_cartesian(
        jnp.array([-2.0, total + 3.0]), jnp.zeros(2), poly, mask
    )
    first = (poly[1] - poly[0]) / np.linalg.norm(poly[1] - poly[0])
    last = (poly[-1] - poly[-2]) / np.linalg.norm(poly[-1] - poly[-2])
    np.testing.assert_allclose(xy_end[0], poly[0] - 2.0 * first, atol=1e-4)
    np.testing.assert_allclose(xy_end[1], poly[-1] + 3.0 * last, atol=1e-4)
    np.testing.assert_allclose(c_end, 0.0)
    np.testing.assert_allclose(h_end, np.arctan2([first[1], last[1]], [first[0], last[0]]),
                               atol=1e-5)


def test_frenet_to_cartesian_straight_line_padded():
    poly = np.zeros((8, 2), np.float32)
    poly[:3] = STRAIGHT
    mask = np.arange(8) < 3
    xy, h, c = g.frenet_to_cartesian(jnp.array([2.0, 12.0]), jnp.array([1.0, -1.0]), poly, mask)
    np.testing.assert_allclose(xy, [[2.0, 1.0], [12.0, -1.0]], atol=1e-6)
    np.testing.assert_allclose(h, 0.0, atol=1e-6)
    np.testing.assert_allclose(c, 0.0, atol=1e-6)


def test_centerline_lookup_in_a_scan_on_a_circle():
    # A lookup built once and queried inside a lax.scan (as the fallbacks' lane tracker
    # does) against the circle's hand geometry: radius 20 m, points 1 m outside it
    # project to s = 20 * angle, d = -1 (outside of a left turn), and (s, 0) maps back to
    # the arc with heading = angle and curvature 1/20.
    ang = np.linspace(0.0, 1.2, 121)
    poly = np.stack([20 * np.sin(ang), 20 * (1 - np.cos(ang))], -1).astype(np.float32)
    lookup = g.CenterlineLookup(poly, np.ones(len(poly), bool))
    q = np.array([0.3, 0.55, 0.8], np.float32)

    def body(_, a):
        p = jnp.stack([21 * jnp.sin(a), 20 - 21 * jnp.cos(a)])
        s, d = lookup.project(p)
        xy, heading, kappa = lookup.to_cartesian(s, jnp.zeros_like(s))
        return None, (s, d, xy, heading, kappa)

    _, (s, d, xy, heading, kappa) = jax.jit(lambda qq: jax.lax.scan(body, None, qq))(q)
    np.testing.assert_allclose(s, 20 * q, rtol=2e-3)
    np.testing.assert_allclose(d, -1.0, atol=2e-3)
    np.testing.assert_allclose(xy, np.stack([20 * np.sin(q), 20 * (1 - np.cos(q))], -1), atol=3e-3)
    np.testing.assert_allclose(heading, q, atol=2e-3)
    np.testing.assert_allclose(kappa, 1 / 20, rtol=2e-2)


# ---------------------------------------------------------------------------- boxes


def test_box_corners_hand_case():
    c = g.box_corners(jnp.array([1.0, 2.0]), jnp.array(np.pi / 2), 4.0, 2.0)
    # Heading +y: front is +y, left is -x.
    np.testing.assert_allclose(c, [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-6)


@pytest.mark.parametrize(
    "center_b, heading_b, expected",
    [
        ((3.0, 0.0), 0.0, True),  # touching edge to edge (a spans x <= 2, b x >= 2)
        ((3.01, 0.0), 0.0, False),  # 1 cm gap
        ((3.0, 2.0), 0.0, True),  # touching corner to corner at (2, 1)
        ((3.0, 1.0), 0.3, True),  # overlapping
        # b rotated 45 deg, corner pointing at a: its corner reaches x = 2 + 0 exactly
        ((2.0 + np.sqrt(2.0), 0.0), np.pi / 4, True),
        ((2.0 + np.sqrt(2.0) + 0.01, 0.0), np.pi / 4, False),
        # diagonal, near a's corner (2, 1): the intervals overlap on a's axes (x, y) and
        # the separation shows only on b's axis (1, 1)/sqrt2: b spans 5/sqrt2 - 1 = 2.54
        # and up, a's corner reaches 3/sqrt2 = 2.12
        ((3.0, 2.0), np.pi / 4, False),
        # centre (2.6, 1.6): b starts at 4.2/sqrt2 - 1 = 1.97 < 2.12 on that axis
        ((2.6, 1.6), np.pi / 4, True),
    ],
)
def test_boxes_overlap_hand_cases(center_b, heading_b, expected):
    a = g.box_corners(jnp.zeros(2), jnp.array(0.0), 4.0, 2.0)
    b = g.box_corners(jnp.array(center_b, jnp.float32), jnp.array(heading_b), 2.0, 2.0)
    assert bool(g.boxes_overlap(a, b)) == expected
    assert bool(g.boxes_overlap(b, a)) == expected


def test_boxes_overlap_batched():
    a = g.box_corners(jnp.zeros((3, 2)), jnp.zeros(3), 4.0, 2.0)
    b = g.box_corners(jnp.array([[4.0, 0.0], [0.0, 5.0], [1.0, 1.0]]), jnp.ones(3), 1.0, 1.0)
    out = g.boxes_overlap(a, b)
    assert out.shape == (3,)
    assert list(np.asarray(out)) == [False, False, True]


def test_box_circles_cover_the_box():
    center, heading, length, width = jnp.array([1.0, -2.0]), jnp.array(0.7), 4.8, 1.9
    centers, radius = g.box_circles(center, heading, length, width, num_circles=3)
    assert centers.shape == (3, 2)
    np.testing.assert_allclose(radius, np.hypot(0.8, 0.95), rtol=1e-6)
    np.testing.assert_allclose(centers[1], center, atol=1e-6)
    np.testing.assert_allclose(
        centers[2] - center, 1.6 * np.array([np.cos(0.7), np.sin(0.7)]), atol=1e-6
    )
    # Every point of the box (sampled on a grid) is inside some circle.
    u, v = np.meshgrid(np.linspace(-2.4, 2.4, 25), np.linspace(-0.95, 0.95, 11))
    fwd, left = np.array([np.cos(0.7), np.sin(0.7)]), np.array([-np.sin(0.7), np.cos(0.7)])
    grid = np.asarray(center) + u.reshape(-1, 1) * fwd + v.reshape(-1, 1) * left
    dist = np.linalg.norm(grid[:, None] - np.asarray(centers)[None], axis=-1).min(1)
    assert np.all(dist <= float(radius) + 1e-5)


def test_to_frame_hand_case():
    xy, h = g.to_frame(
        jnp.array([[1.0, 3.0], [1.0, 1.0]]), jnp.array([np.pi, 0.0]), jnp.array([1.0, 1.0]),
        jnp.array(np.pi / 2),
    )
    np.testing.assert_allclose(xy, [[2.0, 0.0], [0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(h, [np.pi / 2, -np.pi / 2], atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stable_partition_equals_stable_argsort(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 7, 64, 960):
        first = rng.uniform(size=n) < rng.uniform()
        got = np.asarray(jax.jit(g.stable_partition)(first))
        np.testing.assert_array_equal(got, np.argsort(~first, kind="stable"))


def test_sincos_matches_float64_and_its_derivatives():
    rng = np.random.default_rng(0)
    for lim in (4.0, 100.0, 1e4):
        x = rng.uniform(-lim, lim, 50_000).astype(np.float32)
        s, c = (np.asarray(v, np.float64) for v in jax.jit(g.sincos)(x))
        np.testing.assert_allclose(s, np.sin(x.astype(np.float64)), rtol=0, atol=2e-7)
        np.testing.assert_allclose(c, np.cos(x.astype(np.float64)), rtol=0, atol=2e-7)
    x = np.concatenate([rng.uniform(-50, 50, 500), np.arange(-8, 9) * np.pi / 4]).astype(
        np.float32)  # quadrant boundaries included
    ds = jax.jit(jax.vmap(jax.grad(lambda a: g.sincos(a)[0])))(x)
    dc = jax.jit(jax.vmap(jax.grad(lambda a: g.sincos(a)[1])))(x)
    np.testing.assert_allclose(ds, np.cos(x.astype(np.float64)), atol=1e-6)
    np.testing.assert_allclose(dc, -np.sin(x.astype(np.float64)), atol=1e-6)


def _sinc_and_derivative_f64(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 sin(pi u) / (pi u) and its derivative (cos(x) x - sin(x)) / (x^2) * pi, x = pi
    u, by the series below 1e-4 where float64 cancellation would start to show."""
    x = np.pi * u.astype(np.float64)
    small = np.abs(x) < 1e-4
    xs = np.where(small, 1.0, x)
    val = np.where(small, 1 - x**2 / 6, np.sin(xs) / xs)
    der = np.where(small, -x / 3 + x**3 / 30, (np.cos(xs) * xs - np.sin(xs)) / xs**2) * np.pi
    return val, der


def test_safe_sinc_values_and_gradient_match_float64_near_zero():
    u = np.array([0.0, 1e-21, -1e-19, 1e-12, 3e-7, -1e-4, 1e-3, 1.2e-3, 0.0499, 0.05, -0.3,
                  0.5, 2.5], np.float32)
    want, dwant = _sinc_and_derivative_f64(u)
    got = np.asarray(g.safe_sinc(jnp.asarray(u)))
    dgot = np.asarray(jax.vmap(jax.grad(g.safe_sinc))(jnp.asarray(u)))
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-7)
    np.testing.assert_allclose(dgot, dwant, rtol=1e-5, atol=1e-7)
    # jnp.sinc itself gets these derivatives wrong (why safe_sinc exists).
    d_jnp = np.asarray(jax.vmap(jax.grad(jnp.sinc))(jnp.asarray(u[:4])))
    assert not np.allclose(d_jnp, dwant[:4], rtol=1e-5, atol=1e-7)
