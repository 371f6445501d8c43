"""Conditional neural autoregressive flow with deep sigmoidal transforms (NAF-DSF).

Huang et al. 2018, "Neural Autoregressive Flows": one flow layer maps x (D,) to y (D,) with

    y_i = logit( (1 - delta) * s_i + delta / 2 ),
    s_i = sum_k w_ik * sigmoid(a_ik * x_i + b_ik),      k = 1..K,

where (a_i, b_i, w_i) = conditioner(x_{<i}, c) come from a MADE network over x and the
scene context c (C,), with a_ik = softplus(.) + A_MIN > 0 and w_i = softmax(.) on the
simplex. y_i is strictly increasing in x_i, so the Jacobian dy/dx is lower triangular with
a positive diagonal

    log dy_i/dx_i = log(1 - delta) - log p_i - log(1 - p_i)
                    + LSE_k[ log w_ik + log a_ik + log sig(u_ik) + log sig(-u_ik) ],

    u_ik = a_ik x_i + b_ik,   p_i = (1 - delta) s_i + delta / 2.

Everything is evaluated in log space (log s_i = LSE_k[log w_ik + log sig(u_ik)], and
log(1 - s_i) = LSE_k[log w_ik + log sig(-u_ik)]) so no sigmoid saturates to 0 or 1 in
float32. The delta-squeeze p = (1-delta) s + delta/2 is the reference implementation's
small-delta clamping (delta = 1e-6): it keeps p in [delta/2, 1 - delta/2], so every layer
output is bounded, |y| <= logit(1 - delta/2) (about 14.5 for delta = 1e-6), and the map stays a
smooth bijection onto that interval.

Identity at init: the last hidden layer of every conditioner starts with zero weights and
bias, so its ELU activations are exactly 0 and the conditioner outputs exactly its output
bias, chosen as a = 1, b = 0, w uniform. Then s = sigmoid(x) and y = logit((1-delta)
sigmoid(x) + delta/2), which is x up to |y - x| <= delta/2 * (2 + exp|x|) (and exactly x
for delta = 0). The output weights are random (masked), so the K components are not
symmetric and all of them learn; gradients reach the zeroed layer through them.

Direction: sampling is in the IAF direction. `forward_and_log_det` maps z0 -> zN in one
parallel conditioner pass per layer; log q(zN) = log N(z0; 0, I) - sum_layers log|det|.
The inverse (density of given points) solves each layer by bisection on [-B, B]
(`FlowConfig.bound`) per dimension, in autoregressive order: D sweeps, each one a
conditioner pass followed by a vectorised bisection of every dimension; after sweep i the
first i dimensions are exact. A point whose preimage lies outside [-B, B] is clipped to the
bound (the returned log-density is then that of the clipped preimage); with B = 16 >
logit(1 - delta/2) every intermediate a forward pass produces is inside, so only base
samples |z0| > 16 (probability < 1e-57 per coordinate) and target points outside the flow's
range |zN| > logit(1 - delta/2) are affected. `in_range` reports the latter.

Layers are separated by a reversal of the coordinates; a final reversal (when the layer
count is odd) makes the composed permutation the identity, so zN's coordinates line up
with z0's and the whole flow starts as the identity.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.models.arrays import ModelFileError, load_json, load_tree, save_tree
from flowplan_jax.models.encoder import EncoderConfig, encode_scene, init_encoder
from flowplan_jax.models.inputs import ObservationSizes
from flowplan_jax.types import Observation, Scene

Params = dict[str, Any]

A_MIN = 1e-5  # floor on the sigmoid slopes a_ik, keeps log a finite
LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    """Static hyperparameters of the conditional NAF-DSF.

    - `dim`: D, the dimension of the flow variable (VAE latent, or 2T controls for "naf").
    - `num_layers`: number of DSF flow layers (reversals in between).
    - `hidden`: units per conditioner hidden layer; `num_hidden_layers`: how many
      (paper: 3 x 256, ELU).
    - `num_components`: K sigmoids per dimension.
    - `context_dim`: C, the size of the scene context vector (0 for an unconditional flow).
    - `delta`: the squeeze of the reference implementation (see module docstring).
    - `bound`: B, the bisection interval [-B, B] of the inverse.
    - `bisection_steps`: bisection halvings per autoregressive sweep (interval width 2B / 2^n).
    - `accel_offset`: m/s^2 per unit of the variable's last coordinate, which is then a
      constant acceleration offset added to the decoded plan ("flowplan" only, 0 = none;
      see `samplers.learned.latent_ops`). Recorded here so a saved model decodes the same.
    """

    dim: int = 5
    num_layers: int = 4
    hidden: int = 256
    num_hidden_layers: int = 3
    num_components: int = 8
    context_dim: int = 64
    delta: float = 1e-6
    bound: float = 16.0
    bisection_steps: int = 40
    accel_offset: float = 0.0

    def __post_init__(self) -> None:
        for name in ("dim", "num_layers", "hidden", "num_hidden_layers", "num_components"):
            if getattr(self, name) < 1:
                raise ValueError(f"FlowConfig.{name}: must be >= 1, got {getattr(self, name)}")
        if self.context_dim < 0:
            raise ValueError(f"FlowConfig.context_dim: must be >= 0, got {self.context_dim}")
        if not 0.0 <= self.delta < 1.0:
            raise ValueError(f"FlowConfig.delta: must be in [0, 1), got {self.delta}")
        if self.bound <= 0:
            raise ValueError(f"FlowConfig.bound: must be positive, got {self.bound}")
        if not self.accel_offset >= 0:
            raise ValueError(f"FlowConfig.accel_offset: must be >= 0 m/s^2, got "
                             f"{self.accel_offset}")
        if self.bisection_steps < 1:
            raise ValueError(
                f"FlowConfig.bisection_steps: must be >= 1, got {self.bisection_steps}"
            )

    @property
    def num_params_per_dim(self) -> int:
        """3K conditioner outputs per dimension: raw a, b, w logits."""
        return 3 * self.num_components

    @property
    def output_bound(self) -> float:
        """logit(1 - delta/2): every layer output satisfies |y| <= this (inf for delta = 0)."""
        if self.delta == 0:
            return math.inf
        return math.log(1.0 - self.delta / 2) - math.log(self.delta / 2)


# --------------------------------------------------------------------------------------
# MADE conditioner
# --------------------------------------------------------------------------------------


def made_masks(dim: int, hidden: int, num_layers: int, context_dim: int) -> list[np.ndarray]:
    """Autoregressive connectivity masks of a conditional MADE (float32 0/1 numpy arrays).

    Degrees: input dimension i has degree i+1 (i = 0..D-1); hidden unit j has degree
    j mod D (0..D-1; degree-0 units see only the context); output dimension i has degree
    i+1. Connections: input -> hidden where deg_h >= deg_in, hidden -> hidden where
    deg_l >= deg_(l-1), hidden -> output where deg_out > deg_h (strict). Context inputs
    connect to every first-layer hidden unit. So output i depends on x_{<i} and c only.

    Returns `num_layers + 1` masks: `(D + C, hidden)` for the first layer (the D latent rows
    first, then C context rows of ones), `(hidden, hidden)` for each further hidden layer,
    and `(hidden, D)` for the output layer (repeat its columns per output parameter).
    """
    if dim < 1 or hidden < 1 or num_layers < 1 or context_dim < 0:
        raise ValueError(
            f"made_masks: need dim, hidden, num_layers >= 1 and context_dim >= 0, got "
            f"{dim}, {hidden}, {num_layers}, {context_dim}"
        )
    deg_in = np.arange(1, dim + 1)
    deg_h = np.arange(hidden) % dim
    first = (deg_h[None, :] >= deg_in[:, None]).astype(np.float32)
    first = np.concatenate([first, np.ones((context_dim, hidden), np.float32)], axis=0)
    masks = [first]
    for _ in range(num_layers - 1):
        masks.append((deg_h[None, :] >= deg_h[:, None]).astype(np.float32))
    masks.append((deg_in[None, :] > deg_h[:, None]).astype(np.float32))
    return masks


def _layer_masks(config: FlowConfig) -> list[np.ndarray]:
    masks = made_masks(config.dim, config.hidden, config.num_hidden_layers, config.context_dim)
    # Output columns are laid out (D, 3K) -> D*3K, parameter-fastest.
    masks[-1] = np.repeat(masks[-1], config.num_params_per_dim, axis=1)
    return masks


def _identity_output_bias(config: FlowConfig) -> np.ndarray:
    """Output bias giving a = 1, b = 0, w uniform for every dimension, shape `(D * 3K,)`."""
    k = config.num_components
    raw_a = math.log(math.expm1(1.0 - A_MIN))  # softplus(raw_a) + A_MIN = 1
    per_dim = np.concatenate([np.full(k, raw_a), np.zeros(k), np.zeros(k)]).astype(np.float32)
    return np.tile(per_dim, config.dim)


def init_layer_params(config: FlowConfig, key: jax.Array) -> Params:
    """Parameters of one flow layer's conditioner (identity at init, see module docstring).

    Keys `w{l}`, `b{l}` for l = 0..num_hidden_layers (the last is the output layer).
    Shapes: w0 `(D + C, hidden)`, w1.. `(hidden, hidden)`, output `(hidden, D * 3K)`.
    """
    masks = _layer_masks(config)
    # One normal draw sliced into the weight matrices (threefry compiles slowly on CPU).
    sizes = np.cumsum([0] + [m.size for m in masks])
    noise = jax.random.normal(key, (int(sizes[-1]),), jnp.float32)
    params: Params = {}
    n_hidden = config.num_hidden_layers
    for i, m in enumerate(masks):
        fan_in = np.maximum(m.sum(axis=0), 1.0)  # effective fan-in per unit under the mask
        w = noise[sizes[i] : sizes[i + 1]].reshape(m.shape) * jnp.asarray(1.0 / np.sqrt(fan_in))
        b = jnp.zeros((m.shape[1],), jnp.float32)
        if i == n_hidden - 1:  # the last hidden layer: zero, so activations start at exactly 0
            w = jnp.zeros_like(w)
        if i == n_hidden:  # output layer: bias for the identity
            w = w * 0.1
            b = jnp.asarray(_identity_output_bias(config))
        params[f"w{i}"] = w * jnp.asarray(m)
        params[f"b{i}"] = b
    return params


def init_flow_params(config: FlowConfig, key: jax.Array) -> Params:
    """Parameters of the whole flow: `{"layers": layer params stacked on a leading
    `(num_layers,)` axis}` (so the layers run under one `lax.scan`). Jitted (one compile
    per config)."""
    return _init_flow_params(config, key)


@functools.partial(jax.jit, static_argnums=0)
def _init_flow_params(config: FlowConfig, key: jax.Array) -> Params:
    keys = jax.random.split(key, config.num_layers)
    return {"layers": jax.vmap(lambda k: init_layer_params(config, k))(keys)}


def _elu(h: jax.Array) -> jax.Array:
    """ELU written as `exp(min(h, 0)) - 1` below 0: the same function (within 1e-7) and
    gradient as `jax.nn.elu`, 15 % cheaper on XLA:CPU than its `expm1`."""
    return jnp.where(h > 0.0, h, jnp.exp(jnp.minimum(h, 0.0)) - 1.0)


def conditioner(layer_params: Params, x: jax.Array, context: jax.Array, config: FlowConfig):
    """MADE conditioner of one layer for one example.

    Args: `x` `(D,)`, `context` `(C,)`. Returns `(raw_a, b, w_logits)`, each `(D, K)`;
    row i depends only on x_{<i} and the context. Masks are re-applied so the
    autoregressive structure holds for any parameter values.
    """
    masks = _layer_masks(config)
    n = config.num_hidden_layers
    w0 = layer_params["w0"] * masks[0]
    # The context half of the first layer does not depend on x, so under vmap over samples
    # it is computed once per scene rather than once per sample.
    h = x @ w0[: config.dim] + context @ w0[config.dim :] + layer_params["b0"]
    for i in range(1, n + 1):
        h = _elu(h)
        h = h @ (layer_params[f"w{i}"] * masks[i]) + layer_params[f"b{i}"]
    k = config.num_components
    out = h.reshape(config.dim, 3 * k)
    return out[:, :k], out[:, k : 2 * k], out[:, 2 * k :]


def conditioner_batched(
    layer_params: Params, xt: jax.Array, context: jax.Array, config: FlowConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`conditioner` for N examples of one context, feature-major (samples minor).

    Args: `xt` `(D, N)`, `context` `(C,)`. Returns `(raw_a, b, w_logits)`, each
    `(D, K, N)`: column n equals `conditioner(layer_params, xt[:, n], context)` transposed.
    The context's share of the first layer is computed once.
    """
    masks = _layer_masks(config)
    n = config.num_hidden_layers
    w0 = layer_params["w0"] * masks[0]
    h = w0[: config.dim].T @ xt + (context @ w0[config.dim :] + layer_params["b0"])[:, None]
    for i in range(1, n + 1):
        h = _elu(h)
        h = (layer_params[f"w{i}"] * masks[i]).T @ h + layer_params[f"b{i}"][:, None]
    k = config.num_components
    out = h.reshape(config.dim, 3 * k, xt.shape[-1])
    return out[:, :k], out[:, k : 2 * k], out[:, 2 * k :]


