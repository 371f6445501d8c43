"""Conditional sigma-VAE over 2 s control trajectories (paper: "Expert Demonstration Encoding").

x = the expert's future controls `(T, 2)` (acceleration m/s^2, steering rad), c = the 2 s
history `(H, 3)` (acceleration, steering, speed; see `vae_context`), with
`VAEConfig.route_features` also the route ahead (the centerline's lateral offset and heading
at 0-30 m, 10 more channels, constant over the rows). Both are normalised per channel with
training-split statistics (`Normalizer`, stored in the `VAEModel`).

Architecture (paper appendix "Model Details": 3 convolutional layers with batch
normalisation followed by 2 fully connected layers, on each side):

- encoder q(z | x, c): the 4 s sequence [history ; future] `(H+T, 4)` (normalised
  acceleration, steering, speed (0 in the future part), is-future flag) -> 3 x (Conv1D ->
  BatchNorm -> ReLU) -> flatten -> Dense -> ReLU -> Dense -> (mean `(D,)`, log_std `(D,)`).
- decoder p(x | z, c): the history `(H, 3)` with z tiled over time `(H, 3+D)` ->
  3 x (Conv1D -> BatchNorm -> ReLU) -> flatten, concat z -> Dense -> ReLU -> Dense `(T*2,)`
  -> u `(T, 2)`, squashed into the control bounds of the dynamics in physical units:

      accel = mid + half * tanh(u_a + b_a),   steer = max_steer * tanh(u_s + b_s)

  with mid, half the centre and half-width of [min_accel, max_accel] and b the constant
  offset that maps u = 0 to the training mean (so training starts at the mean control).

Loss (sigma-VAE, Rybkin et al. 2020, the "optimal sigma" variant of the reference code):
with N = T*2 the dimensions of one example and the batch of B examples,

    sigma^2    = mean_{b,t,c} (x_n - x_hat_n)^2            (analytic optimum over the batch)
    log sigma  <- -6 + softplus(log sigma + 6)               (soft lower clip, as the reference)
    NLL_b      = sum_{t,c} [ (x_n - x_hat_n)^2 / (2 sigma^2) + log sigma + log(2 pi) / 2 ]
    KL_b       = sum_d 0.5 * (mu_d^2 + s_d^2 - 1 - log s_d^2)
    loss       = mean_b (NLL_b + KL_b)

i.e. summed over the dimensions of an example (not averaged away), averaged over the batch
(the reference sums over the batch too; that only rescales the learning rate). sigma is not
a parameter: gradients flow through its closed form (equivalent to the optimum of the
learned-sigma loss). x_n, x_hat_n are in normalised units. This matches the paper's
D ln sigma + D / (2 sigma^2) MSE + KL.

Options (`VAEConfig`; the defaults give the loss above, `train.vae.VAETrainConfig` turns
them on): the NLL becomes a sum over the channels of `reconstruction_channels` (the
acceleration; the steering, or the lateral acceleration v^2 tan(delta) / L it causes,
masked below `min_steer_speed`; the x / y positions of the bicycle rollouts), each with
its own optimal sigma when `per_channel_sigma`; `kl_weight` scales the KL; `steer_output`
"lateral_accel" makes the decoder's steering output a lateral acceleration at the current
speed; `latent_gate` scales z per dimension by a learned gain of the context;
`prior_match_weight` adds a speed-conditional MMD between the posterior samples and N(0, I).
The decoder always returns controls `(T, 2)`.

Pure functions `encode`, `decode`, `reconstruct` take a `VAEModel` (params, batch_stats,
normalisation, static config) and run in eval mode (frozen batch statistics); they accept
one example or any leading batch shape, and jit / vmap / grad through them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.dynamics import BicycleConfig, rollout_bicycle
from flowplan_jax.geometry import frenet_to_cartesian, project_to_centerline, wrap_angle
from flowplan_jax.models.arrays import load_tree, save_tree
from flowplan_jax.types import DT, HISTORY_STEPS, HORIZON_STEPS, Scene, Trajectory

__all__ = [
    "CVAE",
    "Normalizer",
    "VAEConfig",
    "VAEModel",
    "compute_normalizer",
    "conditional_mmd",
    "decode",
    "encode",
    "init_vae",
    "load_vae",
    "reconstruct",
    "sample_controls",
    "save_vae",
    "reconstruction_channels",
    "sigma_vae_loss",
    "smooth_controls",
    "smoothing_matrix",
    "vae_context",
]

LOG_SIGMA_MIN = -6.0  # soft lower clip on log sigma (normalised units), as Rybkin et al.
LOG_STD_MIN = -10.0  # soft clips on the encoder's log std
LOG_STD_MAX = 4.0
_STD_FLOOR = 1e-3
STEER_TARGETS = ("angle", "lateral_accel")


DECODERS = ("tiled", "split")
LATENT_GATE_HIDDEN = 32  # width of the hidden layer of `VAEConfig.latent_gate`'s gain
ROUTE_DISTANCES = (0.0, 5.0, 10.0, 20.0, 30.0)  # m of arc length ahead, `route_features`
HISTORY_CHANNELS = 3  # acceleration, steering, speed per history step
CONTEXT_CHANNELS = HISTORY_CHANNELS + 2 * len(ROUTE_DISTANCES)  # what `vae_context` returns


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Static hyperparameters of the conditional sigma-VAE.

    Attributes:
      latent_dim: D, size of z (3, 5, 8, 16, 32 all work; paper default 5).
      conv_channels: output channels of the 3 Conv1D layers (encoder and decoder).
      kernel_size: Conv1D kernel size (time steps).
      hidden: width of the first Dense layer (the second is the output layer).
      horizon: T, future control steps.
      history: H, history steps of the context.
      bn_momentum: BatchNorm running-average momentum.
      smoothing_steps: width (Gaussian sigma, in steps) of the zero-phase low-pass filter
        applied to the controls (x and the control channels of c) before everything else;
        0 disables it. NGSIM controls recovered from video-tracked positions carry
        step-to-step jitter (about half of the steering variance) that no low-dimensional
        latent can or should encode; 1.5 steps moves the rolled-out positions by 0.06 m
        (median) / 0.2 m (p95) at 2 s on the val split. See `smooth_controls`.
      init_log_std: offset added to the encoder's log-std output, so the posterior starts
        narrow (std ~ 0.05). With 0 (std 1 at init) the KL term wins early and the latent
        collapses on NGSIM (D = 16, 32 kept KL = 0 after 40 epochs, D = 5 reached 0.49 m
        median error at 2 s); with -3, D = 16 reaches 0.46 m and D = 5 0.40 m.
      min_accel, max_accel, max_steer: control bounds (m/s^2, m/s^2, rad) of the decoder's
        tanh squash; the defaults are `dynamics.BicycleConfig()`'s (`from_bicycle`).
      wheelbase: L (m) of the bicycle used by the loss terms below (`from_bicycle`).
      steer_target: what the second reconstruction channel measures: "angle" (the
        normalised steering angle, the original loss) or "lateral_accel" (the lateral
        acceleration v^2 tan(delta) / L, with v the target rollout's speed over the step):
        a steering error then costs in proportion to its effect on the path, and the
        unobservable steering of slow snippets costs nothing.
      min_steer_speed: the steering channel's error is weighted by clip(v / this, 0, 1)
        (m/s; 0 disables), so steering below it (noise at standstill) is not learned.
      per_channel_sigma: one optimal sigma per channel (acceleration, steering, and the
        position channels) instead of one shared over all: each channel's NLL is then
        invariant to its units, and a channel with small errors (the lateral position)
        weighs as much as one with large ones.
      steer_output: how the decoder's second output becomes the steering angle: "angle"
        (max_steer * tanh(u_s + b_s), the original) or "lateral_accel": u_s is a lateral
        acceleration a = max_lateral_accel * tanh(u_s) at the current speed v (the last
        context row), steer = max_steer * tanh(arctan(L a / max(v, 2)^2) / max_steer), so one
        latent step moves the path sideways by about as much at 25 m/s as at 8 m/s.
      max_lateral_accel: m/s^2, the bound of that lateral acceleration.
      kl_weight: beta, the weight of the KL term (1 = the sigma-VAE ELBO); > 1 pulls the
        aggregate posterior towards N(0, I), so decoded prior samples spread like the data
        rather than into the prior's holes.
      position_weight: weight of a position NLL through the differentiable bicycle
        rollout from the snippet's step-0 state: x and y (m, ego frame: y is the lateral
        offset) of the reconstruction's rollout against the target's; 0 disables.
      decoder: "tiled" (the paper's layout: the Conv1D stack runs over the history with z
        tiled along time, so every sample pays the convolutions) or "split" (the Conv1D
        stack and the first Dense layer's context half run on the history alone, once per
        scene; each sample then costs `latent_dim x hidden` plus `decoder_layers - 1`
        hidden x hidden layers and the `hidden x 2T` output: ~20x fewer FLOPs per sample
        with the defaults, see `decode_for_context`).
      decoder_layers: hidden Dense layers of the "split" decoder (>= 1).
      prior_match_weight: weight of a speed-conditional MMD between the posterior samples
        z_i and prior draws e_i ~ N(0, I) paired with the same contexts (`conditional_mmd`,
        added to the loss once per batch); 0 disables. The KL pulls each posterior towards
        N(0, I) but not the aggregate posterior of the snippets at one speed: with the
        position loss that of the > 15 m/s snippets fills only 2-3 of the 5 directions
        (covariance eigenvalues down to ~0.1), and prior samples in the others decode to
        lateral offsets the experts do not drive.
      prior_match_bandwidth: m/s, the speed kernel's width exp(-(v_i - v_j)^2 / (2 h^2))
        (of both MMD terms).
      output_match_weight: weight of a speed-conditional MMD in trajectory space between
        the rollouts of decoded prior draws e_i ~ N(0, I) and of the expert controls, both
        from the snippet's step-0 state and paired with the same contexts
        (`output_features`, `conditional_mmd`); 0 disables. The ELBO only ever decodes
        posterior samples, so what the decoder makes of prior draws in the aggregate
        posterior's holes is not trained: this term trains it, on what the coverage
        target measures (the endpoints' spread per speed), not on the latent.
      latent_gate: multiply z by a per-dimension gain of the context before the decoder
        uses it (both decoders): g(c) = 2 sigmoid(W_2 relu(W_1 flatten(c_n) + b_1) + b_2)
        `(D,)`, W_2 and b_2 zero at init (g = 1, the ungated decoder). Without it the
        decoder's sensitivity to z can hardly depend on the context, so a dimension that
        encodes urban turns moves high-speed samples sideways just as much; the encoder
        must then keep high-speed posteriors tight (and near 0) in it, and prior samples
        there land in the prior's holes (issue 12: with the position loss, the >15 m/s
        aggregate posterior has variance ~0.1 in 3 of 5 dims and prior samples spread
        2.4x the experts). The gate lets a context switch a dimension off or rescale it.
      route_features: condition encoder and decoder on the route ahead as well: the
        lateral offset y (m) and heading (rad) in the ego frame of the current lane's
        centerline at `ROUTE_DISTANCES` metres of arc length ahead of the ego's projection
        onto it (`route_features`), tiled over the history rows as 10 more context
        channels (`vae_context` always computes them; a config without them reads the
        first 3 channels). The history alone cannot tell a turn lane at an intersection
        from a straight road, so without the map the prior's lateral spread at urban speeds
        is that of all roads at that speed (issue 12: expert p90 |y_T| at 3-8 m/s is 1.1 m
        on train, 0.5 m on val and 3.8 m on test, where the split's Lankershim turns are).
        The route is the map's, chosen from the lanelet graph and the navigation roads
        (`data.routes`), never from the expert's future.
      steer_hold_speeds: (v_hold, v_free) m/s, or None (the decoder's steering as it is).
        Below v_hold the decoded steering starts at the current steering angle (the last
        history control, whose tan / L is the current state's curvature) and its offset to
        the decoder's first value decays linearly to 0 over `steer_hold_steps`; between
        v_hold and v_free the correction fades out linearly (`hold_current_steering`).
        Why: at low speed the recorded steering (recovered from tracked positions) is
        noise, and was often at the +-max_steer bound before the scenes used
        `dynamics.TRACKED_INVERSE` (which now keeps it near 0 below 5 m/s, so the hold
        matters less; it was chosen before that change), and the loss does not learn it
        (`min_steer_speed`, the v^2 weight of "lateral_accel"), so decoded plans jumped
        away from the current curvature, and the twist cost of that jump (which does not
        shrink with speed) dominated the planner cost of slow scenes; the Frenet sampler
        starts from the current curvature by construction. Above v_free a steering offset
        moves the path by ~v^2 and the decoder's own steering is kept.
      steer_hold_steps: K >= 1, the steps over which that offset decays. A long ramp cuts
        the twist most (the jump's squared rate spread over K steps) but carries the
        recorded steering's noise into the path (slow plans then curve where the experts
        do not); see `VAETrainConfig.steer_hold_speeds` for the val numbers.
      steer_freeze_speeds: (v_freeze, v_thaw) m/s, or None. Below v_freeze the decoded
        steering stays at the current steering angle for the whole plan (after the hold);
        between v_freeze and v_thaw its deviation from that angle is scaled by
        (v - v_freeze) / (v_thaw - v_freeze). Why: below ~1 m/s a car moves too little in
        2 s for steering to shape the path and the loss never sees it (`min_steer_speed`),
        so the decoder's steering there is untrained; the hold only fixes its first
        step, and the rest still swings the curvature of a standing car, which the
        twist cost charges at any speed (`VAETrainConfig.steer_freeze_speeds`).
    """

    latent_dim: int = 5
    conv_channels: tuple[int, ...] = (32, 32, 32)
    kernel_size: int = 3
    hidden: int = 128
    horizon: int = HORIZON_STEPS
    history: int = HISTORY_STEPS
    bn_momentum: float = 0.9
    smoothing_steps: float = 1.5
    init_log_std: float = -3.0
    min_accel: float = BicycleConfig().min_accel
    max_accel: float = BicycleConfig().max_accel
    max_steer: float = BicycleConfig().max_steer
    wheelbase: float = BicycleConfig().wheelbase
    steer_target: str = "angle"
    min_steer_speed: float = 0.0
    per_channel_sigma: bool = False
    position_weight: float = 0.0
    steer_output: str = "angle"
    max_lateral_accel: float = 4.0
    kl_weight: float = 1.0
    decoder: str = "tiled"
    decoder_layers: int = 2
    latent_gate: bool = False
    prior_match_weight: float = 0.0
    prior_match_bandwidth: float = 3.0
    output_match_weight: float = 0.0
    route_features: bool = False
    steer_hold_speeds: tuple[float, float] | None = None
    steer_hold_steps: int = 5
    steer_freeze_speeds: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.steer_hold_speeds is not None:
            hold = tuple(float(v) for v in self.steer_hold_speeds)
            if len(hold) != 2 or not 0.0 <= hold[0] < hold[1]:
                raise ValueError("VAEConfig.steer_hold_speeds: expected (v_hold, v_free) with "
                                 f"0 <= v_hold < v_free (m/s), got {self.steer_hold_speeds!r}")
            object.__setattr__(self, "steer_hold_speeds", hold)
        if self.steer_freeze_speeds is not None:
            freeze = tuple(float(v) for v in self.steer_freeze_speeds)
            if len(freeze) != 2 or not 0.0 <= freeze[0] < freeze[1]:
                raise ValueError("VAEConfig.steer_freeze_speeds: expected (v_freeze, v_thaw) "
                                 f"with 0 <= v_freeze < v_thaw (m/s), got "
                                 f"{self.steer_freeze_speeds!r}")
            object.__setattr__(self, "steer_freeze_speeds", freeze)
        if self.steer_hold_steps < 1:
            raise ValueError(f"VAEConfig.steer_hold_steps must be >= 1, got "
                             f"{self.steer_hold_steps}")
        if self.latent_dim < 1:
            raise ValueError(f"VAEConfig.latent_dim must be >= 1, got {self.latent_dim}")
        if len(self.conv_channels) < 1 or min(self.conv_channels) < 1:
            raise ValueError(f"VAEConfig.conv_channels invalid: {self.conv_channels}")
        if self.horizon < 1 or self.history < 1:
            raise ValueError(
                f"VAEConfig: horizon and history must be >= 1, got {self.horizon}, {self.history}"
            )
        if not self.min_accel < self.max_accel:
            raise ValueError(
                f"VAEConfig: min_accel {self.min_accel} must be < max_accel {self.max_accel}"
            )
        if self.smoothing_steps < 0:
            raise ValueError(
                f"VAEConfig.smoothing_steps must be >= 0, got {self.smoothing_steps}"
            )
        if not self.max_steer > 0:
            raise ValueError(f"VAEConfig.max_steer must be positive, got {self.max_steer}")
        if self.steer_target not in STEER_TARGETS:
            raise ValueError(f"VAEConfig.steer_target must be one of {STEER_TARGETS}, got "
                             f"{self.steer_target!r}")
        if self.steer_output not in STEER_TARGETS:
            raise ValueError(f"VAEConfig.steer_output must be one of {STEER_TARGETS}, got "
                             f"{self.steer_output!r}")
        if self.decoder not in DECODERS:
            raise ValueError(f"VAEConfig.decoder must be one of {DECODERS}, got "
                             f"{self.decoder!r}")
        if self.decoder_layers < 1:
            raise ValueError(f"VAEConfig.decoder_layers must be >= 1, got {self.decoder_layers}")
        if (self.prior_match_weight < 0 or self.output_match_weight < 0
                or not self.prior_match_bandwidth > 0):
            raise ValueError("VAEConfig: prior_match_weight and output_match_weight must be "
                             ">= 0 and prior_match_bandwidth > 0")
        if self.min_steer_speed < 0 or self.position_weight < 0 or not self.wheelbase > 0:
            raise ValueError("VAEConfig: min_steer_speed, position_weight must be >= 0 and "
                             "wheelbase > 0")

    @property
    def context_channels(self) -> int:
        """C, the context channels the networks read: 3 (history), + 10 with the route."""
        return CONTEXT_CHANNELS if self.route_features else HISTORY_CHANNELS

    @property
    def needs_state0(self) -> bool:
        """Whether `sigma_vae_loss` needs the step-0 state (rollout-based terms)."""
        return (self.steer_target != "angle" or self.min_steer_speed > 0
                or self.position_weight > 0 or self.output_match_weight > 0)

    def bicycle(self) -> BicycleConfig:
        return BicycleConfig(wheelbase=self.wheelbase, min_accel=self.min_accel,
                             max_accel=self.max_accel, max_steer=self.max_steer)

    @classmethod
    def from_bicycle(cls, bicycle: BicycleConfig, **kwargs: Any) -> VAEConfig:
        """A config whose decoder bounds are those of `bicycle`."""
        return cls(
            min_accel=bicycle.min_accel,
            max_accel=bicycle.max_accel,
            max_steer=bicycle.max_steer,
            wheelbase=bicycle.wheelbase,
            **kwargs,
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["conv_channels"] = list(self.conv_channels)
        for name in ("steer_hold_speeds", "steer_freeze_speeds"):
            if d[name] is not None:
                d[name] = list(d[name])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VAEConfig:
        d = dict(d)
        d["conv_channels"] = tuple(d["conv_channels"])
        for name in ("steer_hold_speeds", "steer_freeze_speeds"):
            if d.get(name) is not None:
                d[name] = tuple(d[name])
        return cls(**d)


@flax.struct.dataclass
class Normalizer:
    """Per-channel statistics of the training split.

    - `x_mean`, `x_std`: `(2,)` of the future controls (m/s^2, rad).
    - `c_mean`, `c_std`: `(C,)` of the context channels (m/s^2, rad, m/s; then m and rad
      of the route features), C = `VAEConfig.context_channels` in a `VAEModel`.
    """

    x_mean: Any
    x_std: Any
    c_mean: Any
    c_std: Any


@flax.struct.dataclass
class VAEModel:
    """A trained VAE as one pytree: Flax `params`, `batch_stats`, the `Normalizer` and the
    static `config`. Pass it to `encode` / `decode` (eval mode)."""

    params: Any
    batch_stats: Any
    norm: Normalizer
    config: VAEConfig = flax.struct.field(pytree_node=False)

    @property
    def variables(self) -> dict[str, Any]:
        return {"params": self.params, "batch_stats": self.batch_stats}


def route_features(centerline: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """The route ahead in the ego frame: `(10,)` = y (m) at `ROUTE_DISTANCES`, then the
    heading (rad, wrapped) there, of the centerline `(P, 2)` (ego frame, `mask` `(P,)` a
    valid prefix) at arc lengths `s0 + ROUTE_DISTANCES`, s0 the ego's (the origin's)
    projection onto it; past the last point the end segment is extended."""
    s0, _ = project_to_centerline(jnp.zeros((2,), jnp.float32), centerline, mask)
    s = s0 + jnp.asarray(ROUTE_DISTANCES, jnp.float32)
    xy, heading, _ = frenet_to_cartesian(s, jnp.zeros_like(s), centerline, mask)
    return jnp.concatenate([xy[:, 1], wrap_angle(heading)])


def vae_context(scene: Scene) -> jnp.ndarray:
    """Context features `(..., H, 13)` from a Scene or Observation (any leading shape).

    Channel 0, 1: `history_controls` (acceleration m/s^2, steering rad) of step i -> i+1;
    channel 2: `history.speed[..., 1:]` (m/s), the speed at the end of that step, so the
    last row holds the current speed; channels 3-12: `route_features` of the centerline
    (the same in every row). A model reads the first `VAEConfig.context_channels`.
    """
    hc = jnp.asarray(scene.history_controls, dtype=jnp.float32)
    speed = jnp.asarray(scene.history.speed, dtype=jnp.float32)
    if hc.ndim < 2 or hc.shape[-1] != 2:
        raise ValueError(f"Scene.history_controls: expected (..., H, 2), got {hc.shape}")
    if speed.shape != (*hc.shape[:-2], hc.shape[-2] + 1):
        raise ValueError(
            f"Scene.history.speed: expected {(*hc.shape[:-2], hc.shape[-2] + 1)} to match "
            f"history_controls {hc.shape}, got {speed.shape}"
        )
    line = jnp.asarray(scene.centerline, dtype=jnp.float32)
    mask = jnp.asarray(scene.centerline_mask, dtype=bool)
    if line.shape[:-2] != hc.shape[:-2] or line.shape[-1:] != (2,) or mask.shape != line.shape[:-1]:
        raise ValueError(
            f"Scene.centerline / centerline_mask: expected ({', '.join(map(str, hc.shape[:-2]))}"
            f"{', ' if hc.ndim > 2 else ''}P, 2) and (..., P), got {line.shape} and {mask.shape}"
        )
    route = jnp.vectorize(route_features, signature="(p,c),(p)->(k)")(line, mask)
    route = jnp.broadcast_to(route[..., None, :], (*hc.shape[:-1], route.shape[-1]))
    return jnp.concatenate([hc, speed[..., 1:, None], route], axis=-1)


def _context_of(context: jnp.ndarray, config: VAEConfig, name: str = "context") -> jnp.ndarray:
    """The channels a model with `config` reads: `context[..., :config.context_channels]`;
    ValueError naming the shape when the rows or channels do not fit."""
    shape = jnp.shape(context)
    need = config.context_channels
    if len(shape) < 2 or shape[-2] != config.history or shape[-1] < need:
        raise ValueError(
            f"{name}: expected shape (..., {config.history}, C) with C >= {need} channels "
            f"(`vae_context` gives {CONTEXT_CHANNELS}), got {shape}"
        )
    return context[..., :need]


def smoothing_matrix(num_steps: int, sigma_steps: float) -> np.ndarray:
    """`(T, T)` row-stochastic Gaussian low-pass: W[t, s] = exp(-(t - s)^2 / (2 sigma^2)),
    each row normalised to sum 1 (so the ends use a one-sided window, no padding).
    sigma = 0 gives the identity."""
    if sigma_steps <= 0:
        return np.eye(num_steps, dtype=np.float32)
    t = np.arange(num_steps, dtype=np.float64)
    w = np.exp(-0.5 * ((t[:, None] - t[None, :]) / sigma_steps) ** 2)
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


def smooth_controls(controls: jnp.ndarray, sigma_steps: float) -> jnp.ndarray:
    """Zero-phase Gaussian smoothing along time of `(..., T, C)`: `W @ controls`."""
    w = jnp.asarray(smoothing_matrix(jnp.shape(controls)[-2], sigma_steps))
    return jnp.einsum("ts,...sc->...tc", w, controls)


def _prepare(x: jnp.ndarray | None, c: jnp.ndarray, config: VAEConfig):
    """Smooth the controls of x `(B, T, 2)` and of the context `(B, H, 3)` (not its speed)."""
    if config.smoothing_steps > 0:
        if x is not None:
            x = smooth_controls(x, config.smoothing_steps)
        c = jnp.concatenate([smooth_controls(c[..., :2], config.smoothing_steps), c[..., 2:]],
                            axis=-1)
    return x, c


def compute_normalizer(controls: Any, context: Any) -> Normalizer:
    """Statistics from training arrays: `controls (N, T, 2)`, `context (N, H, C)` (numpy).

    Std floored at 1e-3 so a constant channel never divides by zero.
    """
    x = np.asarray(controls, dtype=np.float64).reshape(-1, 2)
    c = np.asarray(context, dtype=np.float64)
    c = c.reshape(-1, c.shape[-1])
    if x.shape[0] == 0 or c.shape[0] == 0:
        raise ValueError("compute_normalizer: empty training arrays")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(c))):
        raise ValueError("compute_normalizer: non-finite values in the training arrays")
    f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
    return Normalizer(
        x_mean=f32(x.mean(0)),
        x_std=f32(np.maximum(x.std(0), _STD_FLOOR)),
        c_mean=f32(c.mean(0)),
        c_std=f32(np.maximum(c.std(0), _STD_FLOOR)),
    )


