"""Safety fallback manoeuvres that the planner always costs next to the learned samples.

The paper names it as a limitation that a learned sampler gives no guarantee that safety
manoeuvres such as maximum braking are in the candidate set; here they are added from
outside, as plain control sequences rolled out by the same bicycle model and costed by the
same cost:

- `max_brake`: the strongest deceleration of the dynamics (`BicycleConfig.min_accel`) while
  tracking the route centerline, until standstill.
- `keep_lane`: zero acceleration (constant speed) while tracking the route centerline.

Lane tracking is a curvature feedback law on the Frenet error of the current state,

    kappa = kappa_ref(s) - k_d * d - k_psi * wrap(psi - psi_ref(s)),
    delta = atan(L * kappa),

evaluated on the rolled-out state at every step (a `lax.scan`). Linearised on a straight
lane (d' = v psi, psi' = v kappa) this gives d'' + v k_psi d' + v^2 k_d d = 0: damping ratio
k_psi / (2 sqrt(k_d)) = 1.06 at every speed, natural frequency sqrt(k_d) v = 0.14 v rad/s.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from flowplan_jax.dynamics import BicycleConfig, initial_state_from, rollout_bicycle
from flowplan_jax.geometry import frenet_to_cartesian, project_to_centerline, wrap_angle
from flowplan_jax.types import Scene, Trajectory

FALLBACK_NAMES = ("max_brake", "keep_lane")


@dataclasses.dataclass(frozen=True)
class FallbackConfig:
    """Gains of the lane-tracking law.

    Attributes:
      lateral_gain: k_d (1/m^2), curvature per metre of lateral offset.
      heading_gain: k_psi (1/m), curvature per radian of heading error.
    """

    lateral_gain: float = 0.02
    heading_gain: float = 0.3


def _track_lane(
    state: jnp.ndarray,
    accels: jnp.ndarray,
    scene: Scene,
    bicycle: BicycleConfig,
    config: FallbackConfig,
) -> jnp.ndarray:
    """Controls `(T, 2)` that follow the centerline with the given accelerations `(T,)`."""

    def body(carry: jnp.ndarray, accel: jnp.ndarray):
        s, d = project_to_centerline(carry[:2], scene.centerline, scene.centerline_mask)
        _, heading_ref, kappa_ref = frenet_to_cartesian(
            s, jnp.zeros_like(s), scene.centerline, scene.centerline_mask
        )
        kappa = (
            kappa_ref
            - config.lateral_gain * d
            - config.heading_gain * wrap_angle(carry[2] - heading_ref)
        )
        steer = jnp.arctan(bicycle.wheelbase * kappa)
        steer = jnp.clip(steer, -bicycle.max_steer, bicycle.max_steer)
        control = jnp.stack([accel, steer])
        nxt = rollout_bicycle(carry, control[None], bicycle)
        return initial_state_from(nxt, -1), control

    _, controls = jax.lax.scan(body, state, accels)
    return controls


def fallback_controls(
    scene: Scene,
    bicycle: BicycleConfig = BicycleConfig(),
    config: FallbackConfig = FallbackConfig(),
) -> jnp.ndarray:
    """Controls of the fallbacks, `(F, T, 2)` in `FALLBACK_NAMES` order (F = 2)."""
    state = initial_state_from(scene.history, -1)
    horizon = scene.expert_controls.shape[-2]
    accels = jnp.stack(
        [
            jnp.full((horizon,), bicycle.min_accel, jnp.float32),
            jnp.zeros((horizon,), jnp.float32),
        ]
    )
    return jax.vmap(lambda a: _track_lane(state, a, scene, bicycle, config))(accels)


def fallback_trajectories(
    scene: Scene,
    bicycle: BicycleConfig = BicycleConfig(),
    config: FallbackConfig = FallbackConfig(),
) -> tuple[Trajectory, jnp.ndarray]:
    """Fallback Trajectory `(F, T+1)` and their controls `(F, T, 2)`."""
    controls = fallback_controls(scene, bicycle, config)
    state = initial_state_from(scene.history, -1)
    states = jnp.broadcast_to(state, (controls.shape[0], state.shape[-1]))
    return rollout_bicycle(states, controls, bicycle), controls
