"""Closed-loop metrics on hand-built episodes (straight road along +x, hand-derived values)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from flowplan_jax.sim import metrics as M
from flowplan_jax.sim.replay import YAW_STEPS, Episode, Rollout

S, T, M_ACT = 20, 20, 2
DT = 0.1


def straight_states(speed: float, steps: int, y: np.ndarray | float = 0.0) -> np.ndarray:
    """`(steps+1, 6)` states along +x at constant speed from the origin."""
    t = np.arange(steps + 1) * DT
    out = np.zeros((steps + 1, 6), np.float32)
    out[:, 0] = speed * t
    out[:, 1] = y
    out[:, 3] = speed
    return out


def make_episode(length: int = S, actors: list[tuple] | None = None) -> Episode:
    """Ego logged at 10 m/s along +x; actors: (x0, y0, heading, speed) constant velocity."""
    g = YAW_STEPS + S + T
    xyh = np.zeros((M_ACT, g, 3), np.float32)
    speed = np.zeros((M_ACT, g), np.float32)
    present = np.zeros((M_ACT, g), bool)
    size = np.zeros((M_ACT, 2), np.float32)
    t = (np.arange(g) - (YAW_STEPS - 1)) * DT  # column Y-1 is t0
    for i, (x0, y0, th, v) in enumerate(actors or []):
        xyh[i, :, 0] = x0 + v * t * np.cos(th)
        xyh[i, :, 1] = y0 + v * t * np.sin(th)
        xyh[i, :, 2] = th
        speed[i] = v
        present[i] = True
        size[i] = (4.0, 2.0)
    route = np.zeros((64, 2), np.float32)
    route[:, 0] = np.arange(64) * 5.0 - 20.0
    return Episode(
        history_states=np.zeros((T + 1, 6), np.float32),
        history_controls=np.zeros((T, 2), np.float32),
        expert_states=straight_states(12.0, S + T),
        expert_controls=np.zeros((S + T, 2), np.float32),
        expert_valid=np.arange(S + T + 1) <= length,
        step_valid=np.arange(S) < length,
        ego_size=np.array([4.0, 2.0], np.float32),
        route=route,
        route_mask=np.ones((64,), bool),
        actor_xyh=xyh,
        actor_speed=speed,
        actor_present=present,
        actor_size=size,
    )


def make_rollout(states: np.ndarray, fallback: np.ndarray | None = None) -> Rollout:
    fb = np.zeros((S,), bool) if fallback is None else fallback
    return Rollout(
        states=states.astype(np.float32),
        controls=np.zeros((S, 2), np.float32),
        is_fallback=fb,
        cost=np.zeros((S,), np.float32),
        plans=np.zeros((S, T + 1, 2), np.float32),
    )


def test_head_on_collision_fires_at_the_right_time():
    # Ego at 10 m/s from x = 0, actor at 10 m/s towards -x from x = 30.1: centre gap
    # 30.1 - 20 t; 4 m boxes touch at gap 4 m, t = 1.305 s, so the first overlapping
    # 0.1 s step is t = 1.4 s (gap 2.1 m); at 1.3 s the gap is 4.1 m. They overlap while
    # |gap| <= 4 m, t in [1.305, 1.705] s: steps 14..17.
    ep = make_episode(actors=[(30.1, 0.0, np.pi, 10.0), (0.0, 3.0, 0.0, 10.0)])
    roll = make_rollout(straight_states(10.0, S))
    out = M.episode_metrics(roll, ep)
    assert bool(out["collision"])
    np.testing.assert_allclose(float(out["collision_time"]), 1.4, atol=1e-6)
    hits = np.asarray(M.collisions(roll.states, ep, ep.step_valid))
    np.testing.assert_array_equal(np.flatnonzero(hits), np.arange(13, 17))


def test_passing_neighbour_does_not_collide():
    # The neighbour drives alongside 3 m to the left: the 2 m wide boxes stay 1 m apart.
    ep = make_episode(actors=[(0.0, 3.0, 0.0, 10.0), (-8.0, 0.0, 0.0, 10.0)])
    out = M.episode_metrics(make_rollout(straight_states(10.0, S)), ep)
    assert not bool(out["collision"])
    assert float(out["collision_time"]) == -1.0


def test_collision_after_the_log_ends_is_not_counted():
    ep = make_episode(length=13, actors=[(30.1, 0.0, np.pi, 10.0)])  # first hit at step 14
    out = M.episode_metrics(make_rollout(straight_states(10.0, S)), ep)
    assert not bool(out["collision"])
    ep = make_episode(length=14, actors=[(30.1, 0.0, np.pi, 10.0)])
    assert bool(M.episode_metrics(make_rollout(straight_states(10.0, S)), ep)["collision"])


def test_expert_collision_uses_the_logged_track():
    # The logged ego (12 m/s) reaches the standing car at x = 20 (gap <= 4 m at x >= 16,
    # t >= 1.333 s -> step 14); a simulated ego at 5 m/s stops short of it (x <= 10 + 2).
    ep = make_episode(actors=[(20.0, 0.0, 0.0, 0.0)])
    out = M.episode_metrics(make_rollout(straight_states(5.0, S)), ep)
    assert bool(out["expert_collision"])
    assert not bool(out["collision"])


def test_route_progress_smoothness_and_fallback_metrics():
    length = 16
    ep = make_episode(length=length)
    states = straight_states(10.0, S, y=0.25 * np.arange(S + 1))  # |d| = 0.25 k
    states[:, 4] = np.tile([0.0, 1.0], S)[: S + 1]  # |da| = 1 every step
    states[:, 5] = 0.01  # v^2 kappa = 1 m/s^2
    fb = np.zeros((S,), bool)
    fb[[2, 5, 17, 19]] = True  # 17 and 19 are past the log (16 steps)
    out = jax.tree_util.tree_map(float, M.episode_metrics(make_rollout(states, fb), ep))
    assert out["off_route"] == 1.0
    np.testing.assert_allclose(out["max_abs_offset"], 0.25 * length, rtol=1e-5)
    # Threshold 1.8 + 0.5 m: steps 10..16 have |d| = 2.5 .. 4.0 > 2.3 (step 9: 2.25): 7 of 16.
    np.testing.assert_allclose(out["off_route_fraction"], 7 / 16, rtol=1e-6)
    np.testing.assert_allclose(out["progress"], 10.0 * length * DT, rtol=1e-5)
    np.testing.assert_allclose(out["expert_progress"], 12.0 * length * DT, rtol=1e-5)
    np.testing.assert_allclose(out["progress_ratio"], 10.0 / 12.0, rtol=1e-5)
    np.testing.assert_allclose(out["jerk"], 1.0 / DT, rtol=1e-5)
    np.testing.assert_allclose(out["lateral_acceleration"], 1.0, rtol=1e-5)
    assert out["num_fallbacks"] == 2.0
    np.testing.assert_allclose(out["fallback_fraction"], 2 / 16, rtol=1e-6)
    np.testing.assert_allclose(out["duration"], 1.6, rtol=1e-6)
    np.testing.assert_allclose(out["mean_speed"], 10.0, rtol=1e-6)


def test_batch_and_aggregate_match_per_episode():
    eps = [
        make_episode(actors=[(30.1, 0.0, np.pi, 10.0)]),
        make_episode(length=10),
        make_episode(actors=[(0.0, 3.0, 0.0, 10.0)]),
    ]
    rolls = [make_rollout(straight_states(v, S)) for v in (10.0, 0.0, 8.0)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: np.stack(a), *xs)  # noqa: E731
    batch = M.batch_metrics(stack(rolls), stack(eps))
    for i, (r, e) in enumerate(zip(rolls, eps, strict=True)):
        one = M.episode_metrics(r, e)
        for k, v in one.items():
            np.testing.assert_allclose(batch[k][i], np.asarray(v), rtol=1e-6, err_msg=k)
    agg = M.aggregate(batch)
    assert agg["episodes"] == 3.0
    np.testing.assert_allclose(agg["collision_rate"], 1 / 3)
    np.testing.assert_allclose(agg["collision_time_mean"], 1.4, atol=1e-6)
    # The standing ego made no progress: ratio 0 (still defined, the expert moved).
    np.testing.assert_allclose(agg["progress_ratio_mean"], (10 / 12 + 0.0 + 8 / 12) / 3, rtol=1e-5)
    assert agg["steps"] == 20 + 10 + 20
    for v in batch.values():
        assert np.all(np.isfinite(v))


def test_aggregate_rejects_empty():
    with pytest.raises(ValueError, match="no episodes"):
        M.aggregate({"collision": np.zeros((0,), bool)})


def with_side_lanes(ep: Episode, left: bool = True, right: bool = False) -> Episode:
    """Straight side lanes 3.6 m to the left / right of the route (as the map gives them)."""
    side = np.stack([ep.route + np.array([0.0, 3.6], np.float32),
                     ep.route - np.array([0.0, 3.6], np.float32)])
    mask = np.stack([np.full(ep.route_mask.shape, left), np.full(ep.route_mask.shape, right)])
    return ep.replace(side_routes=np.where(mask[..., None], side, 0.0).astype(np.float32),
                      side_routes_mask=mask)


def lane_change_states(y_target: float, start: int, over: int) -> np.ndarray:
    """10 m/s along +x, moving linearly from y = 0 to `y_target` over steps start..start+over."""
    y = np.clip((np.arange(S + 1) - start) / over, 0.0, 1.0) * y_target
    return straight_states(10.0, S, y=y)


def test_lane_change_into_a_side_lane_is_counted_and_stays_on_route():
    ep = with_side_lanes(make_episode())
    out = M.episode_metrics(make_rollout(lane_change_states(3.6, 2, 6)), ep)
    # Nearest lane flips to the left lane at y > 1.8 (step 6) and is held to step 20.
    assert int(out["lane_changes"]) == 1
    assert not bool(out["off_route"])
    np.testing.assert_allclose(float(out["max_abs_offset"]), 1.8, atol=1e-5)
    # Without the side lane the same drive is off route (3.6 > 2.3 m from the route).
    plain = M.episode_metrics(make_rollout(lane_change_states(3.6, 2, 6)), make_episode())
    assert bool(plain["off_route"]) and int(plain["lane_changes"]) == 0
    # Towards the right with only a left lane known: off route too.
    out = M.episode_metrics(make_rollout(lane_change_states(-3.6, 2, 6)), ep)
    assert bool(out["off_route"])


def test_lane_change_needs_to_be_held_for_one_second():
    ep = with_side_lanes(make_episode(), right=True)
    # Over to the left at step 5 (y > 1.8 from step 5), back at step 12: held 7 steps < 10.
    y = np.where((np.arange(S + 1) >= 5) & (np.arange(S + 1) < 12), 3.6, 0.0)
    out = M.episode_metrics(make_rollout(straight_states(10.0, S, y=y)), ep)
    assert int(out["lane_changes"]) == 0
    # Held from step 5 to the end (16 steps): one change; left then right: two.
    y = np.where(np.arange(S + 1) >= 5, 3.6, 0.0)
    assert int(M.episode_metrics(make_rollout(straight_states(10.0, S, y=y)), ep)
               ["lane_changes"]) == 1
    np.testing.assert_array_equal(
        np.asarray(M.lane_changes(np.array([0] * 3 + [1] * 10 + [0] * 10),
                                  np.ones(23, bool), 10)), 2)
    # A change held only past the end of the log does not count.
    valid = np.arange(23) < 15
    np.testing.assert_array_equal(
        np.asarray(M.lane_changes(np.array([0] * 8 + [1] * 15), valid, 10)), 0)


def test_collisions_use_the_rollouts_vehicles_when_given():
    ep = make_episode(actors=[(30.1, 0.0, np.pi, 10.0)])
    roll = make_rollout(straight_states(10.0, S))
    assert bool(M.episode_metrics(roll, ep)["collision"])
    moved = ep.actor_xyh.copy()
    moved[..., 1] += 5.0  # the simulated vehicle went elsewhere
    roll = roll.replace(actor_xyh=moved, actor_speed=ep.actor_speed,
                        actor_present=ep.actor_present)
    out = M.episode_metrics(roll, ep)
    assert not bool(out["collision"])
    # The noise floor stays the logged ego against the log (it meets the logged car).
    assert bool(out["expert_collision"])
