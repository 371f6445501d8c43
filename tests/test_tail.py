"""The closed-loop tail: continued predictions and lanes, the IDM / lane-tracking rollout
against hand-derived values, and what it changes in the planner's ranking."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.costs import DRIVING_COST, batched_planner_cost
from flowplan_jax.dynamics import BicycleConfig, initial_state_from
from flowplan_jax.fallbacks import FallbackConfig
from flowplan_jax.geometry import project_to_centerline
from flowplan_jax.observation import make_scene
from flowplan_jax.planner import PlannerConfig, plan_jit
from flowplan_jax.refine import RefineConfig
from flowplan_jax.tail import (
    TailConfig,
    extend_lanes,
    extend_predictions,
    rollout_tail,
    tail_cost,
    tail_observation,
)
from flowplan_jax.types import DT, Trajectory

LANE = 3.6
# Compiled once per shape and config for the whole module (eager scans recompile per call).
_rollout_tail = jax.jit(rollout_tail, static_argnums=(2, 3))
_tail_cost = jax.jit(tail_cost, static_argnums=(2, 3))


def _road_scene(speed: float, actors=None, left: bool = True, speed_limit: float = 0.0):
    """Straight road along +x: the ego's lane y = 0, optionally a left lane y = 3.6."""
    t = np.arange(-30, 1) * DT
    hist = np.stack([t * speed, np.zeros_like(t), np.zeros_like(t), np.full_like(t, speed)], 1)
    route = np.stack([np.linspace(-50.0, 400.0, 200), np.zeros(200)], 1)
    lanes = [route + np.array([0.0, LANE])] if left else None
    sizes = None if actors is None else np.tile([[5.0, 2.0]], (len(actors), 1))
    return make_scene(hist, route, None if actors is None else np.asarray(actors), sizes,
                      lanes=lanes, speed_limit=speed_limit)


def _states(rows):
    """`(N, 6)` states (x, y, heading, speed, accel, curvature) from (x, y, speed) rows."""
    rows = np.asarray(rows, np.float32)
    z = np.zeros(len(rows), np.float32)
    return jnp.asarray(np.stack([rows[:, 0], rows[:, 1], z, rows[:, 2], z, z], 1))


def test_extend_predictions_continues_each_mode_at_its_last_velocity():
    obs = _road_scene(20.0, actors=[[30.0, 0.0, 0.0, 15.0]])
    ext = np.asarray(extend_predictions(obs, 5))
    assert ext.shape == (obs.num_actors, 3, 5, 3)
    pred = np.asarray(obs.predictions)
    # Mode 0 (constant velocity): x = 30 + 15 (T + j) dt exactly.
    t = (pred.shape[2] + np.arange(1, 6)) * DT
    np.testing.assert_allclose(ext[0, 0, :, 0], 30.0 + 15.0 * t, rtol=1e-5)
    np.testing.assert_allclose(ext[0, 0, :, 1], 0.0, atol=1e-5)
    # Every mode: the last predicted step repeated (hand: last + j * (last - previous)).
    step = pred[0, :, -1, :2] - pred[0, :, -2, :2]
    for j in range(5):
        np.testing.assert_allclose(ext[0, :, j, :2], pred[0, :, -1, :2] + (j + 1) * step,
                                   rtol=1e-5, atol=1e-4)
    # Padding stays zero.
    assert np.all(ext[1:] == 0.0)


