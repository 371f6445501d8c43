"""Gradient refinement never returns a worse candidate and improves a smooth cost."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.refine import RefineConfig, refine_controls


def test_refinement_lowers_a_quadratic_and_never_worsens():
    target = jnp.linspace(-1, 1, 40).reshape(20, 2)

    def cost(u):
        return jnp.sum((u - target) ** 2)

    start = jax.random.normal(jax.random.key(0), (3, 20, 2))
    start = start.at[0].set(target)  # already optimal: must stay
    cfg = RefineConfig(steps=30, learning_rate=0.1)
    out, costs = jax.jit(lambda s: refine_controls(cost, s, cfg))(start)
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
    out, costs = refine_controls(cost, start, RefineConfig(steps=5))
    np.testing.assert_array_equal(np.asarray(out), np.asarray(start))
    assert np.isinf(float(costs[0]))
