"""The planner: `plan(params, observation, key, config) -> Plan`, one pure function for every
sampler.

    sample N candidates (FlowPlan / sigma-VAE / NAF / IL latents, or polynomial Frenet over
      the lane options)
      -> controls (decoded; Frenet: recovered by the bicycle inverse) -> bicycle rollout
      -> cost                              (every sampler is held to the same dynamics)
    [+ CEM in the latent space on the flow density or on the planner cost]
    [+ gradient refinement of the top-m candidates]
    + safety fallbacks (max braking, keep-lane), in the candidate set unless disabled
    -> argmin of the planner cost

The planner reads only the `Observation` (what the car sees at t0: history, lanes, speed
limit, actors and their predictions). A `Scene` is accepted and reduced to its observation
at the API boundary (`types.observation_of`), so the labels (expert future, logged actor
futures) never reach the samplers, the encoder, the fallbacks or the cost; the horizon is
`PlannerConfig.horizon`, never a label's length.

`params` is a `PlannerParams` pytree (trained weights; fields a sampler does not use may be
None); `config` is a frozen, hashable `PlannerConfig` of static choices, so
`jax.jit(plan, static_argnames="config")` compiles once per (config, shapes) and
`jax.vmap(plan, in_axes=(None, 0, 0, None))` plans a batch of scenes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from flowplan_jax import fallbacks as fb
from flowplan_jax import types
from flowplan_jax.cem import CEMConfig, fit_gaussian, run_cem
from flowplan_jax.costs import CostConfig, batched_planner_cost
from flowplan_jax.dynamics import BicycleConfig, initial_state_from, rollout_bicycle
from flowplan_jax.refine import RefineConfig, refine_controls
from flowplan_jax.samplers import learned
from flowplan_jax.samplers.frenet import FrenetConfig, frenet_candidates
from flowplan_jax.tail import TailConfig, tail_cost
from flowplan_jax.types import HORIZON_STEPS, Observation, Scene, Trajectory, observation_of

LATENT_SAMPLERS = learned.LATENT_SAMPLERS  # ("flowplan", "vae", "naf", "il")
FRENET_SAMPLERS = ("frenet_grid", "frenet_random")
SAMPLERS = LATENT_SAMPLERS + FRENET_SAMPLERS + ("fallback",)
CEM_OBJECTIVES = ("cost", "density")

PlannerParams = learned.SamplerParams


Plan = types.Plan


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static planner choices (hashable: pass as a static argument to `jax.jit`).

    Attributes:
      sampler: one of `SAMPLERS`. "frenet_grid" ignores `num_samples` (the grid size is
        fixed by `frenet`; `samplers.frenet.frenet_grid_config_for(n)` sizes a grid to n);
        "fallback" plans with the safety fallbacks alone.
      num_samples: N initial samples.
      horizon: T, planning steps (the fallbacks' length; the decoders, the Frenet config
        and the observation's predictions must agree with it: checked at trace time).
      cem: CEM settings (`cem.iterations = 0` disables it); latent samplers only. CEM starts
        from the Gaussian fitted to the elites of the N initial samples; all its samples and
        its final mean join the candidates.
      cem_objective: "cost" (planner cost of the decoded sample) or "density" (minus the
        sampler's log-density; the paper's "CEM on flow density" experiment).
      refine: gradient-refinement settings (`refine.steps = 0` disables it).
      include_fallbacks: add the safety fallbacks to the candidate set (default True;
        False is the paper's protocol, every sampler on its own).
      return_candidates: also return every candidate trajectory and cost.
      tail: a lane-following IDM continuation of every candidate, costed and added to its
        cost for the ranking (`flowplan_jax.tail`; `tail.steps = 0`, the default, is off).
        For closed loop: the executed controls stay the candidate's own. CEM's "cost"
        objective refines on the plan's cost without the tail; its samples are then ranked
        with it like every candidate.
      prior_accel_offset: sampler "vae" only: > 0 draws the sigma-VAE prior with
        FlowPlan's acceleration-offset coordinate (that many m/s^2 per unit; see
        `samplers.learned.latent_ops`), the ablation of the coordinate; 0 (default) off.
      cost, bicycle, frenet, fallback: configs of the parts.
    """

    sampler: str = "flowplan"
    num_samples: int = 256
    horizon: int = HORIZON_STEPS
    cem: CEMConfig = CEMConfig()
    cem_objective: str = "cost"
    refine: RefineConfig = RefineConfig()
    include_fallbacks: bool = True
    return_candidates: bool = False
    cost: CostConfig = CostConfig()
    bicycle: BicycleConfig = BicycleConfig()
    frenet: FrenetConfig = FrenetConfig()
    fallback: fb.FallbackConfig = fb.FallbackConfig()
    tail: TailConfig = TailConfig()
    prior_accel_offset: float = 0.0

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise ValueError(
                f"PlannerConfig.sampler: expected one of {SAMPLERS}, got {self.sampler!r}"
            )
        if self.num_samples < 1:
            raise ValueError(f"PlannerConfig.num_samples: must be >= 1, got {self.num_samples}")
        if self.horizon < 1:
            raise ValueError(f"PlannerConfig.horizon: must be >= 1, got {self.horizon}")
        if self.frenet.horizon != self.horizon:
            raise ValueError(
                f"PlannerConfig: frenet.horizon ({self.frenet.horizon}) must equal horizon "
                f"({self.horizon})"
            )
        if self.cem_objective not in CEM_OBJECTIVES:
            raise ValueError(
                f"PlannerConfig.cem_objective: expected one of {CEM_OBJECTIVES}, "
                f"got {self.cem_objective!r}"
            )
        if self.cem.iterations and self.sampler not in LATENT_SAMPLERS:
            raise ValueError(
                f"PlannerConfig.cem: CEM runs in a latent space; sampler {self.sampler!r} has none"
            )
        if self.tail.steps and self.refine.steps:
            raise ValueError(
                "PlannerConfig: tail and refine cannot be combined (refinement descends the "
                "plan's cost without the tail)"
            )
        if self.prior_accel_offset < 0 or (self.prior_accel_offset > 0
                                           and self.sampler != "vae"):
            raise ValueError(
                f"PlannerConfig.prior_accel_offset: must be >= 0 and is for sampler 'vae' "
                f"only, got {self.prior_accel_offset} with sampler {self.sampler!r}"
            )
        if self.sampler == "fallback" and not self.include_fallbacks:
            raise ValueError("PlannerConfig: sampler 'fallback' needs include_fallbacks=True")

    @property
    def num_fallbacks(self) -> int:
        n = len(fb.FALLBACK_NAMES) + len(self.fallback.lane_accels)
        return n if self.include_fallbacks else 0


