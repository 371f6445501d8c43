"""CEM: the objective of the CEM set falls over iterations; the mean converges to the optimum."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.cem import CEMConfig, fit_gaussian, run_cem


def test_cem_on_a_quadratic_converges_to_the_minimum():
    target = jnp.array([1.5, -2.0, 0.5], jnp.float32)

    def objective(z):
        return jnp.sum((z - target) ** 2, axis=-1)

    cfg = CEMConfig(iterations=8, num_samples=64, num_elites=8, alpha=0.8)
    res = jax.jit(lambda k: run_cem(objective, jnp.zeros(3), jnp.full(3, 2.0), cfg, key=k))(
        jax.random.key(0)
    )
    assert res.samples.shape == (8, 64, 3)
    assert res.objective.shape == (8, 64)
    mo = np.asarray(res.mean_objective)
    assert mo[-1] < 0.05 * mo[0]
    assert np.all(np.diff(mo[:4]) < 0)
    np.testing.assert_allclose(np.asarray(res.mean), np.asarray(target), atol=0.1)
    assert cfg.total_samples == 8 * 64


def test_non_finite_objectives_are_never_elites():
    z = jnp.array([[0.0], [1.0], [2.0], [3.0]])
    obj = jnp.array([jnp.inf, 1.0, 2.0, 0.5])
    mean, std = fit_gaussian(z, obj, 2)
    np.testing.assert_allclose(np.asarray(mean), [2.0])
    np.testing.assert_allclose(np.asarray(std), [1.0])

    def objective(zz):
        return jnp.where(zz[:, 0] > 0, jnp.nan, jnp.sum(zz**2, -1))

    res = run_cem(objective, jnp.zeros(2), jnp.ones(2), CEMConfig(3, 32, 4), key=jax.random.key(1))
    assert np.all(np.asarray(res.mean)[0] <= 0.0)
    assert np.all(np.isfinite(np.asarray(res.mean_objective)))


def test_cem_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="num_elites"):
        CEMConfig(iterations=1, num_samples=4, num_elites=5)
    with pytest.raises(ValueError, match="alpha"):
        CEMConfig(iterations=1, alpha=0.0)
