"""flowplan-jax: FlowPlan (imitative planning with a conditional normalizing flow) in JAX."""

from flowplan_jax.types import Plan, Scene, Trajectory

__all__ = ["Plan", "Scene", "Trajectory"]
__version__ = "0.1.0"