# --------------------------------------------------------------------------------------
# Deep sigmoidal transform (elementwise, given the conditioner outputs)
# --------------------------------------------------------------------------------------


def _log_sigmoid(u: jax.Array) -> jax.Array:
    return -jax.nn.softplus(-u)


def dsf_transform(
    x: jax.Array,
    raw_a: jax.Array,
    b: jax.Array,
    w_logits: jax.Array,
    delta: float,
    component_axis: int = -1,
) -> tuple[jax.Array, jax.Array]:
    """Deep sigmoidal flow, elementwise: `x` `(...,)`, parameters `(..., K)`.

    `component_axis` is where the K components sit in the parameters (`x` has no such
    axis): -1 by default; the batched sampler passes `(D, K, N)` parameters with -2, so
    that the samples lie on the minor axis (3x faster on a CPU than `(N, D, K)`, where
    every reduction runs over 4-8 contiguous floats).

    Returns `(y, log_dy_dx)`, both shaped like `x`; formulas in the module docstring.
    Finite for every finite input. With `delta > 0` (the default) the mixture is evaluated
    in linear space, scaled per element so that nothing underflows where it matters: with
    `m = min_k |u_k|` and `e_k = exp(m - |u_k|)` (<= 1, one exp per component),
    sigmoid(+-u_k) are `1 / (1 + E e_k)` and `E e_k / (1 + E e_k)` with `E = exp(-m)`, and

        ds/dx = E * sum_k w_k a_k e_k / (1 + E e_k)^2,   log ds/dx = -m + log(sum ...),

    where the sum holds the k = argmin term `w_k a_k / (1 + E)^2`, so its log is finite.
    s and 1 - s are both sums of sigmoids (never `1 - s`), so neither loses precision near
    0 or 1, and the delta-squeeze bounds log p and log(1 - p). This costs 4 transcendentals
    per component instead of the 9 of the log-sum-exp form (which `delta = 0` still uses,
    because there an underflowing s would give an infinite y); on a CPU the sampler's DSF
    layers were the bottleneck of planning with 1024 samples.
    """
    ax = component_axis
    a = jax.nn.softplus(raw_a) + A_MIN
    u = a * jnp.expand_dims(x, ax) + b
    if delta <= 0:
        log_w = jax.nn.log_softmax(w_logits, axis=ax)
        ls_pos = _log_sigmoid(u)
        ls_neg = ls_pos - u  # log sigmoid(-u) = log sigmoid(u) - u
        log_p = jax.nn.logsumexp(log_w + ls_pos, axis=ax)  # log s
        log_1mp = jax.nn.logsumexp(log_w + ls_neg, axis=ax)  # log (1 - s)
        log_ds = jax.nn.logsumexp(log_w + jnp.log(a) + ls_pos + ls_neg, axis=ax)
        return log_p - log_1mp, log_ds - log_p - log_1mp
    w = jax.nn.softmax(w_logits, axis=ax)
    abs_u = jnp.abs(u)
    # The result does not depend on the shift m (it cancels), so stopping its gradient is
    # exact; it also avoids the min's tie-count gradient, which is 0 / 0 where XLA fuses
    # and recomputes |u| with another rounding than the reduction saw.
    m = jax.lax.stop_gradient(jnp.min(abs_u, axis=ax))  # (...,)
    big_e = jnp.expand_dims(jnp.exp(-m), ax)
    e = jnp.exp(jnp.expand_dims(m, ax) - abs_u)  # (..., K), in (0, 1]
    ee = big_e * e  # exp(-|u|)
    r = 1.0 / (1.0 + ee)
    sig_far = ee * r  # sigmoid(-|u|)
    pos = u >= 0.0
    s = jnp.sum(w * jnp.where(pos, r, sig_far), axis=ax)
    one_minus_s = jnp.sum(w * jnp.where(pos, sig_far, r), axis=ax)
    ds_scaled = jnp.sum(w * a * e * r * r, axis=ax)  # ds/dx / E
    scale = 1.0 - delta
    log_p = jnp.log(scale * s + 0.5 * delta)
    log_1mp = jnp.log(scale * one_minus_s + 0.5 * delta)
    log_ds = jnp.log(jnp.maximum(ds_scaled, jnp.finfo(jnp.float32).tiny)) - m
    y = log_p - log_1mp
    log_det = math.log1p(-delta) + log_ds - log_p - log_1mp
    return y, log_det