class _Candidates(NamedTuple):
    trajectories: Trajectory  # (N, T+1)
    controls: jnp.ndarray  # (N, T, 2)
    log_prob: jnp.ndarray  # (N,)


def _concat(parts: list[_Candidates]) -> _Candidates:
    if len(parts) == 1:
        return parts[0]
    cat = lambda *x: jnp.concatenate(x, 0)  # noqa: E731
    fields = zip(*parts, strict=True)
    return _Candidates(*(jax.tree_util.tree_map(cat, *f) for f in fields))


def _roll(obs: Observation, controls: jnp.ndarray, bicycle: BicycleConfig) -> Trajectory:
    state = initial_state_from(obs.history, -1)
    states = jnp.broadcast_to(state, (*controls.shape[:-2], state.shape[-1]))
    return rollout_bicycle(states, controls, bicycle)


def _latent_candidates(
    params: PlannerParams, obs: Observation, key: jax.Array, config: PlannerConfig
) -> tuple[list[_Candidates], int]:
    ops = learned.latent_ops(config.sampler, params, obs, config.bicycle,
                             prior_accel_offset=config.prior_accel_offset)
    # The split only when CEM needs a second key: each threefry call is a loop of small
    # kernels on XLA:CPU (a fixed cost per plan, whatever N).
    k_init, k_cem = jax.random.split(key) if config.cem.iterations else (key, None)
    z, log_q = ops.sample(k_init, config.num_samples)
    controls = ops.decode(z)
    parts = [_Candidates(_roll(obs, controls, config.bicycle), controls, log_q)]
    total = config.num_samples
    if config.cem.iterations:

        def cost_objective(zz: jnp.ndarray) -> jnp.ndarray:
            trajs = _roll(obs, ops.decode(zz), config.bicycle)
            return batched_planner_cost(trajs, obs, config.cost)[0]

        if config.cem_objective == "cost":
            objective = cost_objective
            init_obj = batched_planner_cost(parts[0].trajectories, obs, config.cost)[0]
        else:
            objective = lambda zz: -ops.log_prob(zz)  # noqa: E731
            init_obj = -log_q
        num_elites = min(config.cem.num_elites, config.num_samples)
        mean, std = fit_gaussian(z, init_obj, num_elites)
        result = run_cem(objective, mean, std, config.cem, key=k_cem)
        zs = result.samples.reshape(-1, z.shape[-1])
        # The final CEM mean is a candidate too (the paper's MAP estimate).
        zs = jnp.concatenate([zs, result.mean[None]], 0)
        c = ops.decode(zs)
        parts.append(_Candidates(_roll(obs, c, config.bicycle), c, ops.log_prob(zs)))
        total += config.cem.total_samples + 1
    return parts, total


