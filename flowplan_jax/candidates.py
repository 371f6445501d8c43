"""Sample a learned sampler's candidates for one scene, roll them out and cost them.

The runtime helpers that the trainer (`train.flow`), the evaluation and the diagnostics
(`coverage`) share, so that none of them imports `train/`:

- `sample_candidates`: n candidates of one sampler (`samplers.learned.latent_ops`):
  controls, log q of the sampler's own variable, and that variable z.
- `rollout_candidates` / `scene_costs`: controls `(n, T, 2)` rolled out with the bicycle
  from the scene's current state, and their planner cost.
- `normalised_energy`: the energy E of the reverse-KL target exp(-E) from the costs of a
  scene ("fixed": cost / temperature; "prior_iqr" / "prior_std": normalised by the spread
  of the scene's prior sample costs).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from flowplan_jax.costs import CostConfig, batched_planner_cost
from flowplan_jax.dynamics import BicycleConfig, initial_state_from, rollout_bicycle
from flowplan_jax.samplers import learned
from flowplan_jax.types import Observation, Scene, Trajectory

__all__ = [
    "TEMPERATURE_MODES",
    "VARIANTS",
    "boundary_penalty",
    "normalised_energy",
    "rollout_candidates",
    "sample_candidates",
    "scene_costs",
]

VARIANTS = ("flowplan", "naf", "vae", "il")
TEMPERATURE_MODES = ("fixed", "prior_iqr", "prior_std")


def sample_candidates(
    variant: str,
    params: learned.SamplerParams,
    scene: Scene | Observation,
    *,
    key: jax.Array,
    n: int,
    bicycle: BicycleConfig = BicycleConfig(),
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """`n` candidates of one sampler for one scene: (controls `(n, T, 2)`, log q `(n,)`,
    z `(n, D)`). `log q` is the density of the sampler's own variable z (the VAE latent, or
    the unsquashed controls for "naf"). The planner's `samplers.learned.latent_ops`."""
    if variant not in VARIANTS:
        raise ValueError(f"sample_candidates: variant must be one of {VARIANTS}, got {variant!r}")
    ops = learned.latent_ops(variant, params, scene, bicycle)
    z, log_q = ops.sample(key, n)
    return ops.decode(z), log_q, z


def rollout_candidates(
    controls: jnp.ndarray, scene: Scene | Observation, bicycle: BicycleConfig
) -> Trajectory:
    """`controls` `(n, T, 2)` rolled out with the bicycle from the scene's current state."""
    state0 = initial_state_from(scene.history)
    return rollout_bicycle(jnp.broadcast_to(state0, (controls.shape[0], 6)), controls, bicycle)


def scene_costs(
    controls: jnp.ndarray, scene: Scene | Observation, bicycle: BicycleConfig, cost: CostConfig
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """Roll `controls` `(n, T, 2)` out from the scene's current state and cost them: `(n,)`
    (and the cost terms, `costs.batched_planner_cost`)."""
    return batched_planner_cost(rollout_candidates(controls, scene, bicycle), scene, cost)


def boundary_penalty(z: jnp.ndarray, boundary: float) -> jnp.ndarray:
    """sum_d relu(|z_d| - boundary)^2 over the last axis: `(..., D)` -> `(...)`. The
    decoded controls saturate far out in z, so without it exp(-E) would not decay and the
    reverse-KL target would not be normalisable."""
    return jnp.sum(jax.nn.relu(jnp.abs(z) - boundary) ** 2, axis=-1)


def normalised_energy(
    cost: jnp.ndarray, prior_cost: jnp.ndarray, temperature: float, mode: str = "fixed",
    min_spread: float = 0.1,
) -> jnp.ndarray:
    """The energy E of the reverse-KL target exp(-E) for costs `(..., n)` of one scene.

    "fixed": cost / temperature. "prior_iqr" / "prior_std": (cost - median(prior_cost)) /
    (temperature * max(spread(prior_cost), min_spread)) with the IQR (p75 - p25) or the std
    of the scene's prior sample costs `(..., m)` (the same leading shape), both under
    stop_gradient: shifting or scaling the scene's cost (cost and prior_cost together)
    leaves E unchanged (while the spread is above `min_spread`).
    """
    cost = jnp.asarray(cost, jnp.float32)
    if mode == "fixed":
        return cost / temperature
    if mode not in TEMPERATURE_MODES:
        raise ValueError(f"normalised_energy: mode must be one of {TEMPERATURE_MODES}, got "
                         f"{mode!r}")
    ref = jax.lax.stop_gradient(jnp.asarray(prior_cost, jnp.float32))
    centre = jnp.median(ref, axis=-1, keepdims=True)
    if mode == "prior_iqr":
        q75, q25 = jnp.percentile(ref, jnp.array([75.0, 25.0]), axis=-1, keepdims=True)
        spread = q75 - q25
    else:
        spread = jnp.std(ref, axis=-1, keepdims=True)
    return (cost - centre) / (temperature * jnp.maximum(spread, min_spread))