def _dsf_value(x, raw_a, b, w_logits, delta):
    return dsf_transform(x, raw_a, b, w_logits, delta)[0]


def layer_forward(
    layer_params: Params, x: jax.Array, context: jax.Array, config: FlowConfig
) -> tuple[jax.Array, jax.Array]:
    """One DSF layer, x `(D,)` -> (y `(D,)`, scalar log|det dy/dx|); Jacobian lower-triangular."""
    raw_a, b, w_logits = conditioner(layer_params, x, context, config)
    y, log_det = dsf_transform(x, raw_a, b, w_logits, config.delta)
    return y, jnp.sum(log_det)


def layer_inverse(
    layer_params: Params, y: jax.Array, context: jax.Array, config: FlowConfig
) -> jax.Array:
    """Inverse of `layer_forward` by bisection on [-B, B]: y `(D,)` -> x `(D,)`.

    D autoregressive sweeps (`lax.fori_loop`); in each, the conditioner is evaluated at the
    current estimate and every dimension is bisected `bisection_steps` times. Preimages
    outside [-B, B] come back clipped to the bound.
    """
    bound = config.bound

    def bisect(raw_a, b, w_logits):
        lo = jnp.full_like(y, -bound)
        hi = jnp.full_like(y, bound)

        def step(_, carry):
            lo, hi = carry
            mid = 0.5 * (lo + hi)
            above = _dsf_value(mid, raw_a, b, w_logits, config.delta) > y
            return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

        lo, hi = jax.lax.fori_loop(0, config.bisection_steps, step, (lo, hi))
        return 0.5 * (lo + hi)

    def sweep(_, x):
        raw_a, b, w_logits = conditioner(layer_params, x, context, config)
        return bisect(raw_a, b, w_logits)

    return jax.lax.fori_loop(0, config.dim, sweep, jnp.zeros_like(y))


