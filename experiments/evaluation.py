"""Evaluation of every sampler on a batch of scenes: the paper's table, best-of-N curves,
CEM on flow density / planner cost, and partition-function diagnostics.

All functions take batched scenes (a `Scene` with a leading axis, numpy) and plan through
`planner.plan` (the same entry point a user calls), in fixed-size chunks so each
(sampler, config) compiles once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.cem import CEMConfig, run_cem
from flowplan_jax.costs import batched_planner_cost
from flowplan_jax.dynamics import initial_state_from, rollout_bicycle
from flowplan_jax.metrics import DEFAULT_COLLISION_TIMES, best_of_n_curve, planning_metrics
from flowplan_jax.planner import PlannerConfig, plan
from flowplan_jax.samplers import learned
from flowplan_jax.types import Scene

# Table rows (paper naming) -> planner sampler.
TABLE_ROWS = {
    "Polynomial Frenet": "frenet_random",
    "Polynomial Frenet (grid)": "frenet_grid",
    "NAF": "naf",
    "sigma-VAE": "vae",
    "FlowPlan": "flowplan",
    "IL": "il",
}
CHUNK = 16


def num_scenes(scenes: Scene) -> int:
    return int(np.shape(scenes.actor_mask)[0])


def take(scenes: Scene, n: int) -> Scene:
    """The first `n` scenes (all if fewer)."""
    return jax.tree_util.tree_map(lambda a: a[: min(n, num_scenes(scenes))], scenes)


def map_chunks(
    fn: Callable[[Scene, jax.Array], Any], scenes: Scene, key: jax.Array, chunk: int = CHUNK
) -> Any:
    """Apply a jitted `fn(scene_chunk (chunk, ...), keys (chunk,))` over all scenes.

    The last chunk is padded by repeating the last scene (and the padding dropped), so `fn`
    compiles once. Scene i always gets `fold_in(key, i)`, whatever the chunk size.
    """
    n = num_scenes(scenes)
    outs = []
    for start in range(0, n, chunk):
        idx = np.minimum(np.arange(start, start + chunk), n - 1)
        batch = jax.tree_util.tree_map(lambda a, idx=idx: a[idx], scenes)
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(idx))
        out = jax.device_get(fn(batch, keys))
        outs.append(jax.tree_util.tree_map(lambda a, m=min(chunk, n - start): a[:m], out))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a, 0), *outs)


def _metrics_of(traj, scene: Scene, config: PlannerConfig) -> dict[str, jnp.ndarray]:
    m = planning_metrics(traj, scene)
    one = jax.tree_util.tree_map(lambda x: x[None], traj)
    cost, _ = batched_planner_cost(one, scene, config.cost)
    m["cost"] = cost[0]
    return m


def _summarise(per_scene: dict[str, np.ndarray]) -> dict[str, Any]:
    row = {
        "jerk": float(np.mean(per_scene["jerk"])),
        "lat_accel": float(np.mean(per_scene["lateral_acceleration"])),
        "progress": float(np.mean(per_scene["progress"])),
        "collision": {
            f"{t:.1f}": float(np.mean(per_scene[f"collision_{t:.1f}s"]))
            for t in DEFAULT_COLLISION_TIMES
        },
        "cost": float(np.mean(per_scene["cost"])),
    }
    if "is_fallback" in per_scene:
        row["fallback_rate"] = float(np.mean(per_scene["is_fallback"]))
    return row


def human_row(scenes: Scene, config: PlannerConfig = PlannerConfig()) -> dict[str, Any]:
    """The logged expert's metrics and planner cost (the "Human" row)."""
    fn = jax.jit(jax.vmap(lambda s: _metrics_of(s.expert, s, config)))
    per_scene = map_chunks(lambda b, _k: fn(b), scenes, jax.random.key(0))
    return _summarise(per_scene)


def planner_row(
    params: Any, scenes: Scene, config: PlannerConfig, *, key: jax.Array
) -> dict[str, Any]:
    """Mean metrics of `plan()`'s chosen trajectory over the scenes."""

    def one(scene: Scene, k: jax.Array) -> dict[str, jnp.ndarray]:
        p = plan(params, scene, k, config)
        m = _metrics_of(p.trajectory, scene, config)
        m["is_fallback"] = p.is_fallback
        return m

    fn = jax.jit(jax.vmap(one))
    return _summarise(map_chunks(fn, scenes, key))


def motion_planning_table(
    params: Any,
    scenes: Scene,
    *,
    num_samples: int,
    key: jax.Array,
    rows: dict[str, str] = TABLE_ROWS,
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, dict[str, Any]]:
    """The "Motion Planning Metrics" table: Human + one row per sampler at `num_samples`."""
    table = {"Human": human_row(scenes, base)}
    for name, sampler in rows.items():
        cfg = dataclasses.replace(base, sampler=sampler, num_samples=num_samples)
        table[name] = planner_row(params, scenes, cfg, key=key)
        table[name]["sampler"] = sampler
        table[name]["num_samples"] = (
            cfg.frenet.grid_size if sampler == "frenet_grid" else num_samples
        )
    return table


