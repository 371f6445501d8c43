"""Tests for flowplan_jax/diagnostics.py on Gaussian energies with known Z, KL and ESS."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax import diagnostics as dg

D = 2
N = 40000


def _gaussian_case(key, mean_q, std_q, temperature):
    """Energy C(z) = |z|^2 / 2 * temperature (target N(0, I)); proposal N(mean_q, std_q^2 I)."""
    z = mean_q + std_q * jax.random.normal(key, (N, D))
    cost = 0.5 * jnp.sum(z**2, -1) * temperature
    log_q = (-0.5 * jnp.sum(((z - mean_q) / std_q) ** 2, -1) - D * math.log(std_q)
             - 0.5 * D * math.log(2 * math.pi))
    return cost, log_q


def test_exact_proposal_gives_exact_answers():
    cost, log_q = _gaussian_case(jax.random.key(0), 0.0, 1.0, 2.0)
    # q == p: every weight is Z = (2 pi)^(D/2), so the estimates are exact for any n
    np.testing.assert_allclose(dg.log_partition(cost, log_q, 2.0), 0.5 * D * math.log(2 * math.pi),
                               atol=1e-4)
    np.testing.assert_allclose(dg.reverse_kl(cost, log_q, 2.0), 0.0, atol=1e-4)
    np.testing.assert_allclose(dg.effective_sample_size(cost, log_q, 2.0), 1.0, atol=1e-4)


def test_mismatched_gaussian_matches_analytic_values():
    m, s = 0.3, 1.2
    cost, log_q = _gaussian_case(jax.random.key(1), m, s, 1.0)
    log_z = 0.5 * D * math.log(2 * math.pi)
    kl = 0.5 * (D * s**2 + D * m**2 - D - D * math.log(s**2))  # KL(N(m, s^2) || N(0, 1))
    # ESS/n -> Z^2 / E_q[w^2]; per dim E_q[w^2] = sqrt(2 pi) s sqrt(pi / (1 - 1/(2 s^2)))
    #   * exp(m^2 / (2 s^2 - 1)) (Gaussian integral), Z = sqrt(2 pi)
    a = 1 - 1 / (2 * s**2)
    ew2 = math.sqrt(2 * math.pi) * s * math.sqrt(math.pi / a) * math.exp(m**2 / (2 * s**2 - 1))
    ess = (2 * math.pi / ew2) ** D
    np.testing.assert_allclose(dg.log_partition(cost, log_q), log_z, atol=0.02)
    np.testing.assert_allclose(dg.reverse_kl(cost, log_q), kl, atol=0.03)
    np.testing.assert_allclose(dg.effective_sample_size(cost, log_q), ess, atol=0.03)
    assert ess < 0.95  # the case is not trivial


def test_per_scene_and_mean():
    c1, q1 = _gaussian_case(jax.random.key(2), 0.0, 1.0, 1.0)
    c2, q2 = _gaussian_case(jax.random.key(3), 0.5, 1.0, 1.0)
    out = dg.partition_diagnostics(jnp.stack([c1, c2]), jnp.stack([q1, q2]))
    assert out["log_z"].shape == (2,) and out["ess"].shape == (2,)
    np.testing.assert_allclose(out["reverse_kl"], [0.0, D * 0.5**2 / 2], atol=0.02)
    assert out["mean_reverse_kl"] == pytest.approx(float(np.mean(out["reverse_kl"])), abs=1e-6)


def test_extreme_values_stay_finite():
    cost = jnp.array([1e4, 0.0, -1e3])
    log_q = jnp.array([-500.0, 300.0, 0.0])
    for f in (dg.log_partition, dg.reverse_kl, dg.effective_sample_size):
        assert np.isfinite(f(cost, log_q))


def test_bad_input_raises():
    with pytest.raises(ValueError, match="same shape"):
        dg.log_partition(jnp.zeros(3), jnp.zeros(4))
    with pytest.raises(ValueError, match="temperature"):
        dg.reverse_kl(jnp.zeros(3), jnp.zeros(3), 0.0)


def _log_normal(z, mean, std):
    return (-0.5 * jnp.sum(((z - mean) / std) ** 2, -1) - D * math.log(std)
            - 0.5 * D * math.log(2 * math.pi))


def test_mixture_log_z_is_right_where_a_narrow_proposal_alone_misses_mass():
    """Target N(0, I) (Z = (2 pi)^(D/2)); q = N(2, 0.3^2) covers a sliver of it. q alone
    gives a badly low log Z and looks fine by its own ESS; the mixture with the prior
    N(0, 1.5^2) recovers log Z, and mass / ess_ref flag q."""
    k1, k2 = jax.random.split(jax.random.key(4))
    n, m = 4000, 4000
    zq = 2.0 + 0.3 * jax.random.normal(k1, (n, D))
    zp = 1.5 * jax.random.normal(k2, (m, D))
    z = jnp.concatenate([zq, zp])
    cost = 0.5 * jnp.sum(z**2, -1)
    log_q, log_p0 = _log_normal(z, 2.0, 0.3), _log_normal(z, 0.0, 1.5)
    log_z = 0.5 * D * math.log(2 * math.pi)
    own = dg.log_partition(cost[:n], log_q[:n])
    mix = dg.mixture_log_partition(cost, log_q, log_p0, n)
    prior = dg.log_partition(cost[n:], log_p0[n:])
    assert float(own) < log_z - 2.0
    np.testing.assert_allclose(mix, log_z, atol=0.05)
    np.testing.assert_allclose(prior, log_z, atol=0.05)
    ref = dg.reference_diagnostics(cost[:n], log_q[:n], mix)
    assert float(ref["mass"]) < 0.2 and float(ref["ess_ref"]) < 0.2
    # against the true log Z, reverse_kl_ref is the analytic KL(q || p)
    s2, mu2 = 0.3**2, 4.0
    kl = 0.5 * (D * s2 + D * mu2 - D - D * math.log(s2))
    np.testing.assert_allclose(dg.reference_diagnostics(cost[:n], log_q[:n], log_z)
                               ["reverse_kl_ref"], kl, rtol=0.02)
    # mixture with no prior samples is q alone
    np.testing.assert_allclose(dg.mixture_log_partition(cost[:n], log_q[:n], log_p0[:n], n),
                               own, rtol=1e-6)


def test_reference_diagnostics_exact_proposal():
    cost, log_q = _gaussian_case(jax.random.key(5), 0.0, 1.0, 1.0)
    log_z = 0.5 * D * math.log(2 * math.pi)
    ref = dg.reference_diagnostics(cost, log_q, log_z)
    np.testing.assert_allclose(ref["mass"], 1.0, atol=1e-4)
    np.testing.assert_allclose(ref["reverse_kl_ref"], 0.0, atol=1e-4)
    np.testing.assert_allclose(ref["ess_ref"], 1.0, atol=1e-4)