# --------------------------------------------------------------------------------------
# The flow: stacked layers with reversals
# --------------------------------------------------------------------------------------


def _check_inputs(x: jax.Array, context: jax.Array, config: FlowConfig, name: str) -> None:
    if x.ndim != 1 or x.shape[0] != config.dim:
        raise ValueError(f"flow: {name} must have shape ({config.dim},), got {x.shape}")
    if context.ndim != 1 or context.shape[0] != config.context_dim:
        raise ValueError(
            f"flow: context must have shape ({config.context_dim},), got {context.shape}"
        )


def forward_and_log_det(
    params: Params, z0: jax.Array, context: jax.Array, config: FlowConfig
) -> tuple[jax.Array, jax.Array]:
    """Flow forward (IAF direction) for one example: z0 `(D,)` -> (zN `(D,)`, sum log|det|).

    One conditioner pass per layer; the coordinates are reversed after every layer and once
    more at the end when the layer count is odd, so the composed permutation is the
    identity and the whole flow is (numerically) the identity at init.
    """
    _check_inputs(z0, context, config, "z0")

    def body(carry, lp):
        x, total = carry
        y, ld = layer_forward(lp, x, context, config)
        return (y[::-1], total + ld), None

    (zn, log_det), _ = jax.lax.scan(body, (z0, jnp.zeros((), z0.dtype)), params["layers"])
    if config.num_layers % 2 == 1:  # total permutation = identity
        zn = zn[::-1]
    return zn, log_det


