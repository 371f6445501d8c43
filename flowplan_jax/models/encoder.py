"""Scene encoder: one `Observation` (or `Scene`) -> a context vector `(C,)` for the flow.

The paper conditions the flow on a detector backbone's feature map; we have object-level
scenes instead, so the context is built from them (all in the ego frame at t0):

- ego: the history Trajectory `(H+1, 6)`, `history_controls` `(H, 2)` and `ego_size` `(2,)`,
  flattened -> MLP.
- lanes: the 3 lane options (`Observation.lanes`: the route centerline, the left and the
  right adjacent lane, `(3, P, 2)`) with their masks `(3, P)`, flattened (order matters:
  they are polylines, and which lane is which) after zeroing the padded points (a missing
  side lane is all zeros with an all-False mask), plus the speed limit / `speed_scale` and
  a "speed limit known" flag -> MLP.
- actors: per actor [x, y, cos h, sin h, speed, length, width, its K predicted
  trajectories (x, y, cos h, sin h) `(K, T, 4)` and probabilities `(K,)`] -> a shared
  per-actor MLP -> masked max- and mean-pooling over the valid actors, plus the valid
  count / MAX_ACTORS. Pooling makes the context invariant to the actor order, and the
  masking makes it invariant to padding: padded actors (whatever values they hold,
  NaN included) are replaced by zeros before the MLP and excluded from the pools; with no
  valid actor both pools are 0.
- head: concat -> MLP -> context `(C,)`.

Positions are divided by `pos_scale` (m), speeds by `speed_scale` (m/s) so the inputs are
O(1). The module takes one unbatched Observation (a Scene is reduced to its observation:
labels never reach the encoder); callers `vmap` (e.g.
`jax.vmap(lambda s: model.apply(variables, s))(scenes)`).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from flowplan_jax.types import MAX_ACTORS, Observation, Scene, observation_of


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Static sizes of the scene encoder.

    - `context_dim`: C, the output size.
    - `hidden`: width of the ego, route and head MLPs; `actor_hidden`: of the per-actor MLP.
    - `pos_scale` (m), `speed_scale` (m/s), `accel_scale` (m/s^2), `curvature_scale` (1/m),
      `steer_scale` (rad), `size_scale` (m): input normalisation.
    """

    context_dim: int = 64
    hidden: int = 128
    actor_hidden: int = 64
    pos_scale: float = 20.0
    speed_scale: float = 10.0
    accel_scale: float = 3.0
    curvature_scale: float = 0.1
    steer_scale: float = 0.1
    size_scale: float = 5.0

    def __post_init__(self) -> None:
        for name in ("context_dim", "hidden", "actor_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"EncoderConfig.{name}: must be >= 1, got {getattr(self, name)}")


def _mlp(h: jnp.ndarray, widths: tuple[int, ...], name: str) -> jnp.ndarray:
    for i, w in enumerate(widths):
        h = nn.Dense(w, name=f"{name}_{i}")(h)
        if i < len(widths) - 1:
            h = nn.elu(h)
    return h


def _check_scene(scene: Observation) -> None:
    if jnp.ndim(scene.actor_mask) != 1:
        raise ValueError(
            f"SceneEncoder: expects one unbatched Scene (actor_mask (A,)), got actor_mask "
            f"shape {jnp.shape(scene.actor_mask)}; vmap over a batch"
        )
    if jnp.ndim(scene.centerline) != 2 or jnp.shape(scene.centerline)[-1] != 2:
        raise ValueError(f"Scene.centerline: expected (P, 2), got {jnp.shape(scene.centerline)}")
    num_pts = jnp.shape(scene.centerline)[0]
    if jnp.shape(scene.side_lanes) != (2, num_pts, 2):
        raise ValueError(
            f"Scene.side_lanes: expected (2, {num_pts}, 2), got {jnp.shape(scene.side_lanes)}"
        )
    num_act = jnp.shape(scene.actor_mask)[0]
    pr = jnp.shape(scene.predictions)
    if len(pr) != 4 or pr[0] != num_act or pr[3] != 3:
        raise ValueError(f"Scene.predictions: expected ({num_act}, K, T, 3), got {pr}")


class SceneEncoder(nn.Module):
    """Scene -> context `(C,)`; see the module docstring."""

    config: EncoderConfig = EncoderConfig()

    @nn.compact
    def __call__(self, scene: Scene | Observation) -> jnp.ndarray:
        scene = observation_of(scene)
        _check_scene(scene)
        cfg = self.config
        f32 = jnp.float32

        hist = scene.history
        ego = jnp.concatenate([
            jnp.asarray(hist.x, f32) / cfg.pos_scale,
            jnp.asarray(hist.y, f32) / cfg.pos_scale,
            jnp.cos(jnp.asarray(hist.heading, f32)),
            jnp.sin(jnp.asarray(hist.heading, f32)),
            jnp.asarray(hist.speed, f32) / cfg.speed_scale,
            jnp.asarray(hist.acceleration, f32) / cfg.accel_scale,
            jnp.asarray(hist.curvature, f32) / cfg.curvature_scale,
            jnp.asarray(scene.history_controls[:, 0], f32) / cfg.accel_scale,
            jnp.asarray(scene.history_controls[:, 1], f32) / cfg.steer_scale,
            jnp.asarray(scene.ego_size, f32) / cfg.size_scale,
        ])
        ego_h = nn.elu(_mlp(ego, (cfg.hidden, cfg.hidden), "ego"))

        lmask = jnp.asarray(scene.lanes_mask, bool)  # (3, P)
        lanes = jnp.where(lmask[..., None], jnp.asarray(scene.lanes, f32) / cfg.pos_scale, 0.0)
        limit = jnp.asarray(scene.speed_limit, f32)
        route = jnp.concatenate([
            lanes.reshape(-1),
            lmask.astype(f32).reshape(-1),
            (limit / cfg.speed_scale)[None],
            (limit > 0).astype(f32)[None],
        ])
        route_h = nn.elu(_mlp(route, (cfg.hidden, cfg.hidden), "route"))

        amask = jnp.asarray(scene.actor_mask, bool)
        st = jnp.asarray(scene.actor_state, f32)
        pred = jnp.asarray(scene.predictions, f32)
        num_act = amask.shape[0]
        per_actor = jnp.concatenate([
            st[:, :2] / cfg.pos_scale,
            jnp.cos(st[:, 2:3]),
            jnp.sin(st[:, 2:3]),
            st[:, 3:4] / cfg.speed_scale,
            jnp.asarray(scene.actor_size, f32) / cfg.size_scale,
            jnp.asarray(scene.prediction_probs, f32),
            (pred[..., :2] / cfg.pos_scale).reshape(num_act, -1),
            jnp.cos(pred[..., 2]).reshape(num_act, -1),
            jnp.sin(pred[..., 2]).reshape(num_act, -1),
        ], axis=-1)
        per_actor = jnp.where(amask[:, None], per_actor, 0.0)  # padding never reaches the MLP
        act = nn.elu(_mlp(per_actor, (cfg.actor_hidden, cfg.actor_hidden), "actor"))
        count = jnp.sum(amask.astype(f32))
        mean_pool = jnp.sum(jnp.where(amask[:, None], act, 0.0), 0) / jnp.maximum(count, 1.0)
        max_pool = jnp.max(jnp.where(amask[:, None], act, -jnp.inf), 0, initial=-jnp.inf)
        max_pool = jnp.where(count > 0, max_pool, 0.0)
        actors_h = jnp.concatenate([max_pool, mean_pool, (count / MAX_ACTORS)[None]])

        h = jnp.concatenate([ego_h, route_h, actors_h])
        return _mlp(h, (cfg.hidden, cfg.hidden, cfg.context_dim), "head")


def init_encoder(config: EncoderConfig, scene: Scene | Observation, *, key: jax.Array):
    """Parameters of `SceneEncoder(config)` for scenes shaped like `scene` (one scene)."""
    obs = observation_of(scene)
    return jax.jit(lambda k, s: SceneEncoder(config).init(k, s))(key, obs)["params"]


def encode_scene(params, scene: Scene | Observation, config: EncoderConfig) -> jnp.ndarray:
    """Context `(C,)` of one observation (a Scene is reduced to its observation); a pure
    function over the Flax params."""
    return SceneEncoder(config).apply({"params": params}, observation_of(scene))