def test_extend_lanes_continues_open_lanes_and_keeps_ending_ones():
    p = 8
    lane = np.stack([np.arange(p) * 2.0, np.zeros(p)], 1).astype(np.float32)
    lanes = np.stack([lane, lane + [0.0, LANE], lane - [0.0, LANE]]).astype(np.float32)
    masks = np.ones((3, p), bool)
    masks[2, 5:] = False  # the right lane ends inside the window
    out = np.asarray(extend_lanes(jnp.asarray(lanes), jnp.asarray(masks), 100.0))
    np.testing.assert_allclose(out[0, -1], [14.0 + 100.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(out[1, -1], [114.0, LANE], atol=1e-4)
    np.testing.assert_array_equal(out[2], lanes[2])
    np.testing.assert_array_equal(out[:, :-1], lanes[:, :-1])
    # A point past the old end of the left lane now projects inside it, at its true s, d.
    s, d = project_to_centerline(jnp.array([60.0, LANE + 0.5]), out[1], masks[1])
    np.testing.assert_allclose([float(s), float(d)], [60.0, 0.5], atol=1e-4)


def test_free_road_tail_is_idm_free_acceleration_and_tracks_the_nearest_lane():
    obs = tail_observation(_road_scene(10.0), TailConfig(steps=30))
    cfg = TailConfig(steps=30)
    v0 = min(DRIVING_COST.default_speed_limit, DRIVING_COST.desired_speed)
    finals = _states([[20.0, 0.8, 20.0], [20.0, 2.6, 12.0]])  # 0.8 m off; nearer the left lane
    tails = _rollout_tail(finals, obs, DRIVING_COST, cfg)
    assert tails.x.shape == (2, 31)
    np.testing.assert_array_equal(np.asarray(tails.stack()[:, 0]), np.asarray(finals))
    # First step: a = a_max (1 - (v / v0)^4), no leader (hand-derived).
    for i, v in enumerate((20.0, 12.0)):
        a = cfg.idm_max_accel * (1.0 - (v / v0) ** 4)
        np.testing.assert_allclose(float(tails.acceleration[i, 1]), a, rtol=1e-5)
        np.testing.assert_allclose(float(tails.speed[i, 1]), v + a * DT, rtol=1e-5)
    # Speeds rise monotonically towards v0 and never pass it.
    speed = np.asarray(tails.speed)
    assert np.all(np.diff(speed, axis=1) > 0) and np.all(speed < v0)
    # Lateral: the first converges to y = 0, the second to the left lane's y = 3.6,
    # monotonically, without crossing the centre.
    y = np.asarray(tails.y)
    assert abs(y[0, -1]) < 0.1 and np.all(np.diff(np.abs(y[0])) <= 1e-5)
    assert abs(y[1, -1] - LANE) < 0.1 and np.all(np.diff(np.abs(y[1] - LANE)) <= 1e-5)


def test_tail_brakes_behind_a_predicted_leader_by_the_idm_formula():
    lead_x, lead_v = 45.0, 12.0  # within the observation's actor radius (50 m)
    cfg = TailConfig(steps=20)
    scene = _road_scene(20.0, actors=[[lead_x, 0.0, 0.0, lead_v]])
    obs = tail_observation(scene, cfg)
    ego_x, v = 30.0, 20.0
    tails = _rollout_tail(_states([[ego_x, 0.0, v], [ego_x, LANE, v]]), obs, DRIVING_COST, cfg)
    # The leader's most likely mode (constant velocity) at the tail's step 0, i.e. t = T dt.
    t_end = scene.predictions.shape[2] * DT
    half_lengths = 0.5 * (float(scene.ego_size[0]) + 5.0)
    gap = lead_x + lead_v * t_end - ego_x - half_lengths  # bumper to bumper
    v0 = min(DRIVING_COST.default_speed_limit, DRIVING_COST.desired_speed)
    s_star = cfg.idm_min_gap + v * cfg.idm_time_headway + v * (v - lead_v) / (
        2.0 * np.sqrt(cfg.idm_max_accel * cfg.idm_comfort_decel))
    a = cfg.idm_max_accel * (1.0 - (v / v0) ** cfg.idm_delta - (s_star / gap) ** 2)
    a = max(a, BicycleConfig().min_accel)
    np.testing.assert_allclose(float(tails.acceleration[0, 1]), a, rtol=1e-4)
    assert a < -1.0  # the leader matters
    # In the left lane nobody leads: free-road acceleration.
    np.testing.assert_allclose(float(tails.acceleration[1, 1]),
                               cfg.idm_max_accel * (1.0 - (v / v0) ** 4), rtol=1e-5)
    # Following never drives into the leader (constant-velocity mode).
    lead_xs = lead_x + lead_v * (t_end + np.arange(21) * DT)
    assert np.all(lead_xs - np.asarray(tails.x[0]) > half_lengths)


def _two_candidates(obs, keep_speed: float, change_speed: float) -> Trajectory:
    """A keep-lane and a lane-change candidate (straight-line geometry, 2 s)."""
    t = np.arange(21, dtype=np.float32) * DT
    v = obs.history.speed[-1]
    rows = []
    for end_v, end_y in ((keep_speed, 0.0), (change_speed, LANE)):
        acc = (end_v - v) / 2.0
        x = v * t + 0.5 * acc * t**2
        y = end_y * (3 * (t / 2.0) ** 2 - 2 * (t / 2.0) ** 3)
        rows.append(np.stack([x, y, np.zeros_like(t), v + acc * t, np.full_like(t, acc),
                              np.zeros_like(t)], -1))
    return Trajectory.from_stacked(jnp.asarray(np.stack(rows), jnp.float32))


def test_tail_prices_the_free_lane_that_a_lane_change_buys():
    # Following a 20 m/s leader 1.5 s ahead, with a free left lane and v_des = 29 m/s.
    obs = _road_scene(20.0, actors=[[35.0, 0.0, 0.0, 20.0]])
    cands = _two_candidates(obs, keep_speed=20.0, change_speed=20.0)
    cfg = TailConfig(steps=20)
    tail = np.asarray(_tail_cost(cands, obs, DRIVING_COST, cfg))
    # Independent check of the mechanism: the keep-lane tail stays at the leader's pace, the
    # lane-change tail accelerates, so the tail alone favours the lane change.
    tails = _rollout_tail(initial_state_from(cands, -1), tail_observation(obs, cfg),
                          DRIVING_COST, cfg)
    assert float(tails.speed[0, -1]) < 20.5 < float(tails.speed[1, -1])
    assert tail[1] < tail[0] - 1.0
    # steps = 0 is no tail at all.
    np.testing.assert_array_equal(
        np.asarray(tail_cost(cands, obs, DRIVING_COST, TailConfig())), 0.0)
    # The tail's cost is the planner cost of the tail (no jerk, twist, bounds): its progress
    # continues the plan's along the current lane.
    tobs = tail_observation(obs, cfg)
    gains = dataclasses.replace(DRIVING_COST, w_jerk=0.0, w_twist=0.0, w_bounds=0.0)
    _, terms = jax.jit(batched_planner_cost, static_argnums=2)(tails, tobs, gains)
    np.testing.assert_allclose(np.asarray(terms["progress"]),
                               -(np.asarray(tails.x[:, -1]) - np.asarray(tails.x[:, 0])),
                               rtol=1e-4)


def test_planner_with_tail_adds_the_tail_cost_to_the_ranking():
    obs = _road_scene(20.0, actors=[[35.0, 0.0, 0.0, 20.0]])
    # The fallback planner (five lane-keeping candidates at different accelerations) keeps
    # the two compiles small; the tail is added to every candidate alike.
    base = PlannerConfig(sampler="fallback", num_samples=1, cost=DRIVING_COST,
                         fallback=FallbackConfig(lane_accels=(-3.0, -1.0, 1.5)),
                         return_candidates=True)
    with_tail = dataclasses.replace(base, tail=TailConfig(steps=20))
    key = jax.random.PRNGKey(0)
    p0 = plan_jit(None, obs, key, base)
    p1 = plan_jit(None, obs, key, with_tail)
    np.testing.assert_array_equal(np.asarray(p0.candidates.x), np.asarray(p1.candidates.x))
    extra = _tail_cost(p0.candidates, obs, DRIVING_COST, with_tail.tail)
    np.testing.assert_allclose(np.asarray(p1.candidate_costs),
                               np.asarray(p0.candidate_costs) + np.asarray(extra),
                               rtol=1e-4, atol=1e-3)
    assert int(p1.index) == int(np.argmin(np.asarray(p1.candidate_costs)))
    # cost_terms stay the plan's own 2 s terms.
    own = jax.jit(batched_planner_cost, static_argnums=2)(p1.trajectory[None], obs,
                                                         DRIVING_COST)[1]
    for k, v in p1.cost_terms.items():
        np.testing.assert_allclose(float(v), float(own[k][0]), rtol=1e-4, atol=1e-4)


def test_tail_config_is_checked():
    with pytest.raises(ValueError, match="TailConfig.steps"):
        TailConfig(steps=-1)
    with pytest.raises(ValueError, match="TailConfig.idm_comfort_decel"):
        TailConfig(idm_comfort_decel=0.0)
    with pytest.raises(ValueError, match="tail and refine"):
        PlannerConfig(tail=TailConfig(steps=20), refine=RefineConfig(steps=3))