UNROLL_MIN_SAMPLES = 256  # `forward_and_log_det_batched` unrolls its layers from here on
BATCHED_MIN_SAMPLES = 64  # `sample_and_log_prob` runs feature-major from here on


def forward_and_log_det_batched(
    params: Params, z0: jax.Array, context: jax.Array, config: FlowConfig
) -> tuple[jax.Array, jax.Array]:
    """`forward_and_log_det` of N examples with one context: z0 `(N, D)` -> (zN `(N, D)`,
    log|det| `(N,)`), equal to the vmapped per-example map to float tolerance.

    The layers run feature-major, `(D, N)` activations and `(D, K, N)` DSF parameters
    (`conditioner_batched`, `dsf_transform(component_axis=-2)`), so every elementwise
    op and every reduction over the K components streams contiguous rows of N samples.
    """
    z0 = jnp.asarray(z0)
    if z0.ndim != 2 or z0.shape[-1] != config.dim:
        raise ValueError(f"flow: z0 must have shape (N, {config.dim}), got {z0.shape}")
    _check_inputs(z0[0], context, config, "z0")

    def body(carry, lp):
        x, total = carry  # (D, N), (N,)
        raw_a, b, w_logits = conditioner_batched(lp, x, context, config)
        y, ld = dsf_transform(x, raw_a, b, w_logits, config.delta, component_axis=-2)
        return (y[::-1], total + jnp.sum(ld, axis=0)), None

    # From a few hundred samples on, the unrolled layers are ~10 % faster on a CPU (XLA
    # fuses across layer boundaries); below that the loop is as fast or faster (fewer
    # kernels to launch).
    unroll = config.num_layers if z0.shape[0] >= UNROLL_MIN_SAMPLES else 1
    init = (z0.T, jnp.zeros(z0.shape[:1], z0.dtype))
    (zt, log_det), _ = jax.lax.scan(body, init, params["layers"], unroll=unroll)
    if config.num_layers % 2 == 1:  # total permutation = identity
        zt = zt[::-1]
    return zt.T, log_det


