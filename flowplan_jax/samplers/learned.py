"""Latent samplers of the paper as uniform operations for the planner and CEM.

Each variant gives, for one scene, three pure functions over its latent space:

- `sample(key, n) -> (z (n, D), log_q (n,))`: n samples and their log-density;
- `decode(z (n, D)) -> controls (n, T, 2)`: physical controls inside the bicycle bounds;
- `log_prob(z (n, D)) -> (n,)`: the sampler's log-density of given latents (CEM on density).

Variants (paper, table "Motion Planning Metrics"):

- "flowplan": the scene-conditioned DSF flow in the sigma-VAE latent, trained by reverse KL
  to exp(-cost / temperature); IAF direction, one parallel pass. With
  `FlowConfig.accel_offset` > 0 its variable has one coordinate more, a constant
  acceleration offset (`with_accel_offset`).
- "vae": z ~ N(0, I) decoded by the sigma-VAE (no flow).
- "naf": the flow directly over the 2T-dimensional control space, no VAE; z is squashed
  into the control bounds by `controls_from_unbounded`.
- "il": a flow fit by maximum likelihood to encoded expert latents, sampled through its
  bisection inverse.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.models import flow as flow_lib
from flowplan_jax.models import vae as vae_lib
from flowplan_jax.types import Observation, Scene, observation_of

LATENT_SAMPLERS = ("flowplan", "vae", "naf", "il")


@flax.struct.dataclass
class SamplerParams:
    """Trained weights for every sampler; a field a sampler does not use may be None.

    - `vae`: the sigma-VAE (`models.vae.VAEModel`), for "flowplan", "vae" and "il".
    - `flowplan`, `naf`, `il`: a `models.flow.ConditionalFlowModel` each (flow + scene
      encoder weights and their static configs).
    """

    vae: Any = None
    flowplan: Any = None
    naf: Any = None
    il: Any = None


class LatentOps(NamedTuple):
    dim: int
    sample: Callable[[jax.Array, int], tuple[jnp.ndarray, jnp.ndarray]]
    decode: Callable[[jnp.ndarray], jnp.ndarray]
    log_prob: Callable[[jnp.ndarray], jnp.ndarray]


def controls_from_unbounded(u: jnp.ndarray, bicycle: BicycleConfig) -> jnp.ndarray:
    """Map unbounded `(..., 2T)` to controls `(..., T, 2)` inside the bounds (tanh squash).

    acceleration = mid + half * tanh(u_a), steering = max_steer * tanh(u_s), with mid/half
    the centre/half-width of [min_accel, max_accel]. The "naf" variant's decoder.
    """
    u = u.reshape(*u.shape[:-1], -1, 2)
    mid = 0.5 * (bicycle.max_accel + bicycle.min_accel)
    half = 0.5 * (bicycle.max_accel - bicycle.min_accel)
    accel = mid + half * jnp.tanh(u[..., 0])
    steer = bicycle.max_steer * jnp.tanh(u[..., 1])
    return jnp.stack([accel, steer], axis=-1)


def with_accel_offset(controls: jnp.ndarray, offset: jnp.ndarray,
                      bicycle: BicycleConfig) -> jnp.ndarray:
    """Controls `(n, T, 2)` with `offset` `(n,)` m/s^2 added to every acceleration, clipped
    to the bicycle's acceleration bounds; steering unchanged."""
    accel = jnp.clip(controls[..., 0] + offset[:, None], bicycle.min_accel, bicycle.max_accel)
    return jnp.stack([accel, controls[..., 1]], axis=-1)


def flow_variable_decoder(vae: Any, context: jnp.ndarray, bicycle: BicycleConfig,
                          accel_offset: float = 0.0) -> Callable[[jnp.ndarray], jnp.ndarray]:
    """The decoder of a flow variable in the sigma-VAE latent for one scene.

    Returns `decode(z) -> controls (n, T, 2)`. `z` is `(n, D)` (D = the VAE's latent
    size) or, with `accel_offset` > 0, `(n, D + 1)`: the last coordinate times
    `accel_offset` m/s^2 is a constant added to every decoded acceleration
    (`with_accel_offset`). `context` `(H, C)` is the scene's `models.vae.vae_context`.
    One place for the "decode + offset" step shared by the samplers, the flow trainer's
    reference log Z, the density-cost proposal and the latent oracle.
    """
    latent = vae.config.latent_dim
    want = latent + (1 if accel_offset > 0 else 0)

    def decode(z: jnp.ndarray) -> jnp.ndarray:
        if z.shape[-1] != want:
            raise ValueError(f"flow variable: expected {want} coordinates (sigma-VAE latent "
                             f"{latent}, accel_offset {accel_offset}), got shape {z.shape}")
        controls = vae_lib.decode_for_context(vae, z[:, :latent], context)
        if accel_offset > 0:
            controls = with_accel_offset(controls, accel_offset * z[:, latent], bicycle)
        return controls

    return decode


