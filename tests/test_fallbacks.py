"""Safety fallbacks: max braking stops without reversing, keep-lane holds speed and converges."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scene_factory import make_scene

from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.fallbacks import FALLBACK_NAMES, FallbackConfig, fallback_trajectories


def test_fallbacks_brake_and_keep_lane_from_an_offset_start():
    scene = make_scene(speed=10.0, y0=1.0)
    trajs, controls = jax.jit(fallback_trajectories)(scene)
    assert controls.shape == (len(FALLBACK_NAMES), 20, 2)
    assert trajs.x.shape == (2, 21)
    brake, keep = trajs[0], trajs[1]
    cfg = BicycleConfig()
    # Max braking: v(t) = max(10 - 8 t, 0); stops after 1.25 s, never reverses.
    t = np.arange(21) * 0.1
    expected = np.maximum(10 + cfg.min_accel * t, 0)
    np.testing.assert_allclose(np.asarray(brake.speed), expected, atol=1e-4)
    assert np.all(np.diff(np.asarray(brake.x)) >= -1e-6)
    np.testing.assert_allclose(float(brake.x[-1]), 10.0**2 / (2 * 8.0), atol=0.05)
    # Keep lane: constant speed, lateral offset shrinks monotonically towards the centerline.
    np.testing.assert_allclose(np.asarray(keep.speed), 10.0, atol=1e-5)
    y = np.asarray(keep.y)
    assert abs(y[-1]) < 0.5 * abs(y[0])
    assert np.all(np.diff(np.abs(y)) <= 1e-5)
    assert np.all(np.abs(np.asarray(controls[..., 1])) <= cfg.max_steer + 1e-6)


def test_fallbacks_on_a_curve_follow_the_centerline():
    scene = make_scene(speed=8.0)
    radius = 40.0
    theta = np.linspace(-0.25, 2.0, 64)
    arc = np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], -1).astype(np.float32)
    scene = scene.replace(centerline=arc)
    trajs, _ = jax.jit(fallback_trajectories)(scene)
    keep = trajs[1]
    dist = np.hypot(np.asarray(keep.x), np.asarray(keep.y) - radius)
    assert np.max(np.abs(dist - radius)) < 0.3
    np.testing.assert_allclose(float(keep.curvature[-1]), 1 / radius, rtol=0.15)


def test_fallbacks_read_only_the_observation_and_the_configured_horizon():
    scene = make_scene(speed=10.0, y0=0.5)
    fn = jax.jit(fallback_trajectories, static_argnums=(1, 2, 3))
    cfg, fcfg = BicycleConfig(), FallbackConfig()
    a = fn(scene, cfg, fcfg, 20)
    b = fn(scene.observation, cfg, fcfg, 20)
    changed = scene.replace(expert_controls=np.ones((7, 2), np.float32))  # any label shape
    c = fn(changed, cfg, fcfg, 20)
    for x, y in ((a, b), (a, c)):
        np.testing.assert_array_equal(np.asarray(x[1]), np.asarray(y[1]))
    long_trajs, long_controls = fn(scene.observation, cfg, fcfg, 35)
    assert long_controls.shape == (2, 35, 2) and long_trajs.x.shape == (2, 36)


@pytest.mark.parametrize(("speed", "y0"), [(30.0, 1.2), (40.0, 3.0)])
def test_keep_lane_returns_gently_and_never_swings_into_the_next_lane(speed, y0):
    # A car alongside in the right lane (3.6 m to the right): keep-lane must come back to
    # the centre without crossing it (no overshoot towards that car) and with a bounded
    # lateral acceleration (the old law: 21 m/s^2 at 30 m/s / 1.2 m, steering saturated at
    # 40 m/s / 3 m).
    scene = make_scene(num_actors=1, speed=speed, y0=y0, actor_xy=((0.0, -3.6 - y0),))
    fcfg = FallbackConfig()
    trajs, controls = jax.jit(fallback_trajectories)(scene)
    for k in range(2):
        y = np.asarray(trajs.y[k])
        assert np.all(np.diff(y) <= 1e-5)  # monotone towards the centre
        assert y.min() > -0.2  # no overshoot past the centre
    keep = trajs[1]
    lat_acc = np.asarray(keep.speed[1:]) ** 2 * np.abs(np.asarray(keep.curvature[1:]))
    assert lat_acc.max() <= fcfg.max_lateral_accel + 0.05
    lat_speed = np.abs(np.diff(np.asarray(keep.y))) / 0.1
    assert lat_speed.max() <= fcfg.max_lateral_speed + 0.05
    assert float(keep.y[-1]) < y0  # it does return