def inverse_and_log_det(
    params: Params, zn: jax.Array, context: jax.Array, config: FlowConfig
) -> tuple[jax.Array, jax.Array]:
    """Flow inverse for one example: zN `(D,)` -> (z0 `(D,)`, sum log|det dz0/dzN|).

    Layers are inverted last to first by `layer_inverse` (bisection; see module docstring
    for the bounds). The log-det is minus the forward log-det at the recovered z0, so
    `log_prob` is consistent with `forward_and_log_det` at the recovered preimage.
    """
    _check_inputs(zn, context, config, "zN")
    y0 = zn[::-1] if config.num_layers % 2 == 1 else zn

    def body(y, lp):
        return layer_inverse(lp, y[::-1], context, config), None  # undo this layer's reversal

    rev_layers = jax.tree.map(lambda a: a[::-1], params["layers"])
    z0, _ = jax.lax.scan(body, y0, rev_layers)
    _, log_det = forward_and_log_det(params, z0, context, config)
    return z0, -log_det


def standard_normal_log_prob(z: jax.Array) -> jax.Array:
    """log N(z; 0, I) summed over the last axis: `(..., D)` -> `(...)`."""
    return -0.5 * jnp.sum(z * z, axis=-1) - 0.5 * z.shape[-1] * LOG_2PI


def sample_and_log_prob(
    params: Params, context: jax.Array, config: FlowConfig, *, key: jax.Array, n: int
) -> tuple[jax.Array, jax.Array]:
    """Draw `n` samples for one context `(C,)`: returns (zN `(n, D)`, log q(zN) `(n,)`).

    One parallel forward pass over the samples: z0 ~ N(0, I),
    log q(zN) = log N(z0) - log|det dzN/dz0|. From `BATCHED_MIN_SAMPLES` samples on it runs
    feature-major (`forward_and_log_det_batched`, 1.3x faster plans at n = 1024); below,
    the per-example map under vmap, which is as fast at n = 16 and 4-11 % faster for
    training (vmapped over a batch of scenes with 16 samples each).
    """
    z0 = jax.random.normal(key, (n, config.dim), jnp.float32)
    if n >= BATCHED_MIN_SAMPLES:
        zn, log_det = forward_and_log_det_batched(params, z0, context, config)
    else:
        zn, log_det = jax.vmap(lambda z: forward_and_log_det(params, z, context, config))(z0)
    return zn, standard_normal_log_prob(z0) - log_det


def log_prob(params: Params, zn: jax.Array, context: jax.Array, config: FlowConfig) -> jax.Array:
    """log q(zN | context) of given points `zN` `(..., D)` with one context `(C,)` -> `(...)`.

    Through the bisection inverse: log q = log N(z0) + log|det dz0/dzN|.
    """
    zn = jnp.asarray(zn)
    if zn.ndim < 1 or zn.shape[-1] != config.dim:
        raise ValueError(f"flow.log_prob: zN must have shape (..., {config.dim}), got {zn.shape}")
    flat = zn.reshape(-1, config.dim)
    z0, ld = jax.vmap(lambda z: inverse_and_log_det(params, z, context, config))(flat)
    return (standard_normal_log_prob(z0) + ld).reshape(zn.shape[:-1])


