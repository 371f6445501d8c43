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
scenes. `scene_diagnostics` samples a sampler of `train.flow` on a batch of scenes.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from flowplan_jax.costs import CostConfig
from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.types import Scene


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


def scene_diagnostics(
    variant: str,
    params: Any,
    scenes: Scene,
    *,
    key: jax.Array,
    n: int = 256,
    temperature: float = 1.0,
    bicycle: BicycleConfig = BicycleConfig(),
    cost: CostConfig = CostConfig(),
) -> dict[str, Any]:
    """`partition_diagnostics` of a sampler (`train.flow.sample_candidates`; `params` a
    `samplers.learned.SamplerParams`) on a batch of scenes (leading axis B), n samples each;
    the target is exp(-planner cost / temperature) over the sampler's variable z."""
    from flowplan_jax.train.flow import sample_candidates, scene_costs

    def one(scene: Scene, k: jax.Array) -> tuple[jnp.ndarray, jnp.ndarray]:
        controls, log_q, _ = sample_candidates(variant, params, scene, key=k, n=n,
                                               bicycle=bicycle)
        return scene_costs(controls, scene, bicycle, cost)[0], log_q

    keys = jax.random.split(key, scenes.actor_mask.shape[0])
    costs, log_q = jax.jit(jax.vmap(one))(scenes, keys)
    return partition_diagnostics(costs, log_q, temperature)