def _require(value: Any, name: str, sampler: str) -> Any:
    if value is None:
        raise ValueError(f"sampler {sampler!r} needs SamplerParams.{name}, which is None")
    return value


def latent_ops(
    sampler: str, params: SamplerParams, scene: Scene | Observation, bicycle: BicycleConfig,
    *, prior_accel_offset: float = 0.0,
) -> LatentOps:
    """The `LatentOps` of `sampler` for one scene (closures over params and the scene's
    `Observation`: a Scene is reduced to it, labels never reach the sampler). The scene
    context is computed once here and shared by sample, decode and log_prob.

    `prior_accel_offset` > 0 ("vae" only) gives the sigma-VAE prior FlowPlan's offset
    coordinate: z ~ N(0, I) of D + 1 dimensions, the last one times `prior_accel_offset`
    m/s^2 added to every decoded acceleration (`flow_variable_decoder`). It is the
    ablation of that coordinate: the flow's variable, sampled without the flow."""
    scene = observation_of(scene)
    if sampler not in LATENT_SAMPLERS:
        raise ValueError(f"latent_ops: sampler must be one of {LATENT_SAMPLERS}, got {sampler!r}")
    if prior_accel_offset < 0 or (prior_accel_offset > 0 and sampler != "vae"):
        raise ValueError(f"latent_ops: prior_accel_offset must be >= 0 and is for sampler "
                         f"'vae' only, got {prior_accel_offset} for {sampler!r}")
    if params is None:
        raise ValueError(f"sampler {sampler!r} needs trained SamplerParams, got None")

    if sampler == "naf":
        model = _require(params.naf, "naf", sampler)
        context = model.context(scene)
        return LatentOps(
            dim=model.flow_config.dim,
            sample=lambda key, n: model.sample(context, key=key, n=n),
            decode=lambda z: controls_from_unbounded(z, bicycle),
            log_prob=lambda z: model.log_prob(z, context),
        )

    vae = _require(params.vae, "vae", sampler)
    vctx = vae_lib.vae_context(scene)

    def decode(z: jnp.ndarray) -> jnp.ndarray:
        return vae_lib.decode_for_context(vae, z, vctx)

    if sampler == "vae":
        dim = vae.config.latent_dim + (1 if prior_accel_offset > 0 else 0)
        if prior_accel_offset > 0:
            decode = flow_variable_decoder(vae, vctx, bicycle, prior_accel_offset)

        def sample(key: jax.Array, n: int) -> tuple[jnp.ndarray, jnp.ndarray]:
            z = jax.random.normal(key, (n, dim), jnp.float32)
            return z, flow_lib.standard_normal_log_prob(z)

        return LatentOps(dim, sample, decode, flow_lib.standard_normal_log_prob)

    model = _require(getattr(params, sampler), sampler, sampler)
    context = model.context(scene)
    latent = vae.config.latent_dim
    offset = float(getattr(model.flow_config, "accel_offset", 0.0))
    want = latent + (1 if offset > 0 else 0)
    if model.flow_config.dim != want:
        raise ValueError(f"sampler {sampler!r}: its flow's variable has {model.flow_config.dim} "
                         f"dimensions, the sigma-VAE latent {latent} (accel_offset {offset}): "
                         f"expected {want}")
    decode = flow_variable_decoder(vae, vctx, bicycle, offset)
    if sampler == "flowplan":
        sample = lambda key, n: model.sample(context, key=key, n=n)  # noqa: E731
    else:  # "il": trained zN -> z0 by maximum likelihood, sampled through the inverse
        sample = lambda key, n: model.inverse_sample(context, key=key, n=n)  # noqa: E731
    return LatentOps(model.flow_config.dim, sample, decode, lambda z: model.log_prob(z, context))
