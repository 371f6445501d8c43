"""Tests for the lane options (issue 11) and the driving terms (issue 13) of
flowplan_jax.costs: hand cases, ordering on hand-made scenes, batched == vmap(reference)
== float64 numpy loop, gradients against finite differences."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scene_factory import make_scene
from test_costs import TIME, _directional_check, _place_actor, _traj

from flowplan_jax import costs
from flowplan_jax.dynamics import rollout_bicycle
from flowplan_jax.types import HORIZON_STEPS, NUM_CENTERLINE_POINTS, Trajectory

T = HORIZON_STEPS
P = NUM_CENTERLINE_POINTS
PAPER = costs.PAPER_COST
DRIVE = costs.DRIVING_COST
LANE = 3.6

raw_one = jax.jit(costs.cost_terms_raw, static_argnums=2)
raw_many = jax.jit(costs.batched_cost_terms_raw, static_argnums=2)
vmap_raw = jax.jit(jax.vmap(costs.cost_terms_raw, in_axes=(0, None, None)), static_argnums=2)
cost_many = jax.jit(costs.batched_planner_cost, static_argnums=2)


def _side_lanes(left_x=None, right_x=None, y=LANE):
    """Straight side lanes at +-y spanning x in [x0, x1] (None = no such lane)."""
    lanes = np.zeros((2, P, 2), np.float32)
    mask = np.zeros((2, P), bool)
    for i, (span, yy) in enumerate(((left_x, y), (right_x, -y))):
        if span is None:
            continue
        n = max(2, int(round((span[1] - span[0]) / 100.0 * (P - 1))) + 1)
        lanes[i, :n, 0] = np.linspace(span[0], span[1], n)
        lanes[i, :n, 1] = yy
        mask[i, :n] = True
    return lanes, mask


def _with_lanes(scene, left_x=(-10.0, 90.0), right_x=None):
    lanes, mask = _side_lanes(left_x, right_x)
    return scene.replace(side_lanes=lanes, side_lanes_mask=mask)


# --------------------------------------------------------------------- lane options


def test_completed_lane_change_into_valid_lane_is_not_punished():
    # Smooth lane change from y = 0 to y = 3.6 over the first second, then centred.
    u = np.clip(TIME / 1.0, 0.0, 1.0)
    traj = _traj(x=15.0 * TIME, y=LANE * u * u * (3 - 2 * u), speed=15.0)
    with_left = costs.cost_terms_raw(traj, _with_lanes(make_scene(0)).observation, PAPER)
    without = costs.cost_terms_raw(traj, make_scene(0).observation, PAPER)
    # Per-step offsets: the last 10 steps are centred in the left lane.
    _, d2 = costs._lane_terms(traj.xy, _with_lanes(make_scene(0)).observation)
    _, d2_old = costs._lane_terms(traj.xy, make_scene(0).observation)
    np.testing.assert_allclose(np.asarray(d2)[11:], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(d2_old)[11:], LANE**2, rtol=1e-5)
    assert float(with_left["centerline"]) < 0.2 * float(without["centerline"])
    # While straddling the line the nearest option is at most half a lane away.
    assert float(np.max(np.asarray(d2))) <= (LANE / 2) ** 2 + 1e-4
    # Progress is measured along the current lane, whichever lane the car is in.
    np.testing.assert_allclose(with_left["progress"], without["progress"], rtol=1e-6)
    # The right lane does not help a car that moved left; a masked lane never counts.
    right_only = _with_lanes(make_scene(0), left_x=None, right_x=(-10.0, 90.0))
    np.testing.assert_allclose(
        costs.cost_terms_raw(traj, right_only.observation, PAPER)["centerline"],
        without["centerline"], rtol=1e-5)


def test_side_lane_that_ends_does_not_reduce_the_cost_beyond_its_end():
    # Left lane only from x = -10 to x = 20 m; the car drives along y = 3.6 from x = 10.
    scene = _with_lanes(make_scene(0), left_x=(-10.0, 20.0))
    traj = _traj(x=10.0 + 15.0 * TIME, y=LANE, speed=15.0)
    _, d2 = costs._lane_terms(traj.xy, scene.observation)
    x = np.asarray(traj.x)
    np.testing.assert_allclose(np.asarray(d2)[x <= 19.9], 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(d2)[x >= 20.1], LANE**2, rtol=1e-5)
    # Before the lane's start: the same.
    early = _with_lanes(make_scene(0), left_x=(30.0, 90.0))
    _, d2e = costs._lane_terms(traj.xy, early.observation)
    np.testing.assert_allclose(np.asarray(d2e)[x < 29.9], LANE**2, rtol=1e-5)


def _random_lane_scene(rng):
    """Curved current lane (an arc), side lanes offset by +-3.6 m along the normal,
    randomly missing or cut short; ego speed up to 20 m/s."""
    scene = make_scene(0, speed=float(rng.uniform(5, 20)))
    kappa = rng.uniform(-1 / 60, 1 / 60)
    s = np.linspace(-10.0, 90.0, P)

    def arc(offset):
        r = 1.0 / kappa if abs(kappa) > 1e-6 else None
        if r is None:
            return np.stack([s, np.full_like(s, offset)], -1)
        th = s * kappa
        return np.stack([(r - offset) * np.sin(th), r - (r - offset) * np.cos(th)], -1)

    center = arc(0.0).astype(np.float32)
    lanes = np.zeros((2, P, 2), np.float32)
    mask = np.zeros((2, P), bool)
    for i, off in enumerate((LANE, -LANE)):
        kind = rng.integers(3)  # 0 none, 1 full, 2 cut (start late / end early)
        if kind == 0:
            continue
        lo, hi = (0, P) if kind == 1 else sorted(rng.integers(0, P, 2) + np.array([0, 2]))
        hi = min(hi, P)
        pts = arc(off)[lo:hi]
        if len(pts) < 2:
            continue
        lanes[i, : len(pts)] = pts
        mask[i, : len(pts)] = True
    return scene.replace(centerline=center, side_lanes=lanes, side_lanes_mask=mask)


def _random_trajs(rng, n, scene):
    t = np.arange(T + 1) * 0.1
    v = rng.uniform(2, 20, (n, 1))
    y0 = rng.uniform(-1, 1, (n, 1))
    lat = rng.uniform(-6, 6, (n, 1))
    x = v * t + rng.normal(0, 0.2, (n, T + 1))
    y = y0 + lat * np.clip(t / 1.5, 0, 1) + rng.normal(0, 0.2, (n, T + 1))
    f = lambda a: np.asarray(a, np.float32)  # noqa: E731
    z = np.zeros((n, T + 1))
    return Trajectory(x=f(x), y=f(y), heading=f(z + rng.normal(0, 0.1, (n, 1))),
                      speed=f(np.broadcast_to(v, (n, T + 1))), acceleration=f(z),
                      curvature=f(z))


def _numpy_lane_terms(xy, lanes, masks, h=None):
    """float64 loop: closest point over every segment (end segments of the current lane
    and of every lane extended, as `project_to_centerline`); side lanes count where
    0 <= s <= length. Returns s on lane 0 and min d^2; with `h` also the road term: the
    squared excess beyond h of the signed offset left of the leftmost / right of the
    rightmost option."""
    xy = np.asarray(xy, np.float64)
    out_s = np.zeros(xy.shape[:-1])
    out_d2 = np.zeros(xy.shape[:-1])
    out_road = np.zeros(xy.shape[:-1])
    for idx in np.ndindex(xy.shape[:-1]):
        p = xy[idx]
        best, ds = np.inf, []
        for lane in range(lanes.shape[0]):
            pts = np.asarray(lanes[lane], np.float64)[np.asarray(masks[lane])]
            if len(pts) < 2:
                continue
            seg = np.diff(pts, axis=0)
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*seg.T))])
            q_best, s_best, d_best = np.inf, 0.0, 0.0
            for j in range(len(seg)):
                w = p - pts[j]
                t = w @ seg[j] / (seg[j] @ seg[j])
                lo = -np.inf if j == 0 else 0.0
                hi = np.inf if j == len(seg) - 1 else 1.0
                t = min(max(t, lo), hi)
                r = w - t * seg[j]
                q = r @ r
                if q < q_best:
                    e = seg[j] / np.hypot(*seg[j])
                    q_best, s_best = q, cum[j] + t * np.hypot(*seg[j])
                    d_best = e[0] * w[1] - e[1] * w[0]
            if lane == 0:
                out_s[idx] = s_best
            if lane == 0 or 0.0 <= s_best <= cum[-1]:
                best = min(best, q_best)
                ds.append(d_best)
        out_d2[idx] = best
        if h is not None:
            ds = np.array(ds)
            out_road[idx] = max(ds.min() - h, 0.0) ** 2 + max((-ds).min() - h, 0.0) ** 2
    return (out_s, out_d2) if h is None else (out_s, out_d2, out_road)


def test_lane_terms_batched_equal_reference_and_numpy_loop():
    rng = np.random.default_rng(7)
    for _ in range(3):
        scene = _random_lane_scene(rng)
        obs = jax.tree_util.tree_map(jnp.asarray, scene.observation)
        trajs = _random_trajs(rng, 24, scene)
        batched = raw_many(trajs, obs, PAPER)
        ref = vmap_raw(trajs, obs, PAPER)
        for k in ("progress", "centerline"):
            np.testing.assert_allclose(batched[k], ref[k], rtol=1e-5, atol=1e-4)
        s, d2 = _numpy_lane_terms(np.asarray(trajs.xy), np.asarray(obs.lanes),
                                  np.asarray(obs.lanes_mask))
        np.testing.assert_allclose(batched["centerline"], d2[:, 1:].sum(-1), rtol=2e-4,
                                   atol=2e-3)
        np.testing.assert_allclose(batched["progress"], -(s[:, -1] - s[:, 0]), rtol=1e-4,
                                   atol=2e-3)


# -------------------------------------------------------------------- driving terms


def test_speed_term_hand_case_and_map_limit():
    cfg = costs.CostConfig(w_speed_over=1.0, w_speed_under=1.0, desired_speed=30.0,
                           default_speed_limit=20.0)
    scene = make_scene(0).observation
    traj = _traj(x=22.0 * TIME, speed=22.0)
    raw = raw_one(traj, scene, cfg)  # no limit on the map: v_des = min(20, 30) = 20
    np.testing.assert_allclose(raw["speed_over"], T * 4.0, rtol=1e-5)
    assert float(raw["speed_under"]) == 0.0
    limited = scene.replace(speed_limit=np.float32(25.0))  # map limit 25: v_des = 25
    raw = raw_one(traj, limited, cfg)
    np.testing.assert_allclose(raw["speed_under"], T * 9.0, rtol=1e-5)
    assert float(raw["speed_over"]) == 0.0
    # desired_speed caps a high map limit; the paper's config prices none of it.
    fast = scene.replace(speed_limit=np.float32(40.0))
    np.testing.assert_allclose(
        raw_one(_traj(speed=31.0), fast, cfg)["speed_over"], T * 1.0, rtol=1e-5)
    assert float(costs.planner_cost(traj, scene, PAPER)[1]["speed"]) == 0.0


def test_bounds_hand_case_and_bicycle_rollouts_are_free():
    cfg = costs.CostConfig(w_bounds=1.0, max_lateral_accel=4.0)
    scene = make_scene(0).observation
    acc = np.zeros(T + 1, np.float32)
    acc[1:] = 5.0  # 1 m/s^2 over the bicycle's 4: (1/4)^2 per step
    acc[0] = 9.0  # step 0 is the measured state, not a control: never charged
    np.testing.assert_allclose(raw_one(_traj(acceleration=acc), scene, cfg)["bounds"],
                               T / 16.0, rtol=1e-5)
    brake = np.full(T + 1, -10.0, np.float32)  # 2 under -8: (2/8)^2
    np.testing.assert_allclose(raw_one(_traj(acceleration=brake), scene, cfg)["bounds"],
                               T / 16.0, rtol=1e-5)
    kmax = cfg.max_curvature
    kap = np.full(T + 1, 1.5 * kmax, np.float32)  # curvature 50 % over, lat. acc. at v = 1
    lat = 1.0 * 1.5 * kmax
    want = T * (0.25 + max(lat - 4.0, 0.0) ** 2 / 16.0)
    np.testing.assert_allclose(raw_one(_traj(curvature=kap, speed=1.0), scene, cfg)["bounds"],
                               want, rtol=1e-5)
    # Lateral acceleration: 10 m/s on a 20 m radius = 5 m/s^2 > 4: (1/4)^2 per step.
    np.testing.assert_allclose(
        raw_one(_traj(curvature=0.05, speed=10.0), scene, cfg)["bounds"], T / 16.0, rtol=1e-4)
    # Bicycle rollouts of controls at (and beyond) the bounds pay no acceleration/curvature.
    controls = np.stack([np.full(T, 100.0), np.full(T, 1.0)], -1).astype(np.float32)
    traj = rollout_bicycle(np.array([0, 0, 0, 0.1, 0, 0], np.float32), controls)
    raw = raw_one(traj.replace(speed=jnp.zeros_like(traj.speed)), scene, cfg)
    assert float(raw["bounds"]) < 1e-8


def _leader_scene(x0=20.0, y0=0.0, v=5.0, ego_speed=15.0):
    """Straight lane, one actor at (x0, y0) moving at v along +x (all modes)."""
    scene = _place_actor(make_scene(0, speed=ego_speed), 0, x0, y0)
    pred = np.array(scene.predictions)
    pred[0, :, :, 0] = x0 + v * np.arange(1, T + 1) * 0.1
    return scene.replace(predictions=pred).observation


def _ego_plans(v0=15.0):
    state = np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0], np.float32)
    plans = {"keep": 0.0, "brake": -4.0, "accelerate": 2.0}
    controls = np.stack([np.stack([np.full(T, a), np.zeros(T)], -1) for a in plans.values()])
    return list(plans), rollout_bicycle(np.broadcast_to(state, (3, 6)),
                                        controls.astype(np.float32))


def test_headway_prefers_braking_behind_a_slow_leader():
    names, trajs = _ego_plans()
    raw = raw_many(trajs, _leader_scene(), DRIVE)
    h = dict(zip(names, np.asarray(raw["headway"]), strict=True))
    assert h["brake"] < h["keep"] < h["accelerate"]
    assert h["keep"] > 10.0
    # ... and the total driving cost too (the paper's cost prefers keeping speed here).
    total, _ = cost_many(trajs, _leader_scene(), DRIVE)
    assert names[int(np.argmin(np.asarray(total)))] == "brake"


def test_headway_zero_without_leader_in_lane():
    names, trajs = _ego_plans()
    # DRIVING_COST's cut-in hypothesis charges a slow car in the next lane a fraction of a
    # leader (tests/test_costs_headway.py); without it the next lane never pays.
    drive = dataclasses.replace(DRIVE, headway_adjacent_weight=0.0)
    for scene in (
        make_scene(0, speed=15.0).observation,  # nobody
        _leader_scene(y0=LANE),  # a slow car in the next lane
        _leader_scene(y0=-LANE),
        # A follower behind (-20 m: braking at -4 m/s^2 it does not reach the ego's rear
        # in 2 s; an actor overlapping the ego's box from behind pays, as a collision).
        _leader_scene(x0=-20.0, v=15.0),
        _leader_scene(x0=80.0, v=15.0),  # a leader far ahead (gap > v h + g_min)
    ):
        raw = raw_many(trajs, scene, drive)
        np.testing.assert_allclose(raw["headway"], 0.0, atol=1e-6)
    # A padded actor (mask False) sitting in the lane is ignored.
    pad = _leader_scene().replace(actor_mask=np.zeros(16, bool))
    np.testing.assert_allclose(raw_many(trajs, pad, DRIVE)["headway"], 0.0, atol=1e-6)


def test_headway_hand_case():
    # Ego standing at x = 0 (v = 0), actor 6 m ahead: gap = 6 - (4.8 + 4.5) / 2 = 1.35 m,
    # violation min_gap - gap = 0.65 m at every step, gate 1.
    scene = _leader_scene(x0=6.0, v=0.0, ego_speed=0.0)
    cfg = costs.CostConfig(w_headway=1.0, min_gap=2.0, time_headway=1.0)
    np.testing.assert_allclose(raw_one(_traj(), scene, cfg)["headway"], T * 0.65**2,
                               rtol=1e-4)
    # Moving at 3 m/s: violation 3 * 1 + 2 - 1.35 = 3.65 m.
    np.testing.assert_allclose(raw_one(_traj(speed=3.0), scene, cfg)["headway"],
                               T * 3.65**2, rtol=1e-4)


@pytest.fixture(scope="module")
def drive_case():
    rng = np.random.default_rng(3)
    scene = _random_lane_scene(rng)
    state = np.zeros((16, 4), np.float32)
    pred = np.zeros((16, 3, T, 3), np.float32)
    for a in range(8):
        x0, y0, v = rng.uniform(-10, 50), rng.choice([-LANE, 0.0, LANE]), rng.uniform(0, 15)
        for k in range(3):
            pred[a, k, :, 0] = x0 + v * np.arange(1, T + 1) * 0.1
            pred[a, k, :, 1] = y0 + (k - 1) * 0.5 * np.arange(1, T + 1) * 0.1
            pred[a, k, :, 2] = 0.05 * (k - 1)
    mask = np.zeros(16, bool)
    mask[:8] = True
    probs = np.zeros((16, 3), np.float32)
    probs[:8] = [0.5, 0.3, 0.2]
    size = np.zeros((16, 2), np.float32)
    size[:8] = (4.5, 1.8)
    obs = scene.replace(predictions=pred, prediction_probs=probs, actor_mask=mask,
                        actor_size=size, actor_state=state,
                        speed_limit=np.float32(7.0)).observation
    controls = np.stack([rng.uniform(-9, 5, (48, T)), rng.uniform(-0.3, 0.3, (48, T))], -1)
    v0 = np.float32(scene.history.speed[-1])
    trajs = rollout_bicycle(np.broadcast_to(np.array([0, 0, 0, v0, 0, 0], np.float32),
                                            (48, 6)), controls.astype(np.float32))
    # Unclipped accelerations/curvatures (as a Frenet candidate would have) for the bounds.
    trajs = trajs.replace(
        acceleration=trajs.acceleration.at[:, 1:].set(controls[..., 0]),
        curvature=trajs.curvature.at[:, 1:].set(np.tan(controls[..., 1]) / 2.8))
    return jax.tree_util.tree_map(jnp.asarray, obs), trajs


def test_driving_cost_batched_equals_vmap_reference(drive_case):
    obs, trajs = drive_case
    batched = raw_many(trajs, obs, DRIVE)
    ref = vmap_raw(trajs, obs, DRIVE)
    for k in costs.RAW_TERMS:
        np.testing.assert_allclose(batched[k], ref[k], rtol=1e-4, atol=1e-3, err_msg=k)
    for k in ("headway", "bounds", "speed_over", "speed_under", "obstacle"):
        assert float(jnp.max(ref[k])) > 0.0, k  # the case exercises every term
    total_b, terms_b = cost_many(trajs, obs, DRIVE)
    total_v, terms_v = jax.jit(jax.vmap(costs.planner_cost, in_axes=(0, None, None)),
                               static_argnums=2)(trajs, obs, DRIVE)
    np.testing.assert_allclose(total_b, total_v, rtol=1e-4, atol=1e-2)
    assert set(terms_b) == set(costs.TERMS)


def test_driving_gradients_finite_and_match_finite_differences():
    scene = _leader_scene(x0=14.0, v=6.0)
    scene = scene.replace(speed_limit=np.float32(10.0))
    traj = _traj(x=12.0 * TIME, y=0.3 * TIME, heading=0.03, speed=12.0 + TIME,
                 acceleration=4.5 + 0.5 * np.sin(6 * TIME), curvature=0.01 * np.cos(4 * TIME))
    cfg = costs.CostConfig(w_speed_over=0.5, w_speed_under=0.1, w_headway=0.1, w_bounds=10.0,
                           max_lateral_accel=1.0)
    raw = raw_one(traj, scene, cfg)
    for k in ("headway", "bounds", "speed_over"):
        assert float(raw[k]) > 0.0, k
    # Speed enters the driving terms: check it too.
    fn = jax.jit(lambda t: costs.planner_cost(t, scene, cfg)[0])
    grad = jax.jit(jax.grad(fn))(traj)
    for f in ("x", "y", "heading", "speed", "acceleration", "curvature"):
        assert np.all(np.isfinite(np.asarray(getattr(grad, f)))), f
    eps = 1e-2
    v = np.random.default_rng(0).normal(size=T + 1).astype(np.float32)
    num = (float(fn(traj.replace(speed=traj.speed + eps * v)))
           - float(fn(traj.replace(speed=traj.speed - eps * v)))) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(grad.speed * v)), num, rtol=3e-2)
    _directional_check(fn, traj, seed=2, eps=1e-2)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a + 0.05]), traj)
    _directional_check(lambda t: jnp.sum(costs.batched_planner_cost(t, scene, cfg)[0]), batch,
                       seed=3, eps=1e-2)


# ---------------------------------------------------------------------- road term

ROAD = costs.CostConfig(w_road=1.0, road_half_width=1.0)


def test_road_term_hand_case_outside_the_outermost_lane_only():
    # Left lane at y = +3.6 (no right lane). Driving at y = -2 (right of the current lane,
    # nothing there): 1 m beyond h = 1 m each step. At y = +5 (left of the left lane):
    # 0.4 m beyond. At y = +1.8 (between the two options) and y = +4.6: free.
    scene = _with_lanes(make_scene(0)).observation
    for y, excess in ((-2.0, 1.0), (5.0, 0.4), (1.8, 0.0), (4.6, 0.0), (0.0, 0.0)):
        raw = raw_one(_traj(x=10.0 * TIME, y=y, speed=10.0), scene, ROAD)
        np.testing.assert_allclose(raw["road"], T * excess**2, rtol=1e-4, atol=1e-6,
                                   err_msg=f"y={y}")
    # Without side lanes the current lane bounds both sides.
    raw = raw_one(_traj(x=10.0 * TIME, y=2.5, speed=10.0), make_scene(0).observation, ROAD)
    np.testing.assert_allclose(raw["road"], T * 1.5**2, rtol=1e-4)
    # Gain 0 (the paper's cost): not computed, 0; the weighted term is w_road * raw.
    off = _traj(x=10.0 * TIME, y=2.5, speed=10.0)
    assert float(raw_one(off, make_scene(0).observation, PAPER)["road"]) == 0.0
    _, terms = costs.planner_cost(off, make_scene(0).observation,
                                  dataclasses.replace(ROAD, w_road=3.0))
    np.testing.assert_allclose(terms["road"], 3.0 * T * 1.5**2, rtol=1e-4)
    assert "road" in costs.TERMS and DRIVE.w_road > 0.0


def test_road_term_beyond_the_end_of_a_side_lane():
    # A left lane that ends at x = 20: driving along it at y = 3.6, the steps past its
    # end are 2.6 m beyond the current lane's h = 1 m.
    scene = _with_lanes(make_scene(0), left_x=(-10.0, 20.0)).observation
    traj = _traj(x=10.0 + 15.0 * TIME, y=LANE, speed=15.0)
    _, _, road = costs._lane_terms(traj.xy, scene, 1.0)
    x = np.asarray(traj.x)
    np.testing.assert_allclose(np.asarray(road)[x <= 19.9], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(road)[x >= 20.1], (LANE - 1.0) ** 2, rtol=1e-4)


def test_road_term_keeps_the_planner_off_the_shoulder_past_a_slow_leader():
    # A slow leader 12 m ahead in the only lane (nothing left of it). Under the driving
    # cost without the road term, sidestepping it 3.5 m onto the laneless shoulder at
    # 10 m/s beats braking behind it (the issue-13 failure); with the road term braking wins.
    scene = _leader_scene(x0=12.0, v=2.0)
    u = np.clip(TIME / 1.2, 0.0, 1.0)
    y = 3.5 * u * u * (3 - 2 * u)
    swerve = _traj(x=10.0 * TIME, y=y, heading=np.arctan2(np.gradient(y), 1.0), speed=10.0)
    brake = np.stack([np.full(T, -6.0), np.zeros(T)], -1).astype(np.float32)
    stop = rollout_bicycle(jnp.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0]), jnp.asarray(brake))
    without = dataclasses.replace(DRIVE, w_road=0.0)
    cost = lambda t, c: float(costs.planner_cost(t, scene, c)[0])  # noqa: E731
    assert cost(swerve, without) < cost(stop, without)
    assert cost(stop, DRIVE) < cost(swerve, DRIVE)
    np.testing.assert_allclose(cost(stop, DRIVE), cost(stop, without), rtol=1e-6)


def test_road_term_batched_equals_reference_and_float64_loop():
    rng = np.random.default_rng(11)
    for _ in range(3):
        scene = _random_lane_scene(rng)
        obs = jax.tree_util.tree_map(jnp.asarray, scene.observation)
        trajs = _random_trajs(rng, 24, scene)
        batched = raw_many(trajs, obs, ROAD)
        ref = vmap_raw(trajs, obs, ROAD)
        np.testing.assert_allclose(batched["road"], ref["road"], rtol=1e-5, atol=1e-4)
        want = _numpy_lane_terms(np.asarray(trajs.xy), np.asarray(obs.lanes),
                                 np.asarray(obs.lanes_mask), 1.0)[2][:, 1:].sum(-1)
        assert np.max(want) > 1.0 and np.min(want) == 0.0  # both regimes exercised
        np.testing.assert_allclose(batched["road"], want, rtol=2e-4, atol=2e-3)


def test_road_gradient_matches_finite_differences():
    # Drifting out past the right edge of the only lane (y from -0.5 to -3.5).
    scene = make_scene(0).observation
    traj = _traj(x=10.0 * TIME, y=-0.5 - 1.5 * TIME, heading=-0.15, speed=10.0,
                 acceleration=0.3 * np.sin(5 * TIME), curvature=0.005 * np.cos(3 * TIME))
    assert float(raw_one(traj, scene, ROAD)["road"]) > 1.0
    # The road term alone (other gains 0): a full driving cost of several hundred would
    # drown a 1e-2 central difference in float32 rounding.
    cfg = costs.CostConfig(w_progress=0.0, w_centerline=0.0, w_obstacle=0.0, w_jerk=0.0,
                           w_twist=0.0, w_road=10.0)
    fn = jax.jit(lambda t: costs.planner_cost(t, scene, cfg)[0])
    grad = jax.jit(jax.grad(jax.jit(lambda t: costs.planner_cost(t, scene, DRIVE)[0])))(traj)
    road = jax.jit(lambda t: costs.cost_terms_raw(t, scene, ROAD)["road"])
    g_road = jax.jit(jax.grad(road))(traj)
    eps = 1e-2
    v = np.random.default_rng(4).normal(size=T + 1).astype(np.float32)
    num = (float(road(traj.replace(y=traj.y + eps * v)))
           - float(road(traj.replace(y=traj.y - eps * v)))) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(g_road.y * v)), num, rtol=1e-2)
    g = np.asarray(g_road.y)  # descent (-g) pushes back towards the lane (+y)
    assert np.all(g <= 0.0) and np.all(g[-10:] < 0.0)
    for f in ("x", "y", "heading", "speed", "acceleration", "curvature"):
        assert np.all(np.isfinite(np.asarray(getattr(grad, f)))), f  # the driving cost's
    _directional_check(fn, traj, seed=5, eps=1e-2)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a - 0.2]), traj)
    _directional_check(lambda t: jnp.sum(costs.batched_planner_cost(t, scene, cfg)[0]), batch,
                       seed=6, eps=1e-2)