def best_of_n(
    params: Any,
    scenes: Scene,
    sampler: str,
    ns: tuple[int, ...],
    *,
    key: jax.Array,
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, list]:
    """Mean over scenes of the best-of-first-n sample cost (no fallbacks), for n in `ns`.

    For "frenet_grid" the grid is one fixed set: a single point at n = grid size.
    """
    if sampler == "frenet_grid":
        ns = (base.frenet.grid_size,)
    cfg = dataclasses.replace(
        base, sampler=sampler, num_samples=max(ns), include_fallbacks=False,
        return_candidates=True,
    )

    def one(scene: Scene, k: jax.Array) -> jnp.ndarray:
        return best_of_n_curve(plan(params, scene, k, cfg).candidate_costs, ns)

    curves = map_chunks(jax.jit(jax.vmap(one)), scenes, key)
    return {"n": list(ns), "cost": np.mean(curves, 0).astype(float).tolist()}


def _decode_cost(ops: learned.LatentOps, scene: Scene, z: jnp.ndarray, config: PlannerConfig):
    controls = ops.decode(z)
    state = initial_state_from(scene.history, -1)
    trajs = rollout_bicycle(jnp.broadcast_to(state, (z.shape[0], 6)), controls, config.bicycle)
    return batched_planner_cost(trajs, scene, config.cost)[0]


def cem_on_density(
    params: Any,
    scenes: Scene,
    *,
    key: jax.Array,
    sampler: str = "flowplan",
    cem: CEMConfig = CEMConfig(iterations=5, num_samples=64, num_elites=8, alpha=0.8),
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, list]:
    """Paper figure (b): CEM on the flow's log-density, from N(0, I) in the latent space.

    Returns the mean over scenes of the average planner cost of each iteration's CEM set
    (iteration 0 = the initial N(0, I) set) and of its mean log-density.
    """

    def one(scene: Scene, k: jax.Array):
        ops = learned.latent_ops(sampler, params, scene, base.bicycle)
        k0, k1 = jax.random.split(k)
        z0 = jax.random.normal(k0, (cem.num_samples, ops.dim), jnp.float32)
        res = run_cem(
            lambda z: -ops.log_prob(z), jnp.zeros(ops.dim), jnp.ones(ops.dim), cem, key=k1
        )
        zs = jnp.concatenate([z0[None], res.samples], 0)  # (M+1, n, D)
        costs = jax.vmap(lambda z: _decode_cost(ops, scene, z, base))(zs)
        dens = jnp.concatenate([ops.log_prob(z0)[None], -res.objective], 0)
        return costs.mean(-1), dens.mean(-1)

    costs, dens = map_chunks(jax.jit(jax.vmap(one)), scenes, key)
    return {
        "iteration": list(range(cem.iterations + 1)),
        "mean_cost": np.mean(costs, 0).astype(float).tolist(),
        "mean_log_density": np.mean(dens, 0).astype(float).tolist(),
    }


def cem_on_cost(
    params: Any,
    scenes: Scene,
    *,
    key: jax.Array,
    iterations: tuple[int, ...] = (1, 2, 5),
    initial_samples: int = 32,
    cem_samples: int = 32,
    num_elites: int = 8,
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, list]:
    """Appendix "resampling": FlowPlan + k CEM iterations on the planner cost.

    For each k: the mean best plan cost (fallbacks excluded, as in best-of-N) and the total
    number of samples costed (initial + k * cem_samples + the final mean), so it can be
    set against plain FlowPlan at the same budget.
    """
    out = {"iterations": [], "total_samples": [], "cost": []}
    for k in iterations:
        cfg = dataclasses.replace(
            base,
            sampler="flowplan",
            num_samples=initial_samples,
            cem=CEMConfig(iterations=k, num_samples=cem_samples, num_elites=num_elites),
            cem_objective="cost",
            include_fallbacks=False,
        )

        def one(scene: Scene, kk: jax.Array, cfg=cfg) -> jnp.ndarray:
            return plan(params, scene, kk, cfg).cost

        costs = map_chunks(jax.jit(jax.vmap(one)), scenes, key)
        out["iterations"].append(k)
        out["total_samples"].append(initial_samples + k * cem_samples + 1)
        out["cost"].append(float(np.mean(costs)))
    return out


def partition_estimates(
    params: Any,
    scenes: Scene,
    *,
    key: jax.Array,
    samplers: tuple[str, ...] = ("flowplan", "vae", "il", "naf"),
    n: int = 256,
    temperature: float = 1.0,
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, dict[str, float]]:
    """log Z (importance sampling, the sampler as proposal), reverse KL and ESS per sampler.

    "flowplan", "vae" and "il" share the sigma-VAE latent as their variable, so their log Z
    estimate the same quantity; "naf" lives in the unsquashed control space (not comparable).
    """
    from flowplan_jax.diagnostics import partition_diagnostics

    out = {}
    for sampler in samplers:
        if getattr(params, sampler, None) is None:
            continue

        def one(scene: Scene, k: jax.Array, sampler=sampler):
            ops = learned.latent_ops(sampler, params, scene, base.bicycle)
            z, log_q = ops.sample(k, n)
            return _decode_cost(ops, scene, z, base), log_q

        cost, log_q = map_chunks(jax.jit(jax.vmap(one)), scenes, key)
        diag = partition_diagnostics(jnp.asarray(cost), jnp.asarray(log_q), temperature)
        out[sampler] = {
            "log_z": diag["mean_log_z"],
            "reverse_kl": diag["mean_reverse_kl"],
            "ess": diag["mean_ess"],
            "num_samples": n,
            "temperature": temperature,
        }
    return out
