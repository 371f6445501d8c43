"""How close is a sampler to the Boltzmann distribution of the cost (paper appendix
"Partition Function")?

For one scene, n samples z_i ~ q with planner costs C_i and log-densities log q(z_i), and the
unnormalised target p~(z) = exp(-C(z) / temperature), the importance weights are
w_i = p~(z_i) / q(z_i) and

    log Z_hat = logsumexp_i(-C_i / temperature - log q_i) - log n          (IS estimate)
    KL_hat    = mean_i(log q_i + C_i / temperature) + log Z_hat             (reverse KL)
    ESS       = (sum_i w_i)^2 / sum_i w_i^2 / n                             (in (0, 1])

all computed in log space (no weight is exponentiated on its own). KL_hat >= 0 up to
sampling noise (Jensen); ESS = 1 means q is the target exactly. Z_hat is unbiased, log Z_hat
biased low for small n, so KL_hat is biased low too. The functions take `(..., n)` arrays
(any leading scene axes) and return `(...)`; `partition_diagnostics` adds the means over
scenes.

Self-reference: with q's own samples, a q that covers only part of the target's mass looks
perfect (equal weights: ESS = 1, KL_hat = 0). So log Z is also estimated from proposals that
do not rely on q's coverage (the trainer's validation, `train.flow`, uses the prior one):

- "prior": m samples of the sampler's base N(0, I) (for the latent samplers the VAE prior),
  log Z_prior = logsumexp(-C_j / T - log p0(z_j)) - log m; independent of q, but biased low
  where the target is much narrower than the prior.
- "mixture": the n samples of q pooled with the m prior samples, weighted against the
  mixture density q_mix = (n q + m p0) / (n + m) (deterministic-mixture / defensive
  importance sampling, `mixture_log_partition`): unbiased for any q, and the prior part
  finds the mass q misses.

and `reference_diagnostics` reports against such a log Z_ref: reverse_kl_ref = mean_q(log q
+ C / T) + log Z_ref, mass = Z_q_hat / Z_ref (the fraction of the target's mass q's own
estimate sees; about 1 when q covers the target, 0.5 when it misses half), ess_ref = ESS *
min(1, mass).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp


def _check(cost: jnp.ndarray, log_q: jnp.ndarray, temperature: float) -> None:
    if jnp.shape(cost) != jnp.shape(log_q) or jnp.ndim(cost) < 1:
        raise ValueError(
            f"diagnostics: cost and log_q must have the same shape (..., n), got "
            f"{jnp.shape(cost)} and {jnp.shape(log_q)}"
        )
    if not temperature > 0:
        raise ValueError(f"diagnostics: temperature must be > 0, got {temperature}")


def _log_weights(cost: jnp.ndarray, log_q: jnp.ndarray, temperature: float) -> jnp.ndarray:
    return -jnp.asarray(cost, jnp.float32) / temperature - jnp.asarray(log_q, jnp.float32)


def log_partition(cost: jnp.ndarray, log_q: jnp.ndarray, temperature: float = 1.0) -> jnp.ndarray:
    """Importance-sampling log Z_hat `(...)` from `(..., n)` costs and log q."""
    _check(cost, log_q, temperature)
    n = jnp.shape(cost)[-1]
    return jax.nn.logsumexp(_log_weights(cost, log_q, temperature), axis=-1) - math.log(n)


def reverse_kl(cost: jnp.ndarray, log_q: jnp.ndarray, temperature: float = 1.0) -> jnp.ndarray:
    """Sample estimate of KL(q || p) `(...)` with the IS log Z_hat."""
    _check(cost, log_q, temperature)
    cost = jnp.asarray(cost, jnp.float32)
    return (jnp.mean(jnp.asarray(log_q, jnp.float32) + cost / temperature, axis=-1)
            + log_partition(cost, log_q, temperature))


def effective_sample_size(
    cost: jnp.ndarray, log_q: jnp.ndarray, temperature: float = 1.0
) -> jnp.ndarray:
    """Normalised ESS `(...)` = (sum w)^2 / (n sum w^2), in (0, 1]."""
    _check(cost, log_q, temperature)
    lw = _log_weights(cost, log_q, temperature)
    n = jnp.shape(cost)[-1]
    return jnp.exp(2 * jax.nn.logsumexp(lw, -1) - jax.nn.logsumexp(2 * lw, -1) - math.log(n))


def partition_diagnostics(
    cost: jnp.ndarray, log_q: jnp.ndarray, temperature: float = 1.0
) -> dict[str, Any]:
    """Per scene (`(...)` arrays: log_z, reverse_kl, ess) and their means (floats, `mean_*`)."""
    out = {"log_z": log_partition(cost, log_q, temperature),
           "reverse_kl": reverse_kl(cost, log_q, temperature),
           "ess": effective_sample_size(cost, log_q, temperature)}
    out.update({f"mean_{k}": float(jnp.mean(v)) for k, v in list(out.items())})
    return out


def mixture_log_partition(
    cost: jnp.ndarray, log_q: jnp.ndarray, log_p0: jnp.ndarray, num_q: int,
    temperature: float = 1.0,
) -> jnp.ndarray:
    """Defensive IS log Z_hat `(...)` from the pooled samples `(..., n + m)` of q (the first
    `num_q`) and of p0 (the rest), each with its cost, log q and log p0: weights against
    q_mix = (n q + m p0) / (n + m)."""
    _check(cost, log_q, temperature)
    _check(cost, log_p0, temperature)
    total = jnp.shape(cost)[-1]
    num_p = total - num_q
    if num_q < 0 or num_p < 0:
        raise ValueError(f"mixture_log_partition: num_q {num_q} not in [0, {total}]")
    terms = []
    if num_q:
        terms.append(jnp.asarray(log_q, jnp.float32) + math.log(num_q / total))
    if num_p:
        terms.append(jnp.asarray(log_p0, jnp.float32) + math.log(num_p / total))
    log_mix = terms[0] if len(terms) == 1 else jnp.logaddexp(*terms)
    return log_partition(cost, log_mix, temperature)


def reference_diagnostics(
    cost: jnp.ndarray, log_q: jnp.ndarray, log_z_ref: jnp.ndarray, temperature: float = 1.0
) -> dict[str, jnp.ndarray]:
    """q's samples `(..., n)` judged against an external log Z_ref `(...)`: reverse_kl_ref,
    mass = Z_q_hat / Z_ref and ess_ref = ESS * min(1, mass) (see the module docstring)."""
    _check(cost, log_q, temperature)
    cost = jnp.asarray(cost, jnp.float32)
    mass = jnp.exp(log_partition(cost, log_q, temperature) - log_z_ref)
    return {
        "reverse_kl_ref": jnp.mean(jnp.asarray(log_q, jnp.float32) + cost / temperature, -1)
        + log_z_ref,
        "mass": mass,
        "ess_ref": effective_sample_size(cost, log_q, temperature) * jnp.minimum(1.0, mass),
    }

