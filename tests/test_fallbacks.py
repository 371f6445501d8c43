"""Safety fallbacks: max braking stops without reversing, keep-lane holds speed and converges."""

from __future__ import annotations

import jax
import numpy as np
from scene_factory import make_scene

from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.fallbacks import FALLBACK_NAMES, fallback_trajectories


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
