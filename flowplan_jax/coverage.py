"""Does a sampler cover the plan space, and does its density rank plans by cost?

Coverage (`coverage_report`, for `results.json["coverage"]`): per speed bin of the ego's
current speed (`SPEED_BINS`, m/s), the p50 / p90 of |y_T| (lateral offset at the horizon,
ego frame) and |heading_T| of the expert futures, of the decoded VAE prior samples and of
any sampler's samples (each rolled out with the bicycle from the scene's current state),
with the per-scene spread of the samples (mean pairwise endpoint distance, std of y_T);
plus the VAE's reconstruction error at 2 s on lane-change and other snippets and its KL per
latent dimension (`vae_diagnostics`).

Density vs cost (`density_cost`, for `results.json["density_cost"]`): over one common broad
proposal per scene (VAE prior samples plus random Frenet trajectories mapped into the latent
by the bicycle inverse and the VAE encoder's mean), the within-scene Spearman correlation
between log q(z) and -cost(decode(z)) (positive = denser plans are cheaper), the calibration
slope of log q against -energy (energy = cost / temperature, normalised per scene as in
training, `candidates.normalised_energy`; slope 1 = the Boltzmann density), for each
density (a flow's, and the VAE prior N(0, I) as the null), and CEM on each density from
N(0, I) (the "null CEM" on the VAE prior tells how much of "CEM on density lowers the cost"
any concentrated prior would give).

Everything returns plain floats / lists (JSON-able). The ranks are numpy (`rankdata`,
average ranks for ties).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.costs import CostConfig
from flowplan_jax.dynamics import BicycleConfig, initial_state_from, invert_bicycle, rollout_bicycle
from flowplan_jax.models import flow as flow_lib
from flowplan_jax.models import vae as vae_lib
from flowplan_jax.types import DT, Scene

__all__ = [
    "SPEED_BINS",
    "binned_percentiles",
    "calibration_slope",
    "coverage_ratio_ci",
    "coverage_report",
    "coverage_target",
    "density_cost",
    "endpoint_stats",
    "rankdata",
    "results_sections",
    "sampler_rollouts",
    "spearman",
    "spread_stats",
    "vae_diagnostics",
]

SPEED_BINS: tuple[tuple[float, float], ...] = ((0.0, 3.0), (3.0, 8.0), (8.0, 15.0),
                                               (15.0, math.inf))
QUANTILES = (50, 90)


def _bins_json(bins) -> list[list[float | None]]:
    return [[float(lo), None if math.isinf(hi) else float(hi)] for lo, hi in bins]


def speed_bin_index(speed: Any, bins=SPEED_BINS) -> np.ndarray:
    """`(N,)` index of each speed's bin [lo, hi) (-1 outside every bin)."""
    speed = np.asarray(speed, np.float64)
    idx = np.full(speed.shape, -1, np.int64)
    for i, (lo, hi) in enumerate(bins):
        idx[(speed >= lo) & (speed < hi)] = i
    return idx


def binned_percentiles(values: Any, speed: Any, bins=SPEED_BINS,
                       qs=QUANTILES) -> dict[str, list[float | None]]:
    """Percentiles per speed bin of `values` `(N,)` or `(N, S)` (S samples of scene i all
    in scene i's bin, pooled), `speed` `(N,)`. Returns {"p50": [...], "p90": [...],
    "count": [...]} (None for an empty bin)."""
    values = np.asarray(values, np.float64)
    values = values.reshape(values.shape[0], -1)
    idx = speed_bin_index(speed, bins)
    out: dict[str, list] = {f"p{q}": [] for q in qs}
    out["count"] = []
    for i in range(len(bins)):
        v = values[idx == i].reshape(-1)
        out["count"].append(int((idx == i).sum()))
        for q in qs:
            out[f"p{q}"].append(float(np.percentile(v, q)) if v.size else None)
    return out


def endpoint_stats(y_t: Any, heading_t: Any, speed: Any, bins=SPEED_BINS) -> dict[str, Any]:
    """{"abs_y_T_p50", "abs_y_T_p90", "abs_heading_T_p50", "abs_heading_T_p90": per bin,
    "count": scenes per bin} from y_T, heading_T `(N,)` or `(N, S)`."""
    out: dict[str, Any] = {}
    for name, v in (("abs_y_T", y_t), ("abs_heading_T", heading_t)):
        r = binned_percentiles(np.abs(np.asarray(v)), speed, bins)
        out.update({f"{name}_{k}": r[k] for k in ("p50", "p90")})
        out["count"] = r["count"]
    return out


