"""flowplan-jax: FlowPlan (imitative planning with a conditional normalizing flow) in JAX."""

from flowplan_jax.observation import make_scene
from flowplan_jax.types import Observation, Plan, Scene, Trajectory

__all__ = ["Observation", "Plan", "Scene", "Trajectory", "make_scene"]
__version__ = "0.1.0"
