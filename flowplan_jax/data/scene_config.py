"""Static parameters of scene building and the error raised when a scene cannot be built."""

from __future__ import annotations

import dataclasses

from flowplan_jax.dynamics import TRACKED_INVERSE, BicycleConfig, InverseConfig
from flowplan_jax.types import (
    DT,
    HISTORY_STEPS,
    HORIZON_STEPS,
    MAX_ACTORS,
    NUM_CENTERLINE_POINTS,
)

__all__ = ["SceneConfig", "SceneError"]


class SceneError(ValueError):
    """A scene cannot be built (track too short, ego off the map, unknown vehicle)."""


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static parameters of scene building (units: m, s, rad).

    Attributes:
      history_steps, horizon_steps: H and T (steps of `dt`).
      num_centerline_points, max_actors: P and A.
      dt: recording step (s); must equal the file's time step.
      actor_radius: actors within this centre distance (m) of the ego at t0 are kept.
      route_behind: lane length behind the ego (m).
      route_ahead_min, route_ahead_time: lane length ahead of the ego,
        max(route_ahead_min, route_ahead_time * v0) (m; v0 the ego speed at t0).
      lane_tolerance, heading_tolerance: a track point matches a lanelet only within this
        distance (m) of its centerline and this heading misalignment (rad).
      lane_sigma, heading_sigma: scales of the matching emission cost
        0.5 (dist / lane_sigma)^2 + 0.5 (dheading / heading_sigma)^2.
      lane_change_cost, off_map_cost: Viterbi transition costs (successor / stay are 0).
      bicycle: dynamics parameters of the control inverse.
      inverse: the control inverse of the logged history and expert
        (`dynamics.TRACKED_INVERSE`: steering of slow cars held near 0, where tracked
        positions cannot resolve it).
    """

    history_steps: int = HISTORY_STEPS
    horizon_steps: int = HORIZON_STEPS
    num_centerline_points: int = NUM_CENTERLINE_POINTS
    max_actors: int = MAX_ACTORS
    dt: float = DT
    actor_radius: float = 50.0
    route_behind: float = 10.0
    route_ahead_min: float = 60.0
    route_ahead_time: float = 3.0
    lane_tolerance: float = 3.0
    heading_tolerance: float = 1.0
    lane_sigma: float = 0.5
    heading_sigma: float = 0.3
    lane_change_cost: float = 6.0
    off_map_cost: float = 8.0
    bicycle: BicycleConfig = BicycleConfig()
    inverse: InverseConfig = TRACKED_INVERSE

    def __post_init__(self) -> None:
        for name in ("history_steps", "horizon_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"SceneConfig.{name} must be >= 1")
        if self.num_centerline_points < 2:
            raise ValueError("SceneConfig.num_centerline_points must be >= 2")
        if self.max_actors < 1:
            raise ValueError("SceneConfig.max_actors must be >= 1")
        for name in ("dt", "actor_radius", "route_ahead_min", "lane_tolerance", "lane_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SceneConfig.{name} must be positive")
