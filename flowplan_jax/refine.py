"""Gradient refinement of candidate plans through the differentiable cost.

Beyond the paper (which suggests warm-starting an optimiser from the flow's samples): a few
Adam steps on the controls `(T, 2)` of the best candidates, through the bicycle rollout and
the planner cost, keeping for each candidate the best of before and after (so refinement
can never return a worse plan). The iterate is projected onto the bicycle's control box
(`dynamics.clip_controls`) after every Adam step (projected Adam), so every returned control
is inside the bounds and rolls out to exactly the trajectory its cost was computed on (the
rollout's own clip is then the identity). The step count is static, the loop is a
`lax.scan`, and the candidates are vmapped.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from flowplan_jax.dynamics import BicycleConfig, clip_controls


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Static refinement settings.

    Attributes:
      steps: Adam steps per candidate (0 disables refinement).
      top_m: how many of the lowest-cost candidates are refined.
      learning_rate: Adam step size, in control units (m/s^2 and rad) per step.
    """

    steps: int = 0
    top_m: int = 4
    learning_rate: float = 0.05

    def __post_init__(self) -> None:
        if self.steps < 0 or self.top_m < 1 or self.learning_rate <= 0:
            raise ValueError(
                "RefineConfig: need steps >= 0, top_m >= 1 and learning_rate > 0, got "
                f"{self.steps}, {self.top_m}, {self.learning_rate}"
            )


def refine_controls(
    cost_fn: Callable[[jnp.ndarray], jnp.ndarray],
    controls: jnp.ndarray,
    config: RefineConfig,
    bicycle: BicycleConfig,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Refine each of `controls` `(m, T, 2)` by Adam on the scalar `cost_fn(controls (T, 2))`.

    The starting controls and every iterate are clipped to `bicycle`'s bounds
    (acceleration in [min_accel, max_accel], |steer| <= max_steer), so the returned controls
    always satisfy them. Returns the refined controls `(m, T, 2)` and their costs `(m,)`;
    each is the lowest-cost iterate seen (the clipped starting point included), so
    `cost_after <= cost_fn(clip(controls))` always (equal to the unclipped start's cost when
    `cost_fn` rolls out through the same clip). Non-finite costs or gradients leave the
    candidate where it was.
    """
    opt = optax.adam(config.learning_rate)
    value_and_grad = jax.value_and_grad(cost_fn)
    project = lambda u: clip_controls(u, bicycle)  # noqa: E731

    def one(u0: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        u0 = project(u0)
        c0 = cost_fn(u0)
        c0 = jnp.where(jnp.isfinite(c0), c0, jnp.inf)

        def body(carry, _):
            u, state, best_u, best_c = carry
            c, g = value_and_grad(u)
            ok = jnp.isfinite(c) & jnp.all(jnp.isfinite(g))
            g = jnp.where(ok, g, 0.0)
            better = ok & (c < best_c)
            best_u = jnp.where(better, u, best_u)
            best_c = jnp.where(better, c, best_c)
            updates, state = opt.update(g, state, u)
            return (project(optax.apply_updates(u, updates)), state, best_u, best_c), None

        (u, _, best_u, best_c), _ = jax.lax.scan(
            body, (u0, opt.init(u0), u0, c0), None, length=config.steps
        )
        c_last = cost_fn(u)
        last_better = jnp.isfinite(c_last) & (c_last < best_c)
        return jnp.where(last_better, u, best_u), jnp.where(last_better, c_last, best_c)

    return jax.vmap(one)(controls)
