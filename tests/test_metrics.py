"""Tests for `flowplan_jax.metrics`: hand-derived values on small hand-built scenes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.dynamics import BicycleConfig, rollout_bicycle
from flowplan_jax.metrics import (
    average_jerk,
    average_lateral_acceleration,
    best_of_n_curve,
    collision_at,
    planning_metrics,
    progress,
)
from flowplan_jax.types import DT, Scene, Trajectory

T, A, K, P, H = 20, 4, 3, 32, 20


def traj_from(x=None, y=None, heading=None, speed=None, accel=None, curv=None, n=T + 1):
    def f(v):
        return np.zeros(n, np.float32) if v is None else np.asarray(v, np.float32)

    return Trajectory(f(x), f(y), f(heading), f(speed), f(accel), f(curv))


def make_scene(actors=(), centerline=None) -> Scene:
    """`actors`: list of (future (T, 3), size (2,), future_mask (T,) or None, valid)."""
    zeros = traj_from(n=H + 1)
    if centerline is None:
        centerline = np.stack([np.linspace(-20, 100, P), np.zeros(P)], -1)
    fut = np.zeros((A, T, 3), np.float32)
    size = np.zeros((A, 2), np.float32)
    amask = np.zeros(A, bool)
    fmask = np.zeros((A, T), bool)
    probs = np.zeros((A, K), np.float32)
    for i, (f, s, m, valid) in enumerate(actors):
        fut[i], size[i], amask[i] = f, s, valid
        fmask[i] = (np.ones(T, bool) if m is None else m) & valid
        probs[i] = 1.0 / K if valid else 0.0
    scene = Scene.from_fields(
        history=zeros,
        history_controls=np.zeros((H, 2), np.float32),
        ego_size=np.array([4.8, 1.9], np.float32),
        centerline=np.asarray(centerline, np.float32),
        centerline_mask=np.ones(len(centerline), bool),
        actor_state=np.zeros((A, 4), np.float32),
        actor_size=size,
        actor_mask=amask,
        predictions=np.zeros((A, K, T, 3), np.float32),
        prediction_probs=probs,
        actor_future=fut,
        actor_future_mask=fmask,
        expert=traj_from(),
        expert_controls=np.zeros((T, 2), np.float32),
    )
    scene.validate()
    return scene


def ego_straight(speed=10.0, y=0.0):
    t = np.arange(T + 1) * DT
    return traj_from(x=speed * t, y=np.full(T + 1, y), speed=np.full(T + 1, speed))


def parked(x, y, heading=0.0, size=(4.5, 1.8), mask=None, valid=True):
    fut = np.tile(np.array([x, y, heading], np.float32), (T, 1))
    return (fut, np.asarray(size, np.float32), mask, valid)


def test_average_jerk_known_profile():
    accel = np.zeros(T + 1)
    accel[:5] = [0.5, 1.5, 3.5, 3.5, 0.5]  # |diffs| 1, 2, 0, 3, 0.5, then zeros
    traj = traj_from(accel=accel)
    np.testing.assert_allclose(average_jerk(traj), (1 + 2 + 0 + 3 + 0.5) / T / DT, rtol=1e-6)
    # Batched: a linear ramp a = c * t has jerk exactly c everywhere.
    ramp = Trajectory.from_stacked(
        np.stack(
            [np.zeros((3, T + 1))] * 4
            + [np.outer([1.0, -2.0, 0.5], np.arange(T + 1) * DT), np.zeros((3, T + 1))],
            -1,
        ).astype(np.float32)
    )
    np.testing.assert_allclose(average_jerk(ramp), [1.0, 2.0, 0.5], rtol=1e-5)


def test_lateral_acceleration_constant_turn():
    cfg = BicycleConfig()
    v, steer = 12.0, 0.08
    controls = np.tile(np.array([0.0, steer], np.float32), (T, 1))
    traj = rollout_bicycle(np.array([0, 0, 0, v, 0, 0], np.float32), controls, cfg)
    expected = v**2 * np.tan(steer) / cfg.wheelbase
    np.testing.assert_allclose(average_lateral_acceleration(traj), expected, rtol=1e-5)
    # Only steps 1..T count: step 0's measured curvature is ignored; signs do not cancel.
    curv = np.r_[5.0, np.where(np.arange(T) % 2 == 0, 0.01, -0.01)]
    zig = traj_from(speed=np.full(T + 1, 10.0), curv=curv)
    np.testing.assert_allclose(average_lateral_acceleration(zig), 1.0, rtol=1e-5)


def test_progress_straight_and_backwards():
    scene = make_scene()
    np.testing.assert_allclose(progress(ego_straight(7.5, y=1.2), scene), 15.0, rtol=1e-5)
    back = traj_from(x=-np.arange(T + 1) * 0.5)
    np.testing.assert_allclose(progress(back, scene), -10.0, rtol=1e-5)
    # Lateral motion only: no progress.
    side = traj_from(y=np.linspace(0, 3.5, T + 1))
    np.testing.assert_allclose(progress(side, scene), 0.0, atol=1e-5)


def test_progress_on_an_l_shaped_centerline():
    leg = np.linspace(0, 30, P // 2)
    cl = np.concatenate([np.stack([leg, 0 * leg], -1), np.stack([30 + 0 * leg, leg], -1)[1:]])
    cl = np.concatenate([cl, cl[-1:] + [[0.0, 1.0]]])  # P points
    scene = make_scene(centerline=cl)
    # From (20, 0.5) to (29.5, 10): s from 20 to 30 + 10.
    traj = traj_from(x=np.linspace(20, 29.5, T + 1), y=np.linspace(0.5, 10, T + 1))
    np.testing.assert_allclose(progress(traj, scene), 20.0, rtol=1e-5)


def test_collision_times_hand_derived():
    # Ego: 10 m/s along x, length 4.8. Parked car at x = 12, length 4.5: touching when the
    # ego's front 10 t + 2.4 reaches 12 - 2.25, i.e. t >= 0.735 s -> first hit at step 8.
    scene = make_scene([parked(12.0, 0.0)])
    hits = collision_at(ego_straight(), scene)
    np.testing.assert_array_equal(hits, [False, True, True, True])
    hits = collision_at(ego_straight(), scene, times=(0.7, 0.8))
    np.testing.assert_array_equal(hits, [False, True])


def test_collision_separated_masked_and_transient():
    ego = ego_straight()
    # Adjacent lane (3.7 m apart, widths 1.9 and 1.8): never.
    assert not np.any(collision_at(ego, make_scene([parked(12.0, 3.7)])))
    # Same car but padded (actor_mask False): ignored.
    assert not np.any(collision_at(ego, make_scene([parked(12.0, 0.0, valid=False)])))
    # Recorded only for steps 1..5 (then unknown): no logged overlap.
    mask = np.arange(T) < 5
    assert not np.any(collision_at(ego, make_scene([parked(12.0, 0.0, mask=mask)])))
    # A crossing car that overlaps only at step 3 (t = 0.3 s): collided from 0.5 s on.
    fut = np.tile(np.array([30.0, 30.0, np.pi / 2], np.float32), (T, 1))
    fut[2] = [3.0, 0.0, np.pi / 2]
    scene = make_scene([parked(12.0, 3.7), (fut, np.array([4.5, 1.8]), None, True)])
    np.testing.assert_array_equal(collision_at(ego, scene), [True] * 4)
    np.testing.assert_array_equal(collision_at(ego, scene, times=(0.2, 0.3)), [False, True])


def test_collision_batched_and_vmapped_over_scenes():
    scene_a = make_scene([parked(12.0, 0.0)])
    scene_b = make_scene([parked(12.0, 3.7)])
    stacked = jnp.stack([ego_straight().stack(), ego_straight(y=3.7).stack()])
    plans = Trajectory.from_stacked(stacked)
    got = collision_at(plans, scene_a)
    assert got.shape == (2, 4)
    np.testing.assert_array_equal(got, [[False, True, True, True], [False] * 4])
    scenes = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), scene_a, scene_b)
    got = jax.jit(jax.vmap(collision_at))(plans, scenes)
    np.testing.assert_array_equal(got, [[False, True, True, True], [False, True, True, True]])


def test_collision_bad_times_raise():
    scene = make_scene([parked(12.0, 0.0)])
    for times in [(0.0,), (2.1,), (0.55,)]:
        with pytest.raises(ValueError, match="collision_at"):
            collision_at(ego_straight(), scene, times=times)


def test_best_of_n_curve():
    costs = np.array([5.0, 3.0, 4.0, 1.0, 2.0], np.float32)
    np.testing.assert_array_equal(best_of_n_curve(costs, (1, 2, 3, 4, 5)), [5, 3, 3, 1, 1])
    rng = np.random.default_rng(0)
    batch = rng.normal(size=(3, 2, 50)).astype(np.float32)
    ns = (1, 7, 20, 50)
    got = best_of_n_curve(batch, ns)
    ref = np.stack([batch[..., :n].min(-1) for n in ns], -1)
    np.testing.assert_array_equal(got, ref)
    for bad in [(0,), (51,), ()]:
        with pytest.raises(ValueError, match="best_of_n_curve"):
            best_of_n_curve(batch, bad)


def test_planning_metrics_dict_and_jit():
    scene = make_scene([parked(12.0, 0.0)])
    out = jax.jit(planning_metrics)(ego_straight(), scene)
    assert set(out) == {
        "jerk",
        "lateral_acceleration",
        "progress",
        "collision_0.5s",
        "collision_1.0s",
        "collision_1.5s",
        "collision_2.0s",
    }
    np.testing.assert_allclose(out["progress"], 20.0, rtol=1e-5)
    assert not bool(out["collision_0.5s"]) and bool(out["collision_1.0s"])