def _soft_clip(x: jnp.ndarray, lo: float, hi: float | None = None) -> jnp.ndarray:
    """Smooth clip: lo + softplus(x - lo), then hi - softplus(hi - .) (finite gradients)."""
    y = lo + jax.nn.softplus(x - lo)
    if hi is not None:
        y = hi - jax.nn.softplus(hi - y)
    return y


class _ConvStack(nn.Module):
    """Conv1D -> BatchNorm -> ReLU per entry of `channels`, then flatten. `(B, L, C)` in."""

    channels: tuple[int, ...]
    kernel_size: int
    momentum: float

    @nn.compact
    def __call__(self, h: jnp.ndarray, train: bool) -> jnp.ndarray:
        for ch in self.channels:
            h = nn.Conv(ch, (self.kernel_size,), padding="SAME")(h)
            h = nn.BatchNorm(use_running_average=not train, momentum=self.momentum)(h)
            h = nn.relu(h)
        return h.reshape(h.shape[0], -1)


class _Encoder(nn.Module):
    config: VAEConfig

    @nn.compact
    def __call__(
        self, x_n: jnp.ndarray, c_n: jnp.ndarray, train: bool
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        cfg = self.config
        b = x_n.shape[0]
        hist = jnp.concatenate([c_n, jnp.zeros((b, cfg.history, 1), x_n.dtype)], -1)
        # The future rows: the controls, speed 0, the route channels (constant over rows)
        # and the is-future flag.
        route = jnp.broadcast_to(c_n[:, -1:, HISTORY_CHANNELS:],
                                 (b, cfg.horizon, c_n.shape[-1] - HISTORY_CHANNELS))
        fut = jnp.concatenate(
            [x_n, jnp.zeros((b, cfg.horizon, 1), x_n.dtype), route,
             jnp.ones((b, cfg.horizon, 1))], -1
        )
        seq = jnp.concatenate([hist, fut], axis=1)  # (B, H+T, C+1)
        h = _ConvStack(cfg.conv_channels, cfg.kernel_size, cfg.bn_momentum)(seq, train)
        h = nn.relu(nn.Dense(cfg.hidden)(h))
        out = nn.Dense(2 * cfg.latent_dim)(h)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, _soft_clip(log_std + cfg.init_log_std, LOG_STD_MIN, LOG_STD_MAX)


class _Decoder(nn.Module):
    """`(z (B, D), c_n (Bc, H, 3))` -> raw `u (B, T, 2)`; Bc is B, or 1 for one scene's
    context shared by B samples (the "split" layout then runs the context part once)."""

    config: VAEConfig

    @nn.compact
    def __call__(self, z: jnp.ndarray, c_n: jnp.ndarray, train: bool) -> jnp.ndarray:
        cfg = self.config
        conv = _ConvStack(cfg.conv_channels, cfg.kernel_size, cfg.bn_momentum)
        if cfg.latent_gate:  # z * g(c), g (Bc, D) computed per context row
            g = nn.relu(nn.Dense(LATENT_GATE_HIDDEN, name="gate_hidden")(
                c_n.reshape(c_n.shape[0], -1)))
            g = nn.Dense(cfg.latent_dim, kernel_init=nn.initializers.zeros,
                         name="gate_out")(g)
            z = z * (2.0 * nn.sigmoid(g))
        if cfg.decoder == "split":
            # relu(W_c conv(c) + W_z z + b): the context half is computed per context row.
            hc = nn.Dense(cfg.hidden, name="context_proj")(conv(c_n, train))  # (Bc, hidden)
            h = nn.relu(hc + nn.Dense(cfg.hidden, use_bias=False, name="latent_proj")(z))
            for i in range(cfg.decoder_layers - 1):
                h = nn.relu(nn.Dense(cfg.hidden, name=f"hidden_{i}")(h))
        else:
            c_n = jnp.broadcast_to(c_n, (z.shape[0], *c_n.shape[1:]))
            tiled = jnp.broadcast_to(z[:, None, :], (z.shape[0], cfg.history, cfg.latent_dim))
            seq = jnp.concatenate([c_n, tiled], axis=-1)  # (B, H, 3 + D)
            h = jnp.concatenate([conv(seq, train), z], axis=-1)
            h = nn.relu(nn.Dense(cfg.hidden)(h))
        u = nn.Dense(cfg.horizon * 2, kernel_init=nn.initializers.variance_scaling(
            0.1, "fan_in", "truncated_normal"))(h)
        return u.reshape(z.shape[0], cfg.horizon, 2)


class CVAE(nn.Module):
    """Flax module: `encode(x_n, c_n, train)`, `decode(z, c_n, train)` on batched,
    normalised inputs `x_n (B, T, 2)`, `c_n (B, H, 3)`, `z (B, D)`; `decode` returns the
    unsquashed `u (B, T, 2)` (see `squash`)."""

    config: VAEConfig

    def setup(self) -> None:
        self.encoder = _Encoder(self.config)
        self.decoder = _Decoder(self.config)

    def encode(self, x_n, c_n, train: bool = False):
        return self.encoder(x_n, c_n, train)

    def decode(self, z, c_n, train: bool = False):
        return self.decoder(z, c_n, train)

    def __call__(self, x_n, c_n, train: bool = False):
        mean, log_std = self.encoder(x_n, c_n, train)
        return self.decoder(mean, c_n, train), mean, log_std


MIN_LATERAL_SPEED = 2.0  # m/s, the speed floor of the "lateral_accel" steering output


def squash(u: jnp.ndarray, norm: Normalizer, config: VAEConfig,
           speed: jnp.ndarray | None = None) -> jnp.ndarray:
    """Map raw decoder output `u (..., T, 2)` into the control bounds, physical units.
    `speed` `(...)` (m/s, the current speed) is needed by steer_output "lateral_accel"."""
    mid = jnp.array([0.5 * (config.min_accel + config.max_accel), 0.0], jnp.float32)
    half = jnp.array([0.5 * (config.max_accel - config.min_accel), config.max_steer], jnp.float32)
    rel = jnp.clip((norm.x_mean - mid) / half, -0.95, 0.95)
    out = mid + half * jnp.tanh(u + jnp.arctanh(rel))
    if config.steer_output == "angle":
        return out
    if speed is None:
        raise ValueError("squash: steer_output 'lateral_accel' needs the current speed")
    v = jnp.maximum(jnp.asarray(speed, jnp.float32), MIN_LATERAL_SPEED)[..., None]
    a_lat = config.max_lateral_accel * jnp.tanh(u[..., 1])
    raw = jnp.arctan(config.wheelbase * a_lat / v**2)
    steer = config.max_steer * jnp.tanh(raw / config.max_steer)
    return jnp.stack([out[..., 0], steer], axis=-1)


def hold_current_steering(controls: jnp.ndarray, context: jnp.ndarray,
                          config: VAEConfig) -> jnp.ndarray:
    """`config.steer_hold_speeds`' correction of decoded controls `(B, T, 2)` (m/s^2, rad)
    for their raw (unsmoothed) contexts `(B, H, C)`: steering_t += a(v) (delta_0 - steering_0)
    max(1 - t / K, 0) with K = `steer_hold_steps`, delta_0 the last history steering (context
    channel 1), v the current speed (channel 2) and a(v) = clip((v_free - v) / (v_free -
    v_hold), 0, 1). Then `steer_freeze_speeds` (v_freeze, v_thaw): steering_t = delta_0 +
    b(v) (steering_t - delta_0) with b(v) = clip((v - v_freeze) / (v_thaw - v_freeze), 0, 1).
    The result is clipped to +-max_steer. Identity when both are None."""
    if config.steer_hold_speeds is None and config.steer_freeze_speeds is None:
        return controls
    current = context[:, -1, 1:2]
    speed = context[:, -1, 2:3]
    steer = controls[..., 1]
    if config.steer_hold_speeds is not None:
        v_hold, v_free = config.steer_hold_speeds
        amp = jnp.clip((v_free - speed) / (v_free - v_hold), 0.0, 1.0)
        t = jnp.arange(controls.shape[-2], dtype=jnp.float32)
        ramp = jnp.maximum(1.0 - t / config.steer_hold_steps, 0.0)
        steer = steer + amp * (current - steer[..., :1]) * ramp
    if config.steer_freeze_speeds is not None:
        v_freeze, v_thaw = config.steer_freeze_speeds
        thaw = jnp.clip((speed - v_freeze) / (v_thaw - v_freeze), 0.0, 1.0)
        steer = current + thaw * (steer - current)
    steer = jnp.clip(steer, -config.max_steer, config.max_steer)
    return jnp.stack([controls[..., 0], steer], axis=-1)


def _normalize_x(x: jnp.ndarray, norm: Normalizer) -> jnp.ndarray:
    return (x - norm.x_mean) / norm.x_std


def _normalize_c(c: jnp.ndarray, norm: Normalizer) -> jnp.ndarray:
    n = c.shape[-1]  # a Normalizer of a whole `vae_context` serves a 3-channel model too
    return (c - norm.c_mean[..., :n]) / norm.c_std[..., :n]


def _check_last(name: str, arr: jnp.ndarray, tail: tuple[int, ...]) -> tuple[int, ...]:
    """Check `arr.shape[-len(tail):] == tail`; return the leading batch shape."""
    shape = jnp.shape(arr)
    if len(shape) < len(tail) or tuple(shape[-len(tail):]) != tuple(tail):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {shape}")
    return tuple(shape[: len(shape) - len(tail)])


def _flat(arr: jnp.ndarray, tail_ndim: int) -> jnp.ndarray:
    return jnp.reshape(arr, (-1, *jnp.shape(arr)[jnp.ndim(arr) - tail_ndim:])).astype(jnp.float32)


def encode(
    model: VAEModel, controls: jnp.ndarray, context: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """q(z | x, c) in eval mode.

    Args:
      model: the trained `VAEModel`.
      controls: `(..., T, 2)` future controls, physical units (m/s^2, rad).
      context: `(..., H, C)` from `vae_context` (C >= `context_channels`), same
        leading shape.

    Returns:
      (mean `(..., D)`, log_std `(..., D)`).
    """
    cfg = model.config
    context = _context_of(context, cfg)
    bx = _check_last("controls", controls, (cfg.horizon, 2))
    bc = tuple(jnp.shape(context)[:-2])  # rows and channels checked by _context_of
    if bx != bc:
        raise ValueError(f"controls batch shape {bx} does not match context batch shape {bc}")
    x, c = _prepare(_flat(controls, 2), _flat(context, 2), cfg)
    x_n = _normalize_x(x, model.norm)
    c_n = _normalize_c(c, model.norm)
    mean, log_std = CVAE(cfg).apply(model.variables, x_n, c_n, False, method=CVAE.encode)
    return mean.reshape(*bx, cfg.latent_dim), log_std.reshape(*bx, cfg.latent_dim)


def decode(model: VAEModel, z: jnp.ndarray, context: jnp.ndarray) -> jnp.ndarray:
    """p(x | z, c) mean in eval mode: controls `(..., T, 2)` (m/s^2, rad) inside the bounds.

    Args:
      model: the trained `VAEModel` (frozen; differentiable w.r.t. `z` and `context`).
      z: `(..., D)` latents.
      context: `(..., H, C)` from `vae_context` (C >= `context_channels`), same
        leading shape as `z`.
    """
    cfg = model.config
    context = _context_of(context, cfg)
    bz = _check_last("z", z, (cfg.latent_dim,))
    bc = tuple(jnp.shape(context)[:-2])  # rows and channels checked by _context_of
    if bz != bc:
        raise ValueError(f"z batch shape {bz} does not match context batch shape {bc}")
    raw = _flat(context, 2)
    _, c = _prepare(None, raw, cfg)
    c_n = _normalize_c(c, model.norm)
    u = CVAE(cfg).apply(model.variables, _flat(z, 1), c_n, False, method=CVAE.decode)
    x = hold_current_steering(squash(u, model.norm, cfg, c[:, -1, 2]), raw, cfg)
    return x.reshape(*bz, cfg.horizon, 2)


def decode_for_context(model: VAEModel, z: jnp.ndarray, context: jnp.ndarray) -> jnp.ndarray:
    """`decode` of N latents `z (N, D)` that share one context `(H, C)`: controls
    `(N, T, 2)`. Equals `decode(model, z, broadcast(context))`; with the "split" decoder
    the context's convolutions run once instead of N times."""
    cfg = model.config
    _check_last("z", z, (cfg.latent_dim,))
    if jnp.ndim(context) != 2:
        raise ValueError(f"context: expected shape ({cfg.history}, C), got {jnp.shape(context)}")
    context = _context_of(context, cfg)
    if z.ndim != 2:
        raise ValueError(f"z: expected shape (N, {cfg.latent_dim}), got {z.shape}")
    _, c = _prepare(None, context[None], cfg)
    c_n = _normalize_c(c, model.norm)
    u = CVAE(cfg).apply(model.variables, z, c_n, False, method=CVAE.decode)
    return hold_current_steering(squash(u, model.norm, cfg, c[:, -1, 2]), context[None], cfg)


def reconstruct(model: VAEModel, controls: jnp.ndarray, context: jnp.ndarray) -> jnp.ndarray:
    """decode(encode(x).mean): controls `(..., T, 2)` in physical units."""
    mean, _ = encode(model, controls, context)
    return decode(model, mean, context)


def sample_controls(
    model: VAEModel, context: jnp.ndarray, num_samples: int, *, key: jax.Array
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Decode `num_samples` z ~ N(0, I) for one context `(H, C)`.

    Returns (z `(N, D)`, controls `(N, T, 2)`).
    """
    z = jax.random.normal(key, (num_samples, model.config.latent_dim), jnp.float32)
    return z, decode_for_context(model, z, jnp.asarray(context, jnp.float32))


def init_vae(config: VAEConfig, norm: Normalizer, *, key: jax.Array) -> VAEModel:
    """Fresh parameters and batch statistics. `norm` may hold more context channels than
    the config reads (`compute_normalizer` of a whole `vae_context`): the model keeps the
    first `config.context_channels`."""
    n = config.context_channels
    if jnp.shape(norm.c_mean)[-1] < n or jnp.shape(norm.c_std)[-1] < n:
        raise ValueError(f"init_vae: the Normalizer has {jnp.shape(norm.c_mean)[-1]} context "
                         f"channels, this VAEConfig reads {n}")
    norm = Normalizer(norm.x_mean, norm.x_std, norm.c_mean[..., :n], norm.c_std[..., :n])
    x = jnp.zeros((2, config.horizon, 2), jnp.float32)
    c = jnp.zeros((2, config.history, n), jnp.float32)
    variables = jax.jit(lambda k: CVAE(config).init(k, x, c, False))(key)
    return VAEModel(variables["params"], variables["batch_stats"], norm, config)


def _step_speed(state0: jnp.ndarray, controls: jnp.ndarray, bicycle: BicycleConfig):
    """Rollout `(B, T+1)` trajectory of `controls` from `state0` and its mean speed per
    step `(B, T)`."""
    traj = rollout_bicycle(state0, controls, bicycle)
    return traj, 0.5 * (traj.speed[..., 1:] + traj.speed[..., :-1])


def reconstruction_channels(
    x: jnp.ndarray, x_hat: jnp.ndarray, norm: Normalizer, config: VAEConfig,
    state0: jnp.ndarray | None = None,
) -> dict[str, tuple[jnp.ndarray, jnp.ndarray]]:
    """The reconstruction channels of the loss: name -> (squared error `(B, T)`, weight
    `(B, T)`), for target controls `x` and reconstruction `x_hat` (physical units, `(B, T,
    2)`) and the step-0 state `(B, 6)` (needed when `config.needs_state0`).

    - "accel": ((a - a_hat) / std_a)^2.
    - "steer": "angle": ((delta - delta_hat) / std_delta)^2; "lateral_accel": (v^2 (tan delta -
      tan delta_hat) / L)^2 / (v_mean^2 std_delta / L)^2 = ((v / v_mean)^2 (tan delta - tan
      delta_hat) / std_delta)^2 with v the target rollout's speed over the step and v_mean
      the training mean speed (so the scale is that of the angle channel at the mean
      speed); weight clip(v / min_steer_speed, 0, 1) when min_steer_speed > 0.
    - "pos_x", "pos_y" (position_weight > 0): squared x / y distance (m) of the rollouts of
      x_hat and x at steps 1..T; weight position_weight.
    """
    d = (x - x_hat) / norm.x_std
    ones = jnp.ones(d.shape[:-1], d.dtype)
    out = {"accel": (d[..., 0] ** 2, ones)}
    if config.needs_state0 and state0 is None:
        raise ValueError("reconstruction_channels: this VAEConfig's loss needs state0 (B, 6)")
    bicycle = config.bicycle()
    ref, v = (None, None)
    if config.needs_state0:
        ref, v = _step_speed(state0, x, bicycle)
        v = jax.lax.stop_gradient(v)
    if config.steer_target == "lateral_accel":
        v_mean = jnp.maximum(norm.c_mean[2], 1.0)
        dtan = jnp.tan(x[..., 1]) - jnp.tan(x_hat[..., 1])
        steer_sq = ((v / v_mean) ** 2 * dtan / norm.x_std[1]) ** 2
    else:
        steer_sq = d[..., 1] ** 2
    steer_w = ones
    if config.min_steer_speed > 0:
        steer_w = jnp.clip(v / config.min_steer_speed, 0.0, 1.0)
    out["steer"] = (steer_sq, steer_w)
    if config.position_weight > 0:
        traj = rollout_bicycle(state0, x_hat, bicycle)
        w = config.position_weight * ones
        out["pos_x"] = ((traj.x[..., 1:] - jax.lax.stop_gradient(ref.x[..., 1:])) ** 2, w)
        out["pos_y"] = ((traj.y[..., 1:] - jax.lax.stop_gradient(ref.y[..., 1:])) ** 2, w)
    return out


def _channel_nll(
    channels: dict[str, tuple[jnp.ndarray, jnp.ndarray]], per_channel: bool
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Sum over channels of the weighted Gaussian NLL with the optimal sigma (per channel or
    shared): per example `(B,)` and log sigma per channel `(K,)`."""
    half_log_2pi = 0.5 * math.log(2 * math.pi)

    def log_sigma_of(pairs):
        num = sum(jnp.sum(w * sq) for sq, w in pairs)
        den = sum(jnp.sum(w) for _, w in pairs)
        return _soft_clip(0.5 * jnp.log(num / jnp.maximum(den, 1e-12) + 1e-12), LOG_SIGMA_MIN)

    pairs = list(channels.values())
    if per_channel:
        log_sigmas = [log_sigma_of([p]) for p in pairs]
    else:
        shared = log_sigma_of(pairs)
        log_sigmas = [shared] * len(pairs)
    nll = 0.0
    for (sq, w), ls in zip(pairs, log_sigmas, strict=True):
        nll = nll + jnp.sum(w * (0.5 * sq * jnp.exp(-2.0 * ls) + ls + half_log_2pi), axis=-1)
    return nll, jnp.stack(log_sigmas)


def conditional_mmd(z: jnp.ndarray, e: jnp.ndarray, speed: jnp.ndarray,
                    bandwidth: float, *, unbiased: bool = False,
                    scales: tuple[float, ...] = (1.0,)) -> jnp.ndarray:
    """Squared MMD between the joint samples (v_i, z_i) and (v_i, e_i), `z`, `e` `(B, D)`,
    `speed` `(B,)`: mean_{i,j} K_v(i, j) [k(z_i, z_j) + k(e_i, e_j) - 2 k(z_i, e_j)] with
    K_v = exp(-(v_i - v_j)^2 / (2 bandwidth^2)) and the inverse multiquadratic k(a, b) =
    C / (C + |a - b|^2), C = 2 D (Tolstikhin et al., WAE). Zero in expectation when the z
    of every speed are N(0, I) like the e, so it penalises per-speed prior holes.

    `unbiased` leaves out the pairs i = j (the U-statistic, mean over i != j): the
    V-statistic's diagonal -2 k(z_i, e_i) pulls each z_i towards its own partner e_i, which
    shrinks the z towards the e one by one when the two are not independent draws.
    `scales` sums the kernel over C = 2 D s for each s (one kernel is blind to differences
    much finer than its width)."""
    cs = [2.0 * z.shape[-1] * s for s in scales]

    def k(a, b):
        d2 = jnp.sum((a[:, None] - b[None]) ** 2, axis=-1)
        return sum(c / (c + d2) for c in cs)

    kv = jnp.exp(-0.5 * ((speed[:, None] - speed[None]) / bandwidth) ** 2)
    terms = kv * (k(z, z) + k(e, e) - k(z, e) - k(e, z))
    if not unbiased:
        return jnp.mean(terms)
    n = z.shape[0]
    return (jnp.sum(terms) - jnp.trace(terms)) / (n * (n - 1))


# Kernel scales of the trajectory-space MMD (features standardised over the batch): the
# > 15 m/s snippets spread a tenth of the batch's lateral std, which the unit-scale kernel
# alone does not resolve.
OUTPUT_MMD_SCALES = (0.01, 0.1, 1.0)


def output_features(traj: Trajectory, speed0: jnp.ndarray) -> jnp.ndarray:
    """`(B, 4)` features of rollouts `(B, T+1)` (ego frame) for the trajectory-space MMD:
    progress beyond constant speed x_T - v_0 T dt, lateral offsets at T/2 and T (m), and
    heading at T (rad), with `speed0` `(B,)` the step-0 speed (m/s)."""
    t = traj.x.shape[-1] - 1
    return jnp.stack([traj.x[..., -1] - speed0 * t * DT, traj.y[..., t // 2],
                      traj.y[..., -1], traj.heading[..., -1]], axis=-1)


def sigma_vae_loss(
    params: Any,
    batch_stats: Any,
    norm: Normalizer,
    controls: jnp.ndarray,
    context: jnp.ndarray,
    config: VAEConfig,
    *,
    key: jax.Array,
    train: bool = True,
    state0: jnp.ndarray | None = None,
) -> tuple[jnp.ndarray, tuple[Any, dict[str, jnp.ndarray]]]:
    """The sigma-VAE loss of a batch (formula in the module docstring; with the options of
    `VAEConfig` the NLL is summed over the channels of `reconstruction_channels`, each with
    its optimal sigma when `per_channel_sigma`; the defaults give the original loss).

    Args:
      controls: `(B, T, 2)` physical units (raw; smoothed here as in `encode`, and the
        smoothed controls are the reconstruction target); context: `(B, H, C)`.
      key: PRNG key of the reparameterised sample z = mean + std * eps.
      train: batch-norm mode; True uses batch statistics and returns updated running ones.
      state0: `(B, 6)` the expert's step-0 state, needed by the rollout-based options.

    Returns:
      (loss, (new_batch_stats, metrics)) with metrics: loss, nll, kl (per example, summed
      over dims), mse (normalised controls), log_sigma, sigma (of the first channel, the
      shared one without per_channel_sigma), sigma_channels `(K,)`, kl_per_dim `(D,)`.
    """
    context = _context_of(jnp.asarray(context), config)
    x, c = _prepare(controls.astype(jnp.float32), context.astype(jnp.float32), config)
    x_n = _normalize_x(x, norm)
    c_n = _normalize_c(c, norm)
    module = CVAE(config)
    variables = {"params": params, "batch_stats": batch_stats}

    match_output = config.output_match_weight > 0

    def run(mdl):
        mean, log_std = mdl.encode(x_n, c_n, train)
        eps = jax.random.normal(key, mean.shape, mean.dtype)
        z = mean + jnp.exp(log_std) * eps
        u_prior = None
        if match_output:
            e = jax.random.normal(jax.random.fold_in(key, 2), mean.shape, mean.dtype)
            u_prior = mdl.decode(e, c_n, train)
        return mdl.decode(z, c_n, train), mean, log_std, z, u_prior

    if train:
        (u, mean, log_std, z, u_prior), updates = nn.apply(
            run, module, mutable=["batch_stats"])(variables)
        new_stats = updates["batch_stats"]
    else:
        u, mean, log_std, z, u_prior = nn.apply(run, module)(variables)
        new_stats = batch_stats
    x_hat = hold_current_steering(squash(u, norm, config, c[:, -1, 2]), context, config)
    x_hat_n = _normalize_x(x_hat, norm)
    mse = jnp.mean((x_n - x_hat_n) ** 2)
    s0 = None if state0 is None else jnp.asarray(state0, jnp.float32)
    channels = reconstruction_channels(x, x_hat, norm, config, s0)
    nll, log_sigmas = _channel_nll(channels, config.per_channel_sigma)
    kl_dims = 0.5 * (mean**2 + jnp.exp(2.0 * log_std) - 1.0 - 2.0 * log_std)
    kl = jnp.sum(kl_dims, axis=-1)
    loss = jnp.mean(nll + config.kl_weight * kl)
    mmd = jnp.zeros((), loss.dtype)
    if config.prior_match_weight > 0:
        prior = jax.random.normal(jax.random.fold_in(key, 1), z.shape, z.dtype)
        mmd = conditional_mmd(z, prior, c[:, -1, 2], config.prior_match_bandwidth)
        loss = loss + config.prior_match_weight * mmd
    out_mmd = jnp.zeros((), loss.dtype)
    if match_output:
        if s0 is None:
            raise ValueError("sigma_vae_loss: output_match_weight > 0 needs state0 (B, 6)")
        bicycle = config.bicycle()
        x_prior = hold_current_steering(squash(u_prior, norm, config, c[:, -1, 2]), context,
                                        config)
        expert = jax.lax.stop_gradient(
            output_features(rollout_bicycle(s0, x, bicycle), s0[:, 3]))
        prior_f = output_features(rollout_bicycle(s0, x_prior, bicycle), s0[:, 3])
        scale = jnp.std(expert, axis=0) + 1e-3  # unit-free features, as the kernel assumes
        # Unbiased: prior draw i is paired with snippet i only through its context.
        out_mmd = conditional_mmd(prior_f / scale, expert / scale, c[:, -1, 2],
                                  config.prior_match_bandwidth, unbiased=True,
                                  scales=OUTPUT_MMD_SCALES)
        loss = loss + config.output_match_weight * out_mmd
    metrics = {
        "loss": loss,
        "nll": jnp.mean(nll),
        "kl": jnp.mean(kl),
        "mse": mse,
        "log_sigma": log_sigmas[0],
        "sigma": jnp.exp(log_sigmas[0]),
        "sigma_channels": jnp.exp(log_sigmas),
        "kl_per_dim": jnp.mean(kl_dims, axis=0),
        "prior_mmd": mmd,
        "output_mmd": out_mmd,
    }
    return loss, (new_stats, metrics)


def save_vae(model: VAEModel, directory: str | Path) -> Path:
    """Write `model` to `directory` (arrays as .npz, config as JSON). Returns the folder."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    leaves = {"params": model.params, "batch_stats": model.batch_stats, "norm": model.norm}
    save_tree(leaves, directory / "vae_arrays.npz")
    (directory / "vae_config.json").write_text(json.dumps(model.config.to_dict(), indent=1))
    return directory


def load_vae(directory: str | Path) -> VAEModel:
    """Read a model written by `save_vae`. Raises ValueError naming a missing/bad file."""
    directory = Path(directory)
    cfg_path, arr_path = directory / "vae_config.json", directory / "vae_arrays.npz"
    for p in (cfg_path, arr_path):
        if not p.is_file():
            raise ValueError(f"load_vae: missing {p}")
    config = VAEConfig.from_dict(json.loads(cfg_path.read_text()))
    norm0 = compute_normalizer(np.zeros((1, 1, 2)), np.zeros((1, 1, config.context_channels)))
    template = jax.eval_shape(lambda k: init_vae(config, norm0, key=k), jax.random.PRNGKey(0))
    target = {"params": template.params, "batch_stats": template.batch_stats,
              "norm": template.norm}
    tree = load_tree(arr_path, target, "load_vae")
    return VAEModel(tree["params"], tree["batch_stats"], tree["norm"], config)
