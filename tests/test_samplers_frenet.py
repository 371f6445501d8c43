"""Tests for `flowplan_jax.samplers.frenet` (polynomial Frenet baseline)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.dynamics import initial_state_from, rollout_bicycle
from flowplan_jax.samplers import frenet
from flowplan_jax.samplers.frenet import (
    FrenetConfig,
    frenet_controls,
    frenet_grid,
    frenet_grid_params,
    frenet_random,
    frenet_random_params,
    frenet_trajectories,
    initial_frenet_state,
)
from flowplan_jax.types import DT, Scene, Trajectory

T, A, K, P, H = 20, 2, 3, 64, 20
CFG = FrenetConfig()

# Compiled once per module (eager op-by-op dispatch is slow on a shared CPU).
grid_jit = jax.jit(frenet_grid, static_argnames="config")
trajectories_jit = jax.jit(frenet_trajectories, static_argnames="config")
# The documented jit usage; every test calls it with n = 16, so it must trace only once.
random_jit = jax.jit(
    chex.assert_max_traces(frenet_random, n=1), static_argnums=1, static_argnames="config"
)
initial_jit = jax.jit(initial_frenet_state)


def make_scene(current=(0, 0, 0, 10.0, 0, 0), centerline=None) -> Scene:
    hist = np.zeros((H + 1, 6), np.float32)
    hist[-1] = current
    if centerline is None:
        centerline = np.stack([np.linspace(-20, 100, P), np.zeros(P)], -1)
    zeros_t = Trajectory.from_stacked(np.zeros((T + 1, 6), np.float32))
    scene = Scene.from_fields(
        history=Trajectory.from_stacked(hist),
        history_controls=np.zeros((H, 2), np.float32),
        ego_size=np.array([4.8, 1.9], np.float32),
        centerline=np.asarray(centerline, np.float32),
        centerline_mask=np.ones(len(centerline), bool),
        actor_state=np.zeros((A, 4), np.float32),
        actor_size=np.zeros((A, 2), np.float32),
        actor_mask=np.zeros(A, bool),
        predictions=np.zeros((A, K, T, 3), np.float32),
        prediction_probs=np.zeros((A, K), np.float32),
        actor_future=np.zeros((A, T, 3), np.float32),
        actor_future_mask=np.zeros((A, T), bool),
        expert=zeros_t,
        expert_controls=np.zeros((T, 2), np.float32),
    )
    scene.validate()
    return scene


def arc_centerline(radius=60.0, y0=-1.0, num_points=P):
    """A left-turning arc starting at (-20, y0) heading +x, `num_points` over 120 m."""
    phi = np.linspace(0, 120.0 / radius, num_points)
    return np.stack([-20 + radius * np.sin(phi), y0 + radius * (1 - np.cos(phi))], -1)


def _poly_reference(conditions, tau, t):
    """float64 reference: solve the boundary rows [(order, time, value)] for the coefficients,
    evaluate value/1st/2nd derivative at min(t, tau) and continue the held state beyond."""
    deg = len(conditions) - 1
    rows, rhs = [], []
    for order, at, value in conditions:
        row = [0.0] * (deg + 1)
        for k in range(order, deg + 1):
            row[k] = np.prod(range(k - order + 1, k + 1)) * at ** (k - order)
        rows.append(row)
        rhs.append(value)
    c = np.polynomial.Polynomial(np.linalg.solve(np.array(rows), np.array(rhs)))
    u = np.minimum(t, tau)
    return c(u) + c.deriv()(tau) * (t - u), c.deriv()(u), c.deriv(2)(u)


def test_polynomial_boundary_conditions():
    t = np.linspace(0, 3.0, 31)
    d0 = np.array([0.7, -0.4, 0.9])
    for tau in (1.0, 1.7, 3.0):
        got = frenet._quintic(jnp.asarray(d0), jnp.float32(-2.5), jnp.float32(tau), t)
        conds = [(0, 0, d0[0]), (1, 0, d0[1]), (2, 0, d0[2]), (0, tau, -2.5), (1, tau, 0),
                 (2, tau, 0)]
        for g, r in zip(got, _poly_reference(conds, tau, t), strict=True):
            np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose([got[0][0], got[1][0], got[2][0]], d0, atol=1e-6)
        after = t >= tau - 1e-6
        np.testing.assert_allclose(got[0][after], -2.5, atol=1e-4)
        np.testing.assert_allclose(got[1][after], 0.0, atol=1e-4)
        np.testing.assert_allclose(got[2][after], 0.0, atol=1e-3)
    s0 = np.array([3.0, 8.0, -1.5])
    for tau in (1.0, 2.5):
        got = frenet._quartic(jnp.asarray(s0), jnp.float32(12.0), jnp.float32(tau), t)
        conds = [(0, 0, s0[0]), (1, 0, s0[1]), (2, 0, s0[2]), (1, tau, 12.0), (2, tau, 0)]
        for g, r in zip(got, _poly_reference(conds, tau, t), strict=True):
            np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-4)
        after = t >= tau - 1e-6
        np.testing.assert_allclose(got[1][after], 12.0, atol=1e-4)
        np.testing.assert_allclose(got[2][after], 0.0, atol=1e-3)
        # Constant speed after tau.
        np.testing.assert_allclose(np.diff(got[0][after]), 12.0 * 0.1, atol=1e-4)


def test_initial_frenet_state_on_straight_road():
    # Centerline y = -1; ego at the origin heading 0.2 rad, speed 10, accel 1, curvature 0.01.
    cl = np.stack([np.linspace(-20, 100, P), np.full(P, -1.0)], -1)
    scene = make_scene((0, 0, 0.2, 10.0, 1.0, 0.01), centerline=cl)
    s, d = initial_jit(scene)
    v, a, k, th = 10.0, 1.0, 0.01, 0.2
    # Straight reference: s' = v cos, d' = v sin, s'' = a cos - v^2 k sin, d'' = a sin + ...
    np.testing.assert_allclose(s, [20.0, v * np.cos(th), a * np.cos(th) - v * v * k * np.sin(th)],
                               rtol=1e-5)
    np.testing.assert_allclose(d, [1.0, v * np.sin(th), a * np.sin(th) + v * v * k * np.cos(th)],
                               rtol=1e-5)


@pytest.mark.parametrize("curved", [False, True])
def test_step0_is_current_state(curved):
    current = np.array([0.0, 0.0, 0.15, 9.0, -0.8, 0.004], np.float32)
    scene = make_scene(current, centerline=arc_centerline() if curved else None)
    traj = grid_jit(scene)
    np.testing.assert_allclose(traj.stack()[:, 0], np.tile(current, (CFG.grid_size, 1)),
                               atol=2e-4)


def test_grid_and_random_shapes_and_ranges():
    scene = make_scene()
    traj = grid_jit(scene)
    # 3 lane options x 3 in-lane offsets x 5 speeds x 4 durations, lane-major.
    assert traj.x.shape == (180, T + 1) == (CFG.grid_size, CFG.horizon + 1)
    params = frenet_grid_params(CFG)
    assert params.shape == (180, 3)
    np.testing.assert_allclose(params[21], [CFG.lateral_offsets[1], CFG.speed_offsets[0],
                                            CFG.durations[1]])
    # Without lane offsets every lane's samples are the current lane's.
    np.testing.assert_array_equal(params[:60], params[60:120])
    r = random_jit(scene, 16, key=jax.random.PRNGKey(0), config=CFG)
    assert r.x.shape == (16, T + 1)
    assert np.all(np.isfinite(r.stack()))
    p = np.asarray(frenet_random_params(500, key=jax.random.PRNGKey(1)))
    for col, (lo, hi) in enumerate([CFG.lateral_range, CFG.speed_offset_range,
                                    CFG.duration_range]):
        assert lo <= p[:, col].min() and p[:, col].max() <= hi
        assert p[:, col].max() - p[:, col].min() > 0.8 * (hi - lo)
    other = frenet_random_params(500, key=jax.random.PRNGKey(2))
    assert not np.allclose(p, other)


def test_straight_road_grid_offsets_and_speeds():
    scene = make_scene((0, 0, 0, 10.0, 0, 0))
    traj = grid_jit(scene)
    params = np.asarray(frenet_grid_params(CFG))
    done = params[:, 2] <= T * DT + 1e-6  # manoeuvre complete within the horizon
    np.testing.assert_allclose(traj.y[done, -1], params[done, 0], atol=1e-4)
    np.testing.assert_allclose(traj.heading[done, -1], 0.0, atol=1e-4)
    np.testing.assert_allclose(traj.speed[done, -1], 10.0 + params[done, 1], atol=1e-3)
    np.testing.assert_allclose(traj.acceleration[done, -1], 0.0, atol=1e-3)
    np.testing.assert_allclose(traj.curvature[done, -1], 0.0, atol=1e-4)
    # Keep-lane, keep-speed samples drive straight at 10 m/s.
    keep = (params[:, 0] == 0) & (params[:, 1] == 0)
    np.testing.assert_allclose(traj.x[keep],
                               np.tile(10.0 * np.arange(T + 1) * DT, (keep.sum(), 1)), atol=1e-4)
    np.testing.assert_allclose(traj.y[keep], 0.0, atol=1e-5)


@pytest.mark.parametrize(
    ("curved", "tol"),
    [
        (False, dict(speed=2e-3, heading=2e-4, accel=0.05, curvature=2e-3)),
        ("arc", dict(speed=2e-3, heading=2e-3, accel=0.05, curvature=2e-3)),
        # On a polyline the reference point moves along the segment direction while the
        # frame's heading is interpolated: errors of about half a segment's turn (here
        # 120 m / 255 segments on a 60 m radius: 0.008 rad) and its rate are expected.
        (True, dict(speed=0.025, heading=5e-3, accel=0.05, curvature=6e-3)),
    ],
)
def test_cartesian_fields_are_consistent(curved, tol):
    """speed/heading match the finite-difference velocity; accel = dv/dt; kappa = dth/ds."""
    # 256 points either way, so that both cases share one compilation.
    cl = arc_centerline(num_points=256) if curved is True else np.stack(
        [np.linspace(-20, 100, 256), np.zeros(256)], -1
    )
    if curved == "arc":  # low-speed mode (lateral quintic in arc length), straight road
        scene = make_scene((0, 0, 0.05, 1.5, 0.5, 0.01), cl)
        params = jnp.array([[1.0, 2.0, 2.0], [-0.5, 1.0, 1.5], [0.3, 3.0, 1.0]], jnp.float32)
    else:
        scene = make_scene((0, 0, 0.05, 12.0, 0.5, 0.0), cl)
        params = jnp.array([[2.0, -3.0, 1.5], [-1.5, 2.0, 2.0], [0.0, 0.0, 1.0]], jnp.float32)
    fine = FrenetConfig(horizon=200, dt=0.01)
    traj = trajectories_jit(scene, params, fine)
    x, y = np.asarray(traj.x, np.float64), np.asarray(traj.y, np.float64)
    dt = fine.dt
    vx, vy = np.gradient(x, dt, axis=-1), np.gradient(y, dt, axis=-1)
    sl = slice(2, -2)
    np.testing.assert_allclose(np.hypot(vx, vy)[:, sl], traj.speed[:, sl], atol=tol["speed"])
    np.testing.assert_allclose(np.arctan2(vy, vx)[:, sl], traj.heading[:, sl],
                               atol=tol["heading"])
    # A central difference is the mean derivative over [t-dt, t+dt]: compare it with the
    # trapezoid mean (1-2-1) of the reference rates (exact at the kinks of piecewise-linear
    # rates, e.g. where a manoeuvre ends).
    def mean_rate(r):
        r = np.asarray(r, np.float64)
        return np.concatenate([r[:, :1], (r[:, :-2] + 2 * r[:, 1:-1] + r[:, 2:]) / 4, r[:, -1:]],
                              -1)

    speed = np.asarray(traj.speed, np.float64)
    acc = np.gradient(speed, dt, axis=-1)
    np.testing.assert_allclose(acc[:, sl], mean_rate(traj.acceleration)[:, sl],
                               atol=tol["accel"])
    dth = np.gradient(np.asarray(traj.heading, np.float64), dt, axis=-1)
    fast = speed[:, sl] > 0.5
    yaw_rate = mean_rate(np.asarray(traj.curvature) * speed)
    np.testing.assert_allclose((dth / speed)[:, sl][fast], (yaw_rate / speed)[:, sl][fast],
                               atol=tol["curvature"])


def test_jit_random_no_retrace_and_finite_at_rest():
    scene = make_scene((0, 0, 0, 0.0, 0, 0))
    a = random_jit(scene, 16, key=jax.random.PRNGKey(0), config=CFG)
    b = random_jit(scene, 16, key=jax.random.PRNGKey(1), config=CFG)  # no retrace
    assert np.all(np.isfinite(a.stack())) and np.all(np.isfinite(b.stack()))
    assert not np.allclose(a.y, b.y)
    # A standing car: speeds stay >= 0 (negative targets are clamped at 0) and finite.
    grid = grid_jit(scene)
    assert np.all(np.isfinite(grid.stack()))
    assert np.all(np.asarray(grid.speed) >= 0.0)


def test_vmap_over_scenes_matches_per_scene_and_stopping_is_sane():
    moving = make_scene((0, 0, 0.1, 8.0, 0.5, 0.01))
    slow = make_scene((0, 0, -0.1, 3.0, -1.0, 0.0), arc_centerline())  # dV = -4: stops
    scenes = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), moving, slow)
    both = jax.jit(jax.vmap(frenet_grid))(scenes)
    for i, scene in enumerate((moving, slow)):
        one = grid_jit(scene)
        np.testing.assert_allclose(both[i].stack(), one.stack(), rtol=1e-3, atol=1e-3)
    # Stopping samples never reverse: heading within pi/2 of the centerline's, speed >= 0,
    # and a standing step keeps its heading (no flips).
    traj = grid_jit(slow)
    # The arc's heading at the foot of a point: the angle around its centre (-20, 59).
    theta_r = np.arctan2(np.asarray(traj.x) + 20.0, 59.0 - np.asarray(traj.y))
    assert np.all(np.abs(np.asarray(traj.heading - theta_r)) <= np.pi / 2 + 0.05)
    assert np.all(np.asarray(traj.speed) >= 0)
    rest = np.asarray(traj.speed) < 0.1
    held = np.diff(np.asarray(traj.heading), axis=-1)[rest[:, 1:] & rest[:, :-1]]
    assert rest.sum() > 0 and np.all(held == 0.0)


@pytest.mark.parametrize("v0", [0.0, 1.5])
def test_low_speed_mode_step0_and_no_sideways_motion(v0):
    # Offset 0.4 m left of the centerline, heading 0.1 rad, curvature 0.02 (steered);
    # accelerating when rolling, at rest without acceleration when standing.
    current = np.array([0.0, 0.0, 0.1, v0, 0.3 if v0 else 0.0, 0.02], np.float32)
    cl = np.stack([np.linspace(-20, 100, P), np.full(P, -0.4)], -1)
    scene = make_scene(current, centerline=cl)
    traj = grid_jit(scene)
    np.testing.assert_allclose(traj.stack()[:, 0], np.tile(current, (CFG.grid_size, 1)),
                               atol=2e-4)
    params = np.asarray(frenet_grid_params(CFG))
    dx = np.diff(np.asarray(traj.x), axis=-1)
    assert np.all(dx >= -1e-6)  # never backwards
    assert np.all(np.abs(np.asarray(traj.heading)) < np.pi / 2)
    # (Heading vs the direction of motion: test_cartesian_fields_are_consistent[arc].)
    if v0 == 0.0:
        # Samples that stay at 0 m/s (dV <= 0) keep the current pose exactly.
        still = params[:, 1] <= 0
        np.testing.assert_allclose(traj.stack()[still][..., :4],
                                   np.broadcast_to(current[:4], (still.sum(), T + 1, 4)),
                                   atol=1e-5)


def test_controls_reroll_close_to_samples():
    scene = make_scene((0, 0, 0, 10.0, 0, 0))
    params = np.asarray(frenet_grid_params(CFG))
    # Gentle samples: +-0.5 m in 2 s or 3 s, +-2 m/s.
    pick = np.flatnonzero((np.abs(params[:, 0]) == 0.5) & (np.abs(params[:, 1]) == 2.0)
                          & (params[:, 2] >= 2.0))
    traj = grid_jit(scene)[pick]
    u = jax.jit(frenet_controls)(traj)
    assert u.shape == (len(pick), T, 2)
    re = rollout_bicycle(initial_state_from(traj, 0), u)
    assert np.hypot(re.x - traj.x, re.y - traj.y).max() < 0.05


def test_bad_config_and_params_raise():
    with pytest.raises(ValueError, match="durations"):
        FrenetConfig(durations=(1.0, 0.0))
    with pytest.raises(ValueError, match="lateral_offsets"):
        FrenetConfig(lateral_offsets=())
    with pytest.raises(ValueError, match="speed_offset_range"):
        FrenetConfig(speed_offset_range=(2.0, -2.0))
    with pytest.raises(ValueError, match="min_lateral_distance"):
        FrenetConfig(min_lateral_distance=0.0)
    with pytest.raises(ValueError, match="params"):
        trajectories_jit(make_scene(), jnp.zeros((4, 2)))


# ------------------------------------------------------------------ lane options (helper-1)

LANE = 3.6  # m between lane centres in these tests


def with_side_lanes(scene, left=True, right=False, num_valid=P):
    side = np.zeros((2, P, 2), np.float32)
    mask = np.zeros((2, P), bool)
    for i, (present, y) in enumerate(((left, LANE), (right, -LANE))):
        if present:
            side[i, :, 0] = np.asarray(scene.centerline)[:, 0]
            side[i, :, 1] = np.asarray(scene.centerline)[:, 1] + y
            mask[i, :num_valid] = True
    out = scene.replace(side_lanes=side, side_lanes_mask=mask)
    out.validate()
    return out


def test_lane_offsets_at_the_ego_station():
    base = make_scene((0, 0, 0, 10.0, 0, 0), centerline=arc_centerline(y0=-0.3))
    # Concentric arcs (parallel lanes) 3.6 m inside (left) and outside (right).
    side = np.stack([arc_centerline(60.0 - LANE, -0.3 + LANE),
                     arc_centerline(60.0 + LANE, -0.3 - LANE)]).astype(np.float32)
    both = base.replace(side_lanes=side, side_lanes_mask=np.ones((2, P), bool))
    offsets, valid = frenet.frenet_lane_offsets(both)
    np.testing.assert_allclose(np.asarray(offsets), [0.0, LANE, -LANE], atol=0.05)
    np.testing.assert_array_equal(np.asarray(valid), [True, True, True])
    offsets, valid = frenet.frenet_lane_offsets(base)
    np.testing.assert_array_equal(np.asarray(valid), [True, False, False])
    np.testing.assert_array_equal(np.asarray(offsets), 0.0)
    # A "left" lane on the right is not an option.
    wrong = base.replace(side_lanes=np.asarray(with_side_lanes(base, False, True).side_lanes)[::-1],
                         side_lanes_mask=np.asarray(
                             with_side_lanes(base, False, True).side_lanes_mask)[::-1])
    assert not bool(frenet.frenet_lane_offsets(wrong)[1][1])


def test_grid_and_random_sample_the_left_lane_when_it_exists():
    scene = with_side_lanes(make_scene((0, 0, 0, 12.0, 0, 0)), left=True)
    params = np.asarray(frenet_grid_params(CFG, *frenet.frenet_lane_offsets(scene)))
    traj = grid_jit(scene)
    done = params[:, 2] <= T * DT + 1e-6
    end_y = np.asarray(traj.y[:, -1])
    lanes = frenet.frenet_grid_lanes(CFG)
    # The left lane's samples end at its centre (+ the in-lane offsets).
    np.testing.assert_allclose(end_y[done & (lanes == 1)],
                               LANE + params[done & (lanes == 1), 0] - LANE, atol=1e-3)
    assert np.any(np.abs(end_y[done] - LANE) < 0.1)
    # The missing right lane's samples copy the current lane's.
    np.testing.assert_array_equal(params[lanes == 2], params[lanes == 0])
    r = random_jit(scene, 16, key=jax.random.PRNGKey(0), config=CFG)
    near_left = np.abs(np.asarray(r.y[:, -1]) - LANE) < 1.0
    assert near_left.any() and (~near_left).any()
    many = np.asarray(frenet_random_params(400, key=jax.random.PRNGKey(3), config=CFG,
                                           lane_offsets=jnp.array([0.0, LANE, -LANE]),
                                           lane_valid=jnp.array([True, True, False])))
    left = many[:, 0] > 2.0
    assert 0.35 < left.mean() < 0.65  # uniform over the 2 valid lanes
    assert np.all(many[:, 0] > -1.0)  # never the missing right lane


def test_without_side_lanes_no_sample_leaves_the_current_lane():
    scene = make_scene((0, 0, 0, 12.0, 0, 0))
    g = np.asarray(grid_jit(scene).y)
    assert np.abs(g).max() <= max(abs(v) for v in CFG.lateral_offsets) + 1e-4
    many = jax.jit(frenet_random, static_argnums=1)
    r = np.asarray(many(scene, 256, key=jax.random.PRNGKey(1)).y)
    assert np.abs(r).max() <= max(abs(v) for v in CFG.lateral_range) + 1e-4


def test_candidates_are_rerolled_and_flag_infeasible_samples():
    scene = with_side_lanes(make_scene((0, 0, 0, 10.0, 0, 0)), left=True)
    bike = frenet._BICYCLE
    fn = jax.jit(frenet.frenet_candidates, static_argnums=(2, 3, 4), static_argnames="grid")
    c = fn(scene, jax.random.PRNGKey(0), 64, CFG, bike)
    assert c.trajectories.x.shape == (64, T + 1) and c.controls.shape == (64, T, 2)
    again = rollout_bicycle(initial_state_from(scene.history, -1)[None].repeat(64, 0),
                            c.controls, bike)
    chex.assert_trees_all_close(again, c.trajectories, atol=1e-5)
    err = np.max(np.hypot(np.asarray(c.trajectories.x - c.polynomial.x),
                          np.asarray(c.trajectories.y - c.polynomial.y)), -1)
    np.testing.assert_array_equal(np.asarray(c.feasible), err <= CFG.feasibility_tolerance)
    assert np.asarray(c.valid).all()
    # +8 m/s in 0.8 s needs ~15 m/s^2 (the bound is 4): infeasible; a gentle grid is not.
    hard = FrenetConfig(lateral_offsets=(0.0,), speed_offsets=(8.0,), durations=(0.8,),
                        lane_options=1)
    assert not np.asarray(fn(scene, None, 1, hard, bike, grid=True).feasible).any()
    gentle = FrenetConfig(lateral_offsets=(0.0, 0.5), speed_offsets=(-1.0, 1.0),
                          durations=(2.0, 3.0))
    g = fn(scene, None, 1, gentle, bike, grid=True)
    assert np.asarray(g.feasible).all()
    # The missing right lane's grid samples are flagged as copies.
    np.testing.assert_array_equal(np.asarray(g.valid), frenet.frenet_grid_lanes(gentle) < 2)


@pytest.mark.parametrize("n", [1, 2, 3, 16, 64, 100, 1024])
def test_grid_config_for_a_budget(n):
    cfg = frenet.frenet_grid_config_for(n)
    assert 1 <= cfg.grid_size <= n
    assert 0.0 in cfg.lateral_offsets
    assert cfg.lane_options == (3 if n >= 3 else 1)
    if n >= 64:
        assert cfg.grid_size >= n // 2
    assert max(abs(v) for v in cfg.lateral_offsets) <= max(abs(v) for v in CFG.lateral_range)