def spread_stats(xy_t: Any, speed: Any, bins=SPEED_BINS) -> dict[str, list[float | None]]:
    """Per-bin means over scenes of the per-scene sample spread, from endpoints `(N, S, 2)`:
    "endpoint_spread" = mean pairwise distance between the S endpoints (m, i != j),
    "lateral_spread" = std of y_T over the S samples (m)."""
    xy = np.asarray(xy_t, np.float64)
    n, s = xy.shape[:2]
    if s < 2:
        raise ValueError(f"spread_stats: need >= 2 samples per scene, got {s}")
    dist = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1)
    pair = dist.sum((1, 2)) / (s * (s - 1))
    lat = xy[..., 1].std(1)
    idx = speed_bin_index(speed, bins)
    out: dict[str, list] = {"endpoint_spread": [], "lateral_spread": []}
    for i in range(len(bins)):
        m = idx == i
        out["endpoint_spread"].append(float(pair[m].mean()) if m.any() else None)
        out["lateral_spread"].append(float(lat[m].mean()) if m.any() else None)
    return out


def _chunked(fn, scenes: Scene, key: jax.Array, chunk: int = 16) -> Any:
    """`fn(scene_batch, keys)` (jitted vmap) over all scenes in padded chunks; scene i gets
    fold_in(key, i)."""
    n = int(np.shape(scenes.actor_mask)[0])
    outs = []
    for start in range(0, n, chunk):
        idx = np.minimum(np.arange(start, start + chunk), n - 1)
        batch = jax.tree.map(lambda a, idx=idx: np.asarray(a)[idx], scenes)
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(idx))
        out = jax.device_get(fn(batch, keys))
        outs.append(jax.tree.map(lambda a, m=min(chunk, n - start): np.asarray(a)[:m], out))
    return jax.tree.map(lambda *a: np.concatenate(a, 0), *outs)


def sampler_rollouts(name: str, params: Any, scenes: Scene, n: int, *, key: jax.Array,
                     bicycle: BicycleConfig = BicycleConfig(), chunk: int = 16) -> dict:
    """Endpoints of `n` samples per scene of sampler `name` ("vae", "flowplan", "il",
    "naf" with `samplers.learned.SamplerParams`, or "frenet" with params None):
    {"y_T", "heading_T": `(N, n)`, "xy_T": `(N, n, 2)`} of the bicycle rollouts from the
    scene's current state (Frenet: its trajectories as they are)."""
    from flowplan_jax.candidates import rollout_candidates, sample_candidates

    def one(scene, k):
        if name == "frenet":
            from flowplan_jax.samplers.frenet import frenet_random

            traj = frenet_random(scene, n, key=k)
        else:
            controls, _, _ = sample_candidates(name, params, scene, key=k, n=n, bicycle=bicycle)
            traj = rollout_candidates(controls, scene, bicycle)
        return {"y_T": traj.y[:, -1], "heading_T": traj.heading[:, -1],
                "xy_T": traj.xy[:, -1]}

    return _chunked(jax.jit(jax.vmap(one)), scenes, key, chunk)


def prior_cost_spread(vae: vae_lib.VAEModel, scenes: Scene, *, key: jax.Array,
                      num_samples: int = 16, bicycle: BicycleConfig = BicycleConfig(),
                      cost: CostConfig = CostConfig(), chunk: int = 16) -> np.ndarray:
    """`(N,)` the IQR (p75 - p25, cost units) of the planner costs of `num_samples` decoded
    N(0, I) sigma-VAE samples per scene: the spread `candidates.normalised_energy` divides
    by in the "prior_iqr" mode (the flow trainer draws its own samples, so this is the same
    statistic, not the same draw)."""
    from flowplan_jax.candidates import scene_costs
    from flowplan_jax.samplers import learned

    params = learned.SamplerParams(vae=vae)

    def one(scene: Scene, k: jax.Array) -> jnp.ndarray:
        ops = learned.latent_ops("vae", params, scene, bicycle)
        c, _ = scene_costs(ops.decode(jax.random.normal(k, (num_samples, ops.dim))), scene,
                           bicycle, cost)
        q75, q25 = jnp.percentile(c, jnp.array([75.0, 25.0]))
        return q75 - q25

    return _chunked(jax.jit(jax.vmap(one)), scenes, key, chunk)


