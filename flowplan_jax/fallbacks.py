"""Safety fallback manoeuvres that the planner always costs next to the learned samples.

The paper names it as a limitation that a learned sampler gives no guarantee that safety
manoeuvres such as maximum braking are in the candidate set; here they are added from
outside, as plain control sequences rolled out by the same bicycle model and costed by the
same cost. They read only the planner's `Observation` (a `Scene` is reduced to it) and the
configured horizon:

- `max_brake`: the strongest deceleration of the dynamics (`BicycleConfig.min_accel`) while
  tracking the current lane, until standstill.
- `keep_lane`: zero acceleration (constant speed) while tracking the current lane.

The current lane is the route centerline (the lane the ego occupies at t0); the fallbacks
never choose another lane option. Lane tracking is a cascade on the Frenet error (d, heading
error e = psi - psi_ref) of the rolled-out state, evaluated at every step (a `lax.scan`):

    lateral speed command   w = -clip(d / lateral_time, +-max_lateral_speed)
    heading command         psi_c = psi_ref(s) + asin(clip(w / v, +-0.5))
    curvature               kappa = kappa_ref(s) + clip(wrap(psi_c - psi) / (v heading_time),
                                                        +-max_lateral_accel / v^2)
    steering                delta = clip(atan(L kappa), +-max_steer),     v = max(v, min_speed)

Linearised on a straight lane (d' = v e) the unsaturated loop is
d'' + d' / t_h + d / (t_h t_l) = 0: critically damped for t_l = 4 t_h, natural frequency
1 / sqrt(t_h t_l) = 2 rad/s at every speed. The saturations make the return to the lane
centre gentle at any offset and speed: at most `max_lateral_speed` sideways and
`max_lateral_accel` of corrective lateral acceleration (the lane's own curvature is always
followed), so the ego never swings across the centre into the neighbouring lane (the old
law, k_d = 0.02 / m^2, commanded 21 m/s^2 for a 1.2 m offset at 30 m/s and saturated the
steering at 40 m/s).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from flowplan_jax.dynamics import (
    BicycleConfig,
    initial_state_from,
    rollout_bicycle,
    step_bicycle,
)
from flowplan_jax.geometry import CenterlineLookup, wrap_angle
from flowplan_jax.types import HORIZON_STEPS, Observation, Scene, Trajectory, observation_of

FALLBACK_NAMES = ("max_brake", "keep_lane")


@dataclasses.dataclass(frozen=True)
class FallbackConfig:
    """Gains and limits of the lane-tracking law (see the module docstring).

    Attributes:
      lateral_time: t_l (s), lateral offset per lateral speed commanded.
      heading_time: t_h (s), time constant of the heading loop.
      max_lateral_speed: (m/s) bound of the commanded speed towards the lane centre.
      max_lateral_accel: (m/s^2) bound of the corrective lateral acceleration v^2 (kappa -
        kappa_ref).
      min_speed: (m/s) speed floor in the law (at rest steering does not move the car).
      lane_accels: extra lane-keeping fallbacks, one per constant acceleration (m/s^2),
        after `FALLBACK_NAMES` (default none: the two fallbacks). Closed loop uses a few
        (a gentle brake, a gentle acceleration): with only max braking and constant speed a
        planner whose samples lose to the fallbacks can slow down but never speed up again.
    """

    lateral_time: float = 1.0
    heading_time: float = 0.25
    max_lateral_speed: float = 1.0
    max_lateral_accel: float = 2.0
    min_speed: float = 1.0
    lane_accels: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("lateral_time", "heading_time", "max_lateral_speed", "max_lateral_accel",
                     "min_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FallbackConfig.{name}: must be positive, "
                                 f"got {getattr(self, name)}")


def lane_tracking_steer(
    state: jnp.ndarray,
    d: jnp.ndarray,
    heading_ref: jnp.ndarray,
    kappa_ref: jnp.ndarray,
    bicycle: BicycleConfig = BicycleConfig(),
    config: FallbackConfig = FallbackConfig(),
) -> jnp.ndarray:
    """The lane-tracking law of the module docstring: steering (rad) `(...)` for states
    `(..., 6)` at lateral offset `d` (m, + left) from a lane whose heading and curvature at
    the state's foot point are `heading_ref` (rad) and `kappa_ref` (1/m), all `(...)`."""
    v = jnp.maximum(state[..., 3], config.min_speed)
    lat = -jnp.clip(d / config.lateral_time, -config.max_lateral_speed, config.max_lateral_speed)
    heading_cmd = heading_ref + jnp.arcsin(jnp.clip(lat / v, -0.5, 0.5))
    corr = wrap_angle(heading_cmd - state[..., 2]) / (v * config.heading_time)
    limit = config.max_lateral_accel / (v * v)
    kappa = kappa_ref + jnp.clip(corr, -limit, limit)
    steer = jnp.arctan(bicycle.wheelbase * kappa)
    return jnp.clip(steer, -bicycle.max_steer, bicycle.max_steer)


def _track_lane(
    state: jnp.ndarray,
    accels: jnp.ndarray,
    obs: Observation,
    bicycle: BicycleConfig,
    config: FallbackConfig,
) -> jnp.ndarray:
    """Controls `(T, 2)` that follow the current lane with the given accelerations `(T,)`."""
    # Built once: inside the scan the lane's tables are loop constants, not rebuilt per step.
    lane = CenterlineLookup(obs.centerline, obs.centerline_mask)

    def body(carry: jnp.ndarray, accel: jnp.ndarray):
        s, d = lane.project(carry[:2])
        _, heading_ref, kappa_ref = lane.to_cartesian(s, jnp.zeros_like(s))
        steer = lane_tracking_steer(carry, d, heading_ref, kappa_ref, bicycle, config)
        control = jnp.stack([accel, steer])
        return step_bicycle(carry, control, bicycle), control

    _, controls = jax.lax.scan(body, state, accels)
    return controls


def fallback_controls(
    scene: Scene | Observation,
    bicycle: BicycleConfig = BicycleConfig(),
    config: FallbackConfig = FallbackConfig(),
    horizon: int = HORIZON_STEPS,
) -> jnp.ndarray:
    """Controls of the fallbacks, `(F, horizon, 2)` in `FALLBACK_NAMES` order, then one per
    `config.lane_accels` (F = 2 + len(lane_accels))."""
    obs = observation_of(scene)
    state = initial_state_from(obs.history, -1)
    accels = jnp.stack(
        [
            jnp.full((horizon,), bicycle.min_accel, jnp.float32),
            jnp.zeros((horizon,), jnp.float32),
        ]
        + [jnp.full((horizon,), a, jnp.float32) for a in config.lane_accels]
    )
    return jax.vmap(lambda a: _track_lane(state, a, obs, bicycle, config))(accels)


def fallback_trajectories(
    scene: Scene | Observation,
    bicycle: BicycleConfig = BicycleConfig(),
    config: FallbackConfig = FallbackConfig(),
    horizon: int = HORIZON_STEPS,
) -> tuple[Trajectory, jnp.ndarray]:
    """Fallback Trajectory `(F, horizon+1)` and their controls `(F, horizon, 2)`."""
    obs = observation_of(scene)
    controls = fallback_controls(obs, bicycle, config, horizon)
    state = initial_state_from(obs.history, -1)
    states = jnp.broadcast_to(state, (controls.shape[0], state.shape[-1]))
    return rollout_bicycle(states, controls, bicycle), controls
