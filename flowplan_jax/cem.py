"""Cross-entropy method (CEM) over a latent space, as in the paper's eq. (CEM).

    A ~ N(mu_m, diag(sigma_m^2)),  n samples
    elites = the e samples with the lowest objective
    mu_{m+1}      = alpha * mean(elites) + (1 - alpha) * mu_m
    sigma^2_{m+1} = alpha * var(elites)  + (1 - alpha) * sigma^2_m

The objective is "lower is better": the planner cost, or minus the flow log-density for
the paper's "CEM on flow density" experiment. Iterations are a `lax.scan`; every sample of
every iteration is returned so that a caller can cost them all and report the total number
of samples (the paper sums them for a fair budget comparison).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import flax.struct
import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """Static CEM settings.

    Attributes:
      iterations: M refinement iterations (0 disables CEM).
      num_samples: n samples per iteration.
      num_elites: e elites per iteration (1 <= e <= n).
      alpha: smoothing of the mean and variance updates, in (0, 1].
      min_std: floor on the per-dimension standard deviation (latent units), so the
        search never collapses to a point before the last iteration.
    """

    iterations: int = 0
    num_samples: int = 64
    num_elites: int = 8
    alpha: float = 0.8
    min_std: float = 1e-3

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"CEMConfig.iterations: must be >= 0, got {self.iterations}")
        if not 1 <= self.num_elites <= self.num_samples:
            raise ValueError(
                f"CEMConfig.num_elites: must be in [1, num_samples={self.num_samples}], "
                f"got {self.num_elites}"
            )
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"CEMConfig.alpha: must be in (0, 1], got {self.alpha}")

    @property
    def total_samples(self) -> int:
        return self.iterations * self.num_samples


@flax.struct.dataclass
class CEMResult:
    """What CEM returns.

    - `mean`, `std`: `(D,)` the final sampling distribution.
    - `samples`: `(M, n, D)` every sample drawn; `objective`: `(M, n)` their objective.
    - `mean_objective`: `(M,)` the average objective of each iteration's CEM set.
    """

    mean: jnp.ndarray
    std: jnp.ndarray
    samples: jnp.ndarray
    objective: jnp.ndarray
    mean_objective: jnp.ndarray


def fit_gaussian(samples: jnp.ndarray, objective: jnp.ndarray, num_elites: int):
    """Mean and std `(D,)` of the `num_elites` samples `(n, D)` with the lowest objective."""
    _, idx = jax.lax.top_k(-objective, num_elites)
    elites = samples[idx]
    return elites.mean(0), elites.std(0)


def run_cem(
    objective_fn: Callable[[jnp.ndarray], jnp.ndarray],
    mean: jnp.ndarray,
    std: jnp.ndarray,
    config: CEMConfig,
    *,
    key: jax.Array,
) -> CEMResult:
    """Run `config.iterations` CEM iterations from N(mean, diag(std^2)).

    Args:
      objective_fn: maps latents `(n, D)` to objective values `(n,)`, lower is better.
        Non-finite values are treated as +inf (never elites).
      mean, std: `(D,)` the initial distribution.
      config: static settings (`iterations >= 1`).
      key: PRNG key, split per iteration.
    """
    if config.iterations < 1:
        raise ValueError("run_cem: CEMConfig.iterations must be >= 1")
    dim = mean.shape[-1]

    def body(carry, k):
        mu, sd = carry
        z = mu + sd * jax.random.normal(k, (config.num_samples, dim), jnp.float32)
        obj = objective_fn(z)
        obj = jnp.where(jnp.isfinite(obj), obj, jnp.inf)
        e_mu, e_sd = fit_gaussian(z, obj, config.num_elites)
        new_mu = config.alpha * e_mu + (1 - config.alpha) * mu
        new_var = config.alpha * e_sd**2 + (1 - config.alpha) * sd**2
        new_sd = jnp.maximum(jnp.sqrt(new_var), config.min_std)
        finite = jnp.isfinite(obj)
        mean_obj = jnp.sum(jnp.where(finite, obj, 0.0)) / jnp.maximum(finite.sum(), 1)
        return (new_mu, new_sd), (z, obj, mean_obj)

    keys = jax.random.split(key, config.iterations)
    (mu, sd), (samples, obj, mean_obj) = jax.lax.scan(body, (mean, std), keys)
    return CEMResult(mean=mu, std=sd, samples=samples, objective=obj, mean_objective=mean_obj)