def latent_oracle(vae: vae_lib.VAEModel, scenes: Scene, *, key: jax.Array,
                  num_samples: int = 4096, box: float = 3.0, accel_offset: float = 0.0,
                  bicycle: BicycleConfig = BicycleConfig(), cost: CostConfig = CostConfig(),
                  chunk: int = 16) -> np.ndarray:
    """`(N,)` the lowest planner cost over `num_samples` sigma-VAE latents drawn uniformly in
    the box |z_d| <= `box` per scene and decoded: what any sampler in that region of the
    latent (a flow under the trainer's boundary penalty) can reach at best, so best-of-N
    minus this is the flow's shortfall and this minus a baseline the latent's. With
    `accel_offset` > 0 a constant a ~ U(-accel_offset, accel_offset) m/s^2 is added to
    every decoded acceleration (clipped to the bicycle bounds): the same oracle for a
    latent with one more, longitudinal, coordinate."""
    from flowplan_jax.candidates import scene_costs
    from flowplan_jax.samplers import learned

    dim = vae.config.latent_dim

    def one(scene: Scene, k: jax.Array) -> jnp.ndarray:
        decode = learned.flow_variable_decoder(vae, vae_lib.vae_context(scene), bicycle,
                                               accel_offset)
        k_z, k_a = jax.random.split(k)
        z = jax.random.uniform(k_z, (num_samples, dim), minval=-box, maxval=box)
        if accel_offset > 0:  # the offset coordinate uniform in [-1, 1]: a in +-accel_offset
            z = jnp.concatenate(
                [z, jax.random.uniform(k_a, (num_samples, 1), minval=-1.0, maxval=1.0)], 1)
        return jnp.min(scene_costs(decode(z), scene, bicycle, cost)[0])

    return _chunked(jax.jit(jax.vmap(one)), scenes, key, chunk)


def _current_speed(scenes: Scene) -> np.ndarray:
    return np.asarray(scenes.history.speed)[:, -1]


def vae_diagnostics(vae: vae_lib.VAEModel, scenes: Scene, lane_change: Any = None,
                    bicycle: BicycleConfig = BicycleConfig()) -> dict[str, Any]:
    """The VAE's reconstruction at 2 s (median / p90 position error of the rollout of
    decode(encoder mean) against the rollout of the expert's controls, m), overall, on
    lane-change snippets (`lane_change` `(N,)` bool, e.g. from the meta) and on the
    others, and its KL per latent dimension (nats, mean over the scenes)."""
    x = jnp.asarray(scenes.expert_controls, jnp.float32)
    ctx = vae_lib.vae_context(scenes)
    s0 = initial_state_from(scenes.expert, 0)

    @jax.jit
    def run(x, ctx, s0):
        mean, log_std = vae_lib.encode(vae, x, ctx)
        x_hat = vae_lib.decode(vae, mean, ctx)
        err = jnp.linalg.norm(rollout_bicycle(s0, x_hat, bicycle).xy
                              - rollout_bicycle(s0, x, bicycle).xy, axis=-1)
        kl = 0.5 * (mean**2 + jnp.exp(2 * log_std) - 1 - 2 * log_std)
        return err, kl

    err, kl = (np.asarray(a) for a in run(x, ctx, s0))
    e2 = err[:, min(round(2.0 / DT), err.shape[1] - 1)]
    out: dict[str, Any] = {"kl_per_dim": kl.mean(0).astype(float).tolist(),
                           "pos_err_2s_median": float(np.median(e2)),
                           "pos_err_2s_p90": float(np.percentile(e2, 90)),
                           "num_scenes": int(e2.shape[0])}
    if lane_change is not None:
        lc = np.asarray(lane_change, bool)
        for tag, m in (("lane_change", lc), ("other", ~lc)):
            out[f"{tag}_count"] = int(m.sum())
            out[f"{tag}_pos_err_2s_median"] = float(np.median(e2[m])) if m.any() else None
            out[f"{tag}_pos_err_2s_p90"] = float(np.percentile(e2[m], 90)) if m.any() else None
    return out


