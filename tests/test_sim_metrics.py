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
    # steps 8..16 have |d| = 2.0 .. 4.0 > 1.8 (step 7: 1.75): 9 of 16 steps.
    np.testing.assert_allclose(out["off_route_fraction"], 9 / 16, rtol=1e-6)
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