def _frenet_candidates(
    obs: Observation, key: jax.Array, config: PlannerConfig
) -> tuple[list[_Candidates], int, jnp.ndarray]:
    grid = config.sampler == "frenet_grid"
    c = frenet_candidates(obs, key, config.num_samples, config.frenet, config.bicycle, grid=grid)
    n = c.controls.shape[0]
    # Grid samples of a missing lane duplicate current-lane samples: counted once.
    num_infeasible = jnp.sum(~c.feasible & c.valid).astype(jnp.int32)
    return [_Candidates(c.trajectories, c.controls, jnp.zeros((n,), jnp.float32))], n, (
        num_infeasible
    )


def _check_horizon(obs: Observation, config: PlannerConfig) -> None:
    if obs.horizon != config.horizon:
        raise ValueError(
            f"plan: the observation's predictions cover {obs.horizon} steps but "
            f"PlannerConfig.horizon is {config.horizon}"
        )


def plan(
    params: PlannerParams, scene: Observation | Scene, key: jax.Array, config: PlannerConfig
) -> Plan:
    """Plan one scene: the lowest-cost candidate among samples (+ CEM, refinement, fallbacks).

    Args:
      params: trained weights (`PlannerParams`); unused fields may be None. For the Frenet
        and fallback samplers it may be None altogether.
      scene: one unbatched `Observation` (vmap for batches); a `Scene` is reduced to its
        observation here, so the plan never depends on its labels.
      key: PRNG key (the plan is a deterministic function of it).
      config: static `PlannerConfig`.

    Returns:
      A `Plan`: best trajectory `(T+1,)` (always the bicycle rollout of its controls), its
      controls `(T, 2)`, total cost and weighted terms, log-probability under the sampler
      (0 for Frenet and fallbacks), the candidate index, whether it is a fallback,
      optionally all candidates, `num_samples`, the number of sampled candidates costed
      (CEM iterations included, fallbacks excluded), and `num_infeasible` (Frenet samples
      beyond the bicycle's bounds, costed as re-rolled; 0 otherwise).
    """
    obs = observation_of(scene)
    _check_horizon(obs, config)
    num_infeasible = jnp.zeros((), jnp.int32)
    if config.sampler in LATENT_SAMPLERS:
        parts, total = _latent_candidates(params, obs, key, config)
    elif config.sampler in FRENET_SAMPLERS:
        parts, total, num_infeasible = _frenet_candidates(obs, key, config)
    else:
        parts, total = [], 0
    num_sampled = sum(p.log_prob.shape[0] for p in parts)
    if config.include_fallbacks:
        f_trajs, f_controls = fb.fallback_trajectories(
            obs, config.bicycle, config.fallback, config.horizon
        )
        parts.append(_Candidates(f_trajs, f_controls, jnp.zeros((f_controls.shape[0],))))
    cands = _concat(parts)
    costs, terms = batched_planner_cost(cands.trajectories, obs, config.cost)
    if config.tail.steps:
        costs = costs + tail_cost(cands.trajectories, obs, config.cost, config.tail,
                                  config.bicycle)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    best = jnp.argmin(costs).astype(jnp.int32)
    best_traj = cands.trajectories[best]
    best_controls = cands.controls[best]
    best_cost = costs[best]
    best_terms = {k: v[best] for k, v in terms.items()}
    log_prob = cands.log_prob[best]
    is_fallback = best >= num_sampled

    if config.refine.steps:
        m = min(config.refine.top_m, costs.shape[0])
        _, top = jax.lax.top_k(-costs, m)
        start = cands.controls[top]

        def cost_of(u: jnp.ndarray) -> jnp.ndarray:
            traj = _roll(obs, u[None], config.bicycle)
            return batched_planner_cost(traj, obs, config.cost)[0][0]

        refined, refined_costs = refine_controls(cost_of, start, config.refine, config.bicycle)
        j = jnp.argmin(refined_costs)
        improved = refined_costs[j] < best_cost
        r_traj = _roll(obs, refined[j], config.bicycle)
        r_terms = jax.tree_util.tree_map(
            lambda v: v[0], batched_planner_cost(r_traj[None], obs, config.cost)[1]
        )
        pick = lambda new, old: jnp.where(improved, new, old)  # noqa: E731
        best_traj = jax.tree_util.tree_map(pick, r_traj, best_traj)
        best_controls = pick(refined[j], best_controls)
        best_cost = pick(refined_costs[j], best_cost)
        best_terms = {k: pick(r_terms[k], best_terms[k]) for k in best_terms}
        best = pick(top[j].astype(jnp.int32), best)
        is_fallback = pick(top[j] >= num_sampled, is_fallback)
        # A refined plan has left the sampler's support: its density is not defined.
        log_prob = pick(jnp.float32(0.0), log_prob)

    return Plan(
        trajectory=best_traj,
        controls=best_controls,
        cost=best_cost,
        cost_terms=best_terms,
        log_prob=log_prob,
        index=best,
        is_fallback=is_fallback,
        candidates=cands.trajectories if config.return_candidates else None,
        candidate_costs=costs if config.return_candidates else None,
        num_samples=total,
        num_infeasible=num_infeasible,
    )