def coverage_target(expert: dict[str, Any], sampler: dict[str, Any], *, min_speed: float = 3.0,
                    tolerance: float = 0.25, bins=SPEED_BINS) -> dict[str, Any]:
    """Issue 12's target: the sampler's p90 |y_T| within `tolerance` (relative) of the
    experts' in every bin whose lower edge is >= `min_speed`. Returns {"ratio": per bin
    (sampler / expert, None when undefined), "met": bool}."""
    ratios, ok = [], True
    for (lo, _), e, s in zip(bins, expert["abs_y_T_p90"], sampler["abs_y_T_p90"], strict=True):
        r = None if (e is None or s is None or e <= 0) else s / e
        ratios.append(r)
        if lo >= min_speed:
            ok = ok and r is not None and abs(r - 1.0) <= tolerance
    return {"ratio_abs_y_T_p90": ratios, "met": bool(ok)}


def coverage_ratio_ci(expert_abs: Any, sampler_abs: Any, speed: Any, bins=SPEED_BINS, *,
                      q: float = 90.0, num_resamples: int = 1000,
                      seed: int = 0) -> list[list[float] | None]:
    """Per speed bin the 95 % bootstrap interval of p`q`(sampler) / p`q`(experts), the
    ratio `coverage_target` checks: the scenes of the bin are resampled with replacement
    (a scene's expert value and its S samples together), percentiles pooled as in
    `binned_percentiles`. `expert_abs` `(N,)`, `sampler_abs` `(N, S)`, `speed` `(N,)`.
    None for a bin with fewer than 2 scenes or an expert percentile of 0 in some resample.
    A p90 over a few tens of scenes is the third-largest value or so: this says how far
    the point ratio can move with the scene sample."""
    e = np.asarray(expert_abs, np.float64).reshape(-1)
    smp = np.asarray(sampler_abs, np.float64).reshape(e.shape[0], -1)
    idx = speed_bin_index(speed, bins)
    rng = np.random.default_rng(seed)
    out: list[list[float] | None] = []
    for i in range(len(bins)):
        rows = np.flatnonzero(idx == i)
        if rows.size < 2:
            out.append(None)
            continue
        pick = rows[rng.integers(0, rows.size, (num_resamples, rows.size))]  # (R, n)
        pe = np.percentile(e[pick], q, axis=1)
        ps = np.percentile(smp[pick].reshape(num_resamples, -1), q, axis=1)
        if np.any(pe <= 0):
            out.append(None)
            continue
        lo, hi = np.percentile(ps / pe, [2.5, 97.5])
        out.append([float(lo), float(hi)])
    return out


def coverage_report(
    vae: vae_lib.VAEModel | None,
    scenes: Scene,
    *,
    samplers: dict[str, Any] | None = None,
    lane_change: Any = None,
    num_samples: int = 64,
    key: jax.Array,
    bicycle: BicycleConfig = BicycleConfig(),
    bins=SPEED_BINS,
) -> dict[str, Any]:
    """`results.json["coverage"]`: {"speed_bins", "expert": endpoint_stats, "<sampler>":
    endpoint_stats + spread_stats + coverage_target + "ratio_abs_y_T_p90_ci95"
    (`coverage_ratio_ci`) per sampler, "vae_model":
    vae_diagnostics}. `samplers` maps names of `sampler_rollouts` to their params; with
    `vae` given and no "vae" entry, the VAE prior ("vae") is added."""
    samplers = dict(samplers or {})
    if vae is not None and "vae" not in samplers:
        from flowplan_jax.samplers.learned import SamplerParams

        samplers = {"vae": SamplerParams(vae=vae), **samplers}
    speed = _current_speed(scenes)
    expert = np.asarray(scenes.expert.y)[:, -1], np.asarray(scenes.expert.heading)[:, -1]
    out: dict[str, Any] = {"speed_bins": _bins_json(bins), "num_samples": num_samples,
                           "expert": endpoint_stats(*expert, speed, bins)}
    for i, (name, params) in enumerate(samplers.items()):
        r = sampler_rollouts(name, params, scenes, num_samples,
                             key=jax.random.fold_in(key, i), bicycle=bicycle)
        entry = endpoint_stats(r["y_T"], r["heading_T"], speed, bins)
        entry.update(spread_stats(r["xy_T"], speed, bins))
        entry.update(coverage_target(out["expert"], entry, bins=bins))
        entry["ratio_abs_y_T_p90_ci95"] = coverage_ratio_ci(
            np.abs(expert[0]), np.abs(np.asarray(r["y_T"])), speed, bins, seed=i)
        out[name] = entry
    if vae is not None:
        out["vae_model"] = vae_diagnostics(vae, scenes, lane_change, bicycle)
    return out