def inverse_sample(
    params: Params, context: jax.Array, config: FlowConfig, *, key: jax.Array, n: int
) -> tuple[jax.Array, jax.Array]:
    """Sample through the inverse (the "il" variant, a flow trained as zN -> z0 by MLE):

    z ~ N(0, I), x = inverse(z); returns (x `(n, D)`, log q(x) `(n,)`) with
    log q(x) = log N(forward(x)) + log|det d forward/dx| = log N(z) - log|det dx/dz|.
    """
    z = jax.random.normal(key, (n, config.dim), jnp.float32)
    x, ld_inv = jax.vmap(lambda v: inverse_and_log_det(params, v, context, config))(z)
    return x, standard_normal_log_prob(z) - ld_inv


def in_range(zn: jax.Array, config: FlowConfig) -> jax.Array:
    """True where every coordinate of `zN` `(..., D)` lies inside the flow's range."""
    return jnp.all(jnp.abs(zn) < min(config.output_bound, config.bound), axis=-1)


# --------------------------------------------------------------------------------------
# Batched bijector view (distrax-style method names; no distrax dependency)
# --------------------------------------------------------------------------------------


class ConditionalDSF:
    """The flow as a bijector with the context closed over (z0 -> zN, any batch shape).

    `forward_and_log_det(x)` takes `x` `(..., D)` and returns `(y (..., D), log_det (...))`
    (vmapped `forward_and_log_det` above); `inverse_and_log_det` runs the bisection inverse.
    The method names follow `distrax.Bijector`, which this class subclassed before distrax
    was dropped from the dependencies. With a standard normal base, `y, ld =
    forward_and_log_det(x)` has log-density `standard_normal_log_prob(x) - ld` (`log_prob`).
    """

    def __init__(self, params: Params, context: jax.Array, config: FlowConfig):
        self._params = params
        self._context = context
        self._config = config

    def _map(self, fn, x):
        x = jnp.asarray(x)
        batch = x.shape[:-1]
        flat = x.reshape(-1, self._config.dim)
        y, ld = jax.vmap(lambda v: fn(self._params, v, self._context, self._config))(flat)
        return y.reshape(x.shape), ld.reshape(batch)

    def forward_and_log_det(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self._map(forward_and_log_det, x)

    def inverse_and_log_det(self, y: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self._map(inverse_and_log_det, y)


def data_log_prob(
    params: Params, x: jax.Array, context: jax.Array, config: FlowConfig
) -> jax.Array:
    """log-density of `x` `(..., D)` when the flow is used in the MAF direction (x -> z0):

    log p(x) = log N(forward(x)) + log|det d forward/dx|, one parallel pass, differentiable.
    This is the maximum-likelihood objective of the "il" variant; its samples come from
    `inverse_sample`, whose `log q` is this same density.
    """
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[-1] != config.dim:
        raise ValueError(
            f"flow.data_log_prob: x must have shape (..., {config.dim}), got {x.shape}"
        )
    flat = x.reshape(-1, config.dim)
    z, ld = jax.vmap(lambda v: forward_and_log_det(params, v, context, config))(flat)
    return (standard_normal_log_prob(z) + ld).reshape(x.shape[:-1])


# --------------------------------------------------------------------------------------
# A trained conditional flow: flow + scene encoder weights, for the planner
# --------------------------------------------------------------------------------------

DIRECTIONS = ("iaf", "maf")


@flax.struct.dataclass
class ConditionalFlowModel:
    """A trained scene-conditioned flow as one pytree (what the planner's samplers take).

    - `flow_params`: `init_flow_params` layout; `encoder_params`: `SceneEncoder` params.
    - `flow_config`, `encoder_config`: static.
    - `direction`: "iaf" (trained by reverse KL, sampled forward in one parallel pass:
      "flowplan", "naf") or "maf" (trained by maximum likelihood in the data -> base
      direction and sampled through the bisection inverse: "il").
    - `input_sizes`: the `ObservationSizes` the encoder was built for (stored with the
      model so that `load_flow_model` needs no example scene); None when unknown.

    `log_prob(z, context)` is the density the model samples from in both cases.
    """

    flow_params: Any
    encoder_params: Any
    flow_config: FlowConfig = flax.struct.field(pytree_node=False)
    encoder_config: EncoderConfig = flax.struct.field(pytree_node=False)
    direction: str = flax.struct.field(pytree_node=False, default="iaf")
    input_sizes: ObservationSizes | None = flax.struct.field(pytree_node=False, default=None)

    def context(self, scene: Scene) -> jax.Array:
        """Context `(C,)` of one unbatched scene."""
        return encode_scene(self.encoder_params, scene, self.encoder_config)

    def sample(self, context: jax.Array, *, key: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
        """`n` samples `(n, D)` and their log-density `(n,)` for one context."""
        if self.direction == "maf":
            return inverse_sample(self.flow_params, context, self.flow_config, key=key, n=n)
        return sample_and_log_prob(self.flow_params, context, self.flow_config, key=key, n=n)

    def inverse_sample(
        self, context: jax.Array, *, key: jax.Array, n: int
    ) -> tuple[jax.Array, jax.Array]:
        """Samples through the bisection inverse (the "il" model's sampler)."""
        return inverse_sample(self.flow_params, context, self.flow_config, key=key, n=n)

    def log_prob(self, z: jax.Array, context: jax.Array) -> jax.Array:
        """log-density `(...)` of `z` `(..., D)` under the model's sampling distribution."""
        if self.direction == "maf":
            return data_log_prob(self.flow_params, z, context, self.flow_config)
        return log_prob(self.flow_params, z, context, self.flow_config)


def save_flow_model(model: ConditionalFlowModel, directory: str | Path) -> Path:
    """Write `model` to `directory` (`flow_arrays.npz` + `flow_config.json`, which records
    the configs, the direction and the `input_sizes`)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_tree({"flow": model.flow_params, "encoder": model.encoder_params},
              directory / "flow_arrays.npz")
    meta = {"flow_config": dataclasses.asdict(model.flow_config),
            "encoder_config": dataclasses.asdict(model.encoder_config),
            "direction": model.direction}
    if model.input_sizes is not None:
        meta["input_sizes"] = model.input_sizes.to_dict()
    (directory / "flow_config.json").write_text(json.dumps(meta, indent=1))
    return directory


def flow_template(
    flow_config: FlowConfig, encoder_config: EncoderConfig, sizes: ObservationSizes
) -> dict[str, Any]:
    """`{"flow": ..., "encoder": ...}` parameter shapes (`jax.ShapeDtypeStruct` leaves) of a
    model for observations of `sizes`, by `jax.eval_shape` (nothing is initialised)."""
    key = jax.random.key(0)
    return {
        "flow": jax.eval_shape(lambda k: init_flow_params(flow_config, k), key),
        "encoder": jax.eval_shape(
            lambda k, obs: init_encoder(encoder_config, obs, key=k), key, sizes.template()
        ),
    }


def load_flow_model(
    directory: str | Path, example_scene: Scene | Observation | None = None
) -> ConditionalFlowModel:
    """Read a model written by `save_flow_model`.

    The encoder's input shapes come from the stored `input_sizes`; `example_scene` (one
    unbatched scene or observation) is needed only for a folder written before they were
    stored (without either, the package's default sizes are assumed). Raises
    `ModelFileError` naming a missing or bad file.
    """
    directory = Path(directory)
    cfg_path, arr_path = directory / "flow_config.json", directory / "flow_arrays.npz"
    for p in (cfg_path, arr_path):
        if not p.is_file():
            raise ModelFileError(p, "load_flow_model: missing model file")
    meta = load_json(cfg_path, "load_flow_model")
    if not isinstance(meta, dict) or meta.get("direction") not in DIRECTIONS:
        got = meta.get("direction") if isinstance(meta, dict) else meta
        raise ModelFileError(
            cfg_path, f"load_flow_model: direction {got!r} is not one of {DIRECTIONS}"
        )
    fcfg = FlowConfig(**meta["flow_config"])
    ecfg = EncoderConfig(**meta["encoder_config"])
    stored = meta.get("input_sizes")
    if stored is not None:
        sizes = ObservationSizes.from_dict(stored)
    elif example_scene is not None:
        sizes = ObservationSizes.of(example_scene)
    else:
        sizes = ObservationSizes()
    try:
        tree = load_tree(arr_path, flow_template(fcfg, ecfg, sizes), "load_flow_model")
    except ModelFileError as err:
        if stored is not None or example_scene is not None:
            raise
        raise ModelFileError(
            arr_path, f"load_flow_model: {cfg_path.name} has no input_sizes (written by an "
            f"older version) and the default sizes {sizes.to_dict()} do not fit ({err}); pass "
            "example_scene= or re-save the model",
        ) from err
    return ConditionalFlowModel(tree["flow"], tree["encoder"], fcfg, ecfg, meta["direction"],
                                sizes)
