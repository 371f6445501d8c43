"""Gradient refinement never returns a worse candidate, improves a smooth cost, and keeps the
controls inside the bicycle's bounds."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.refine import RefineConfig, refine_controls

# Bounds wide enough to contain the quadratic's target (|steer| up to 1 rad).
WIDE = BicycleConfig(max_steer=1.2)


def test_refinement_lowers_a_quadratic_and_never_worsens():
    target = jnp.linspace(-1, 1, 40).reshape(20, 2)

    def cost(u):
        return jnp.sum((u - target) ** 2)

    start = jax.random.normal(jax.random.key(0), (3, 20, 2))
    start = start.at[0].set(target)  # already optimal: must stay
    cfg = RefineConfig(steps=30, learning_rate=0.1)
    out, costs = jax.jit(lambda s: refine_controls(cost, s, cfg, WIDE))(start)
    before = jax.vmap(cost)(start)
    assert np.all(np.asarray(costs) <= np.asarray(before) + 1e-6)
    assert float(costs[1]) < 0.5 * float(before[1])
    after = np.asarray(jax.vmap(cost)(out))
    np.testing.assert_allclose(after, np.asarray(costs), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(out[0]), np.asarray(target), atol=1e-6)


def test_refinement_with_a_nan_cost_keeps_the_start():
    def cost(u):
        return jnp.where(jnp.sum(u) > 0, jnp.nan, jnp.sum(u**2))

    start = jnp.full((1, 20, 2), 0.1)
    out, costs = refine_controls(cost, start, RefineConfig(steps=5), WIDE)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(start))
    assert np.isinf(float(costs[0]))


def test_refinement_stays_inside_the_bounds_and_finds_the_box_minimum():
    # A separable quadratic whose unconstrained minimum lies far outside the box: the box-
    # constrained minimum is the target clipped to the box (independent of the optimiser).
    bicycle = BicycleConfig()
    t = jnp.arange(20, dtype=jnp.float32)
    target = jnp.stack([16.0 - 1.5 * t, 2.0 * jnp.cos(t)], -1)  # accel 16 .. -12.5, steer +-2

    def cost(u):
        return jnp.sum((u - target) ** 2)

    start = jnp.zeros((2, 20, 2)).at[1].set(50.0)  # the second start is out of bounds itself
    cfg = RefineConfig(steps=200, learning_rate=2.0)  # large steps: leave the box at once
    out, costs = jax.jit(lambda s: refine_controls(cost, s, cfg, bicycle))(start)
    out = np.asarray(out)
    assert np.all(out[..., 0] >= bicycle.min_accel) and np.all(out[..., 0] <= bicycle.max_accel)
    assert np.all(np.abs(out[..., 1]) <= bicycle.max_steer)
    lo = np.array([bicycle.min_accel, -bicycle.max_steer], np.float32)
    hi = np.array([bicycle.max_accel, bicycle.max_steer], np.float32)
    box_min = np.clip(np.asarray(target), lo, hi)
    for i in range(2):
        np.testing.assert_allclose(out[i], box_min, atol=1e-2)
    # The reported costs are the costs of the returned (in-bound) controls.
    np.testing.assert_allclose(np.asarray(costs), np.asarray(jax.vmap(cost)(out)), rtol=1e-5)