plan_jit = jax.jit(plan, static_argnames="config")


def plan_batch(
    params: PlannerParams, scenes: Observation | Scene, key: jax.Array, config: PlannerConfig
) -> Plan:
    """Plan a batch of observations (or scenes; leading axis B), one key split per scene."""
    obs = observation_of(scenes)
    keys = jax.random.split(key, obs.actor_mask.shape[0])
    return jax.vmap(plan, in_axes=(None, 0, 0, None))(params, obs, keys, config)


plan_batch_jit = jax.jit(plan_batch, static_argnames="config")


def make_planner(
    params: PlannerParams | None, config: PlannerConfig, *, batched: bool = False
) -> Callable[[Observation | Scene, jax.Array], Plan]:
    """A jitted `planner(observation, key) -> Plan` with `params` compiled into it.

    The same plan as `plan_jit(params, observation, key, config)` (or `plan_batch_jit` with
    `batched=True`), for a deployed planner whose weights do not change between calls: the
    weights are constants of the executable instead of arguments, so a call does not
    flatten and hand over the weights' pytree (77 arrays for FlowPlan and its sigma-VAE),
    which is a fixed cost per call, about a tenth of a millisecond on a 2-core CPU,
    the same at N = 1 as at N = 1024. The fields of `params` the sampler does not use are
    dropped first. New weights need a new planner (and a new compilation).
    """
    if params is not None:
        params = jax.device_put(_used_params(params, config.sampler))
    fn = plan_batch if batched else plan
    return jax.jit(lambda obs, key: fn(params, obs, key, config))


def _used_params(params: PlannerParams, sampler: str) -> PlannerParams:
    """`params` without the models `sampler` does not read."""
    keep = {
        "flowplan": ("vae", "flowplan"),
        "vae": ("vae",),
        "il": ("vae", "il"),
        "naf": ("naf",),
    }.get(sampler, ())
    return params.replace(**{f: None for f in ("vae", "flowplan", "naf", "il") if f not in keep})

