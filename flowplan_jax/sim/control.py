"""Plan -> executed control in closed loop (receding horizon: only the first step runs).

Two modes (`CONTROL_MODES`):

- "plan": execute the plan's first control as it is (the paper's receding horizon).
- "track": execute the plan's first acceleration, and the plan's first steering corrected
  towards the lane-tracking law of the lane the plan heads for (by at most
  `max_correction` rad):

      target lane  = the lane option (current, left, right of the observation) nearest to
                     the plan's end point;
      delta_track  = the first steering of the keep-lane fallback's lane-tracking law
                     (`fallbacks`, its `FallbackConfig`) on that lane from the current state;
      delta        = delta_plan + clip(delta_track - delta_plan, -max_correction, +max_correction).

Why: learned samplers' plans start with a small steering bias on straight empty roads
(-0.004 to -0.006 rad at 8-32 m/s in issue 13); with only the first step executed the bias
is integrated at every replan and the ego drifts off its lane. The plan's *intent* (which
lane, how fast) is kept: a plan that changes lanes makes the adjacent lane the target and
the correction steers with it, and a plan that swerves hard is executed within
`max_correction` of its own steering (0.01 rad: twice the measured bias, a curvature change
of 0.0036 1/m). The alternative named in the issue, re-deriving the first control from the
plan's first 0.3 s with the dynamics inverse, averages the steering over three steps but
keeps a bias that the whole plan shares, so it was not chosen.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from flowplan_jax.dynamics import BicycleConfig, initial_state_from, rollout_bicycle
from flowplan_jax.fallbacks import FallbackConfig, fallback_controls
from flowplan_jax.geometry import project_to_centerline
from flowplan_jax.types import Observation, Scene, observation_of

__all__ = ["CONTROL_MODES", "ControlConfig", "executed_control", "target_lane"]

CONTROL_MODES = ("plan", "track")


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """How the first control of a plan is executed (see the module docstring)."""

    mode: str = "plan"
    max_correction: float = 0.01
    tracking: FallbackConfig = FallbackConfig()
    bicycle: BicycleConfig = BicycleConfig()

    def __post_init__(self) -> None:
        if self.mode not in CONTROL_MODES:
            raise ValueError(f"ControlConfig.mode: expected one of {CONTROL_MODES}, got "
                             f"{self.mode!r}")
        if self.max_correction < 0:
            raise ValueError("ControlConfig.max_correction must be >= 0")


def _safe_lanes(obs: Observation) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    lanes, masks = obs.lanes, obs.lanes_mask  # (3, P, 2), (3, P)
    valid = jnp.sum(masks.astype(jnp.int32), -1) >= 2
    lanes = jnp.where(valid[:, None, None], lanes, obs.centerline[None])
    masks = jnp.where(valid[:, None], masks, obs.centerline_mask[None])
    return lanes, masks, valid


def target_lane(obs: Observation, point: jnp.ndarray) -> jnp.ndarray:
    """Index (0 current, 1 left, 2 right) of the valid lane option nearest to `point`."""
    lanes, masks, valid = _safe_lanes(obs)
    _, d = jax.vmap(lambda ln, mk: project_to_centerline(point, ln, mk))(lanes, masks)
    return jnp.argmin(jnp.where(valid, jnp.abs(d), jnp.inf)).astype(jnp.int32)


def executed_control(
    scene: Scene | Observation, controls: jnp.ndarray, config: ControlConfig
) -> jnp.ndarray:
    """The control `(2,)` to execute now for a plan's controls `(T, 2)` (pure jnp)."""
    u0 = jnp.asarray(controls, jnp.float32)[0]
    if config.mode == "plan":
        return u0
    obs = observation_of(scene)
    state = initial_state_from(obs.history, -1)
    end = rollout_bicycle(state, jnp.asarray(controls, jnp.float32), config.bicycle).xy[-1]
    lanes, masks, _ = _safe_lanes(obs)
    k = target_lane(obs, end)
    on_target = obs.replace(centerline=lanes[k], centerline_mask=masks[k])
    keep_lane = fallback_controls(on_target, config.bicycle, config.tracking, horizon=1)[1]
    delta_track = keep_lane[0, 1]
    c = config.max_correction
    delta = u0[1] + jnp.clip(delta_track - u0[1], -c, c)
    return jnp.stack([u0[0], delta])