# ----------------------------------------------------------------------------- density


def rankdata(a: Any) -> np.ndarray:
    """Ranks (1-based, ties get their average rank) along the last axis."""
    a = np.asarray(a, np.float64)
    flat = a.reshape(-1, a.shape[-1])
    out = np.empty_like(flat)
    for r, row in enumerate(flat):
        order = np.argsort(row, kind="mergesort")
        ranks = np.empty(row.size)
        ranks[order] = np.arange(1, row.size + 1)
        _, inv, counts = np.unique(row, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=ranks)
        out[r] = (sums / counts)[inv]
    return out.reshape(a.shape)


def spearman(a: Any, b: Any) -> np.ndarray:
    """Spearman's rank correlation along the last axis `(..., n)` -> `(...)` (Pearson of
    the average ranks; NaN where a row is constant)."""
    ra, rb = rankdata(a), rankdata(b)
    ra = ra - ra.mean(-1, keepdims=True)
    rb = rb - rb.mean(-1, keepdims=True)
    den = np.sqrt((ra**2).sum(-1) * (rb**2).sum(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (ra * rb).sum(-1) / np.where(den > 0, den, 1.0), np.nan)


def calibration_slope(log_q: Any, neg_energy: Any) -> float:
    """Least-squares slope of log q on -energy `(N, n)`, both centred within each scene
    (pooled over scenes): 1 when log q = -energy + const(scene), the Boltzmann density."""
    y = np.asarray(log_q, np.float64)
    x = np.asarray(neg_energy, np.float64)
    y = y - y.mean(-1, keepdims=True)
    x = x - x.mean(-1, keepdims=True)
    den = float((x**2).sum())
    return float((x * y).sum() / den) if den > 0 else float("nan")


def _density_fn(name: str, params: Any, scene: Scene):
    """z `(n, D)` -> log q `(n,)` of density `name` ("vae": N(0, I); a flow in the VAE
    latent: "flowplan" / "il")."""
    if name == "vae":
        return flow_lib.standard_normal_log_prob
    model = getattr(params, name)
    context = model.context(scene)
    return lambda z: model.log_prob(z, context)


def density_cost(
    params: Any,
    scenes: Scene,
    *,
    key: jax.Array,
    densities: tuple[str, ...] = ("flowplan", "vae"),
    num_prior: int = 64,
    num_frenet: int = 32,
    temperature: float = 1.0,
    temperature_mode: str = "fixed",
    min_cost_spread: float = 0.1,
    cem_iterations: int = 5,
    cem_samples: int = 64,
    cem_elites: int = 8,
    bicycle: BicycleConfig = BicycleConfig(),
    cost: CostConfig = CostConfig(),
    chunk: int = 8,
) -> dict[str, Any]:
    """`results.json["density_cost"]`: per density name {"spearman": mean over scenes of
    the within-scene Spearman(log q, -cost), "spearman_p25"/"spearman_p75", "slope":
    `calibration_slope` against -energy, "cem_mean_cost": mean over scenes of the average
    cost of the CEM set per iteration (0 = the N(0, I) set), "cem_log_density"}, plus
    "proposal": its composition. `params` is a `samplers.learned.SamplerParams` with the
    VAE and the flows named in `densities` ("vae" = the prior, the null).

    The proposal per scene: `num_prior` z ~ N(0, I) and `num_frenet` random Frenet
    trajectories mapped to z = encoder mean of their bicycle-inverse controls; all costed
    as decode(z) rolled out (what the density is a density of). The energy is
    `candidates.normalised_energy(cost, prior costs, temperature, temperature_mode,
    min_cost_spread)`: pass the flow's training settings. A FlowPlan with an acceleration
    offset (`FlowConfig.accel_offset`) moves the proposal to its variable (the latent plus
    the offset coordinate: N(0, I) draws there, Frenet plans at offset 0); "vae" is then
    the N(0, I) of that variable and "il" reads the latent coordinates.
    """
    from flowplan_jax.candidates import normalised_energy, scene_costs
    from flowplan_jax.cem import CEMConfig, run_cem
    from flowplan_jax.samplers.frenet import frenet_random
    from flowplan_jax.samplers.learned import flow_variable_decoder

    vae = params.vae
    cem = CEMConfig(iterations=cem_iterations, num_samples=cem_samples, num_elites=cem_elites,
                    alpha=0.8)
    dim = vae.config.latent_dim
    # a FlowPlan with an acceleration offset lives in the latent plus one coordinate: the
    # proposal is then built there (prior draws with their N(0, 1) offset, Frenet plans
    # encoded with offset 0) and a density of the plain latent reads its first `dim`
    flowplan = getattr(params, "flowplan", None)
    offset = 0.0 if flowplan is None else float(flowplan.flow_config.accel_offset)
    full = dim + (1 if offset > 0 else 0)

    def own_dim(name: str) -> int:
        return full if name in ("vae", "flowplan") else dim

    def one(scene: Scene, k: jax.Array):
        k_prior, k_frenet, k_cem = jax.random.split(k, 3)
        ctx = vae_lib.vae_context(scene)
        z_prior = jax.random.normal(k_prior, (num_prior, full), jnp.float32)
        zs = [z_prior]
        if num_frenet > 0:
            traj = frenet_random(scene, num_frenet, key=k_frenet)
            u = invert_bicycle(traj, bicycle)
            z_fr, _ = vae_lib.encode(vae, u, jnp.broadcast_to(ctx, (num_frenet, *ctx.shape)))
            zs.append(jnp.pad(z_fr, ((0, 0), (0, full - dim))))
        z = jnp.concatenate(zs, 0)

        decode = flow_variable_decoder(vae, ctx, bicycle, offset)

        def decode_cost(zz):
            zz = jnp.pad(zz, ((0, 0), (0, full - zz.shape[-1])))
            return scene_costs(decode(zz), scene, bicycle, cost)[0]

        c = decode_cost(z)
        # the energy's unit is the sigma-VAE prior's cost spread, as in training
        c0 = c[:num_prior] if offset == 0 else decode_cost(z_prior[:, :dim])
        energy = normalised_energy(c, c0, temperature, temperature_mode, min_cost_spread)
        out = {"cost": c, "energy": energy}
        for j, name in enumerate(densities):
            log_q = _density_fn(name, params, scene)
            d = own_dim(name)
            out[f"log_q_{name}"] = log_q(z[:, :d])
            res = run_cem(lambda zz, f=log_q: -f(zz), jnp.zeros(d), jnp.ones(d), cem,
                          key=jax.random.fold_in(k_cem, j))
            z0 = jax.random.normal(jax.random.fold_in(k_cem, 100 + j), (cem_samples, d))
            sets = jnp.concatenate([z0[None], res.samples], 0)
            out[f"cem_cost_{name}"] = jax.vmap(decode_cost)(sets).mean(-1)
            out[f"cem_dens_{name}"] = jnp.concatenate(
                [log_q(z0)[None], -res.objective], 0).mean(-1)
        return out

    res = _chunked(jax.jit(jax.vmap(one)), scenes, key, chunk)
    result: dict[str, Any] = {"proposal": {"num_prior": num_prior, "num_frenet": num_frenet,
                                           "num_scenes": int(res["cost"].shape[0]),
                                           "temperature": temperature,
                                           "temperature_mode": temperature_mode,
                                           "min_cost_spread": min_cost_spread,
                                           "accel_offset": offset}}
    for name in densities:
        lq = res[f"log_q_{name}"]
        rho = spearman(lq, -res["cost"])
        finite = rho[np.isfinite(rho)]
        result[name] = {
            "spearman": float(finite.mean()) if finite.size else None,
            "spearman_p25": float(np.percentile(finite, 25)) if finite.size else None,
            "spearman_p75": float(np.percentile(finite, 75)) if finite.size else None,
            "slope": calibration_slope(lq, -res["energy"]),
            "cem_mean_cost": res[f"cem_cost_{name}"].mean(0).astype(float).tolist(),
            "cem_log_density": res[f"cem_dens_{name}"].mean(0).astype(float).tolist(),
        }
    return result


def results_sections(
    params: Any,
    scenes: Scene,
    meta: list[dict] | None = None,
    *,
    key: jax.Array,
    num_samples: int = 64,
    density_scenes: int = 64,
    temperature: float = 1.0,
    temperature_mode: str = "prior_iqr",
    frenet: bool = True,
    **density_kwargs: Any,
) -> dict[str, Any]:
    """{"coverage": `coverage_report`, "density_cost": `density_cost`} for `results.json`
    on `scenes` (batched; `meta` their dicts, for the lane-change flags). `params`: a
    `samplers.learned.SamplerParams` with at least the VAE; the flows in the VAE latent
    ("flowplan", "il") that are set get coverage rows and densities; NAF (a density over
    controls, not the latent) only coverage. density_cost runs on the first
    `density_scenes` scenes (skipped, None, when no latent flow is set), with
    `density_kwargs` passed on (cem_iterations, cem_samples, num_prior, ...)."""
    samplers: dict[str, Any] = {"vae": params}
    for name in ("flowplan", "il", "naf"):
        if getattr(params, name, None) is not None:
            samplers[name] = params
    if frenet:
        samplers["frenet"] = None
    lane_change = (None if meta is None
                   else np.array([bool(m.get("lane_change", False)) for m in meta]))
    out: dict[str, Any] = {"coverage": coverage_report(
        params.vae, scenes, samplers=samplers, lane_change=lane_change,
        num_samples=num_samples, key=key)}
    dens = tuple(n for n in ("flowplan", "il") if getattr(params, n, None) is not None)
    out["density_cost"] = None
    if dens:
        sub = jax.tree.map(lambda a: np.asarray(a)[:density_scenes], scenes)
        out["density_cost"] = density_cost(params, sub, key=jax.random.fold_in(key, 1),
                                           densities=(*dens, "vae"), temperature=temperature,
                                           temperature_mode=temperature_mode,
                                           **density_kwargs)
    return out


# ----------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    """python -m flowplan_jax.coverage --vae RUN [--flowplan RUN] [--il RUN] --split val"""
    import argparse
    import json
    import time
    from pathlib import Path

    from flowplan_jax.checkpoints import load_flow_checkpoint, load_vae_checkpoint
    from flowplan_jax.data.dataset import load_cli_dataset
    from flowplan_jax.samplers.learned import SamplerParams

    p = argparse.ArgumentParser(prog="python -m flowplan_jax.coverage",
                                description="coverage and density-cost numbers of issue 12")
    p.add_argument("--data", default=None)
    p.add_argument("--max-files", type=int, default=None)
    p.add_argument("--split", default="val", choices=("train", "val", "test"))
    p.add_argument("--vae", required=True, help="sigma-VAE run or model folder")
    p.add_argument("--flowplan", default=None, help="flowplan run folder")
    p.add_argument("--il", default=None, help="il run folder")
    p.add_argument("--frenet", action="store_true", help="add the random Frenet sampler")
    p.add_argument("--num-samples", type=int, default=64)
    p.add_argument("--max-scenes", type=int, default=None)
    p.add_argument("--density", action="store_true", help="also density_cost (needs a flow)")
    p.add_argument("--density-scenes", type=int, default=64)
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--temperature-mode", default="prior_iqr")
    p.add_argument("--min-cost-spread", type=float, default=0.1,
                   help="the flow's training floor of the prior cost spread (cost units)")
    p.add_argument("--out", default=None, help="write the JSON here")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    dataset = load_cli_dataset(args.data, args.max_files)
    split = getattr(dataset, args.split)
    scenes = jax.tree.map(np.asarray, split.scenes)
    meta = list(split.meta)
    if args.max_scenes is not None:
        scenes = jax.tree.map(lambda a: a[: args.max_scenes], scenes)
        meta = meta[: args.max_scenes]
    lane_change = np.array([bool(m.get("lane_change", False)) for m in meta])
    vae = load_vae_checkpoint(args.vae)
    example = jax.tree.map(lambda a: a[0], scenes)
    flows = {}
    for name in ("flowplan", "il"):
        run = getattr(args, name)
        if run is not None:
            flows[name] = load_flow_checkpoint(run, example)
    params = SamplerParams(vae=vae, **flows)
    samplers: dict[str, Any] = {"vae": params, **{k: params for k in flows}}
    if args.frenet:
        samplers["frenet"] = None
    key = jax.random.PRNGKey(args.seed)
    out = {"coverage": coverage_report(vae, scenes, samplers=samplers, lane_change=lane_change,
                                       num_samples=args.num_samples, key=key)}
    if args.density and flows:
        sub = jax.tree.map(lambda a: a[: args.density_scenes], scenes)
        out["density_cost"] = density_cost(params, sub, key=jax.random.fold_in(key, 1),
                                           densities=(*flows, "vae"),
                                           temperature=args.temperature,
                                           temperature_mode=args.temperature_mode,
                                           min_cost_spread=args.min_cost_spread)
    out["split"] = args.split
    out["num_scenes"] = int(scenes.actor_mask.shape[0])
    out["time_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
