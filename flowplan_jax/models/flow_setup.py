"""Building the samplers' flow models: sizes, initial parameters, the model pytree.

Shared by the trainer (`train.flow`, which imports these back), `checkpoints`
(random weights for benchmarks, templates for loading) and tests, so that inference code
never imports `train/`.

- `flow_dim`: D of a variant's flow variable (the VAE latent, one more coordinate with an
  acceleration offset, or 2T controls for "naf").
- `FlowArchitecture`: the network sizes (flow + scene encoder) of a flow model; the
  trainer's `FlowTrainConfig` derives from it (its fields and methods, plus the training
  ones).
- `init_params` / `build_model`: parameters for an example observation, and the
  `ConditionalFlowModel` of given parameters (direction "maf" for "il", else "iaf").
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from flowplan_jax.models import flow as flow_lib
from flowplan_jax.models.encoder import EncoderConfig, init_encoder
from flowplan_jax.models.inputs import ObservationSizes

__all__ = [
    "FLOW_VARIANTS",
    "FlowArchitecture",
    "build_model",
    "direction_of",
    "flow_dim",
    "init_params",
]

FLOW_VARIANTS = ("flowplan", "naf", "il")


@dataclasses.dataclass(frozen=True)
class FlowArchitecture:
    """Network sizes of one flow model (see `models.flow.FlowConfig`, `EncoderConfig`).

    `variant` is one of `FLOW_VARIANTS`. The trainer's `FlowTrainConfig` is a subclass:
    these fields (and defaults) are its architecture fields. `accel_offset` > 0 ("flowplan"
    only) adds one coordinate to the flow variable: a constant acceleration offset of
    `accel_offset` m/s^2 per unit added to the decoded plan (`FlowConfig.accel_offset`).
    """

    variant: str = "flowplan"
    num_layers: int = 4
    hidden: int = 256
    num_hidden_layers: int = 3
    num_components: int = 8
    context_dim: int = 64
    encoder_hidden: int = 128
    actor_hidden: int = 64
    accel_offset: float = 0.0

    def __post_init__(self) -> None:
        if self.variant not in FLOW_VARIANTS:
            raise ValueError(
                f"FlowArchitecture.variant: expected one of {FLOW_VARIANTS}, got {self.variant!r}"
            )
        if not self.accel_offset >= 0:
            raise ValueError(f"FlowArchitecture.accel_offset: must be >= 0 m/s^2, got "
                             f"{self.accel_offset}")
        if self.accel_offset > 0 and self.variant != "flowplan":
            raise ValueError(f"FlowArchitecture.accel_offset: only the \"flowplan\" variant "
                             f"takes an acceleration offset, got variant {self.variant!r}")

    @classmethod
    def from_overrides(cls, variant: str, overrides: dict | None = None) -> FlowArchitecture:
        """`FlowArchitecture(variant, **overrides)`; ValueError naming unknown fields."""
        overrides = dict(overrides or {})
        names = {f.name for f in dataclasses.fields(cls)} - {"variant"}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(
                f"flow_config: unknown architecture fields {unknown}, expected some of "
                f"{sorted(names)}"
            )
        return cls(variant=variant, **overrides)

    def encoder_config(self) -> EncoderConfig:
        """The scene encoder's config (context_dim, encoder_hidden, actor_hidden)."""
        return EncoderConfig(context_dim=self.context_dim, hidden=self.encoder_hidden,
                             actor_hidden=self.actor_hidden)

    def flow_config(self, dim: int) -> flow_lib.FlowConfig:
        """The flow's config for a D = `dim` variable."""
        return flow_lib.FlowConfig(dim=dim, num_layers=self.num_layers, hidden=self.hidden,
                                   num_hidden_layers=self.num_hidden_layers,
                                   num_components=self.num_components,
                                   context_dim=self.context_dim,
                                   accel_offset=self.accel_offset)


def flow_dim(variant: str, vae: Any, horizon: int, accel_offset: float = 0.0) -> int:
    """D of the flow variable: the VAE latent size (+ 1 with an `accel_offset`), or 2T for
    "naf"."""
    if variant == "naf":
        return 2 * horizon
    if vae is None:
        raise ValueError(f"variant {variant!r} needs a sigma-VAE (--vae-checkpoint)")
    return vae.config.latent_dim + (1 if accel_offset > 0 else 0)


def direction_of(variant: str) -> str:
    """"maf" for "il" (trained data -> base, sampled through the inverse), else "iaf"."""
    return "maf" if variant == "il" else "iaf"


def init_params(config: FlowArchitecture, dim: int, scene: Any, *, key: jax.Array) -> dict:
    """`{"flow": ..., "encoder": ...}` for one unbatched example `scene` (a Scene or an
    Observation; `ObservationSizes(...).zeros()` when there is none)."""
    k1, k2 = jax.random.split(key)
    return {"flow": flow_lib.init_flow_params(config.flow_config(dim), k1),
            "encoder": init_encoder(config.encoder_config(), scene, key=k2)}


def build_model(
    params: dict, config: FlowArchitecture, dim: int, sizes: ObservationSizes | None = None
) -> flow_lib.ConditionalFlowModel:
    """The `ConditionalFlowModel` of `params`; `sizes` (the observation sizes the encoder
    was built for) is stored with it by `save_flow_model`."""
    return flow_lib.ConditionalFlowModel(
        params["flow"], params["encoder"], config.flow_config(dim), config.encoder_config(),
        direction_of(config.variant), sizes,
    )
