"""Evaluation of every sampler on a batch of scenes: the paper's table, best-of-N curves,
CEM on flow density / planner cost, and partition-function diagnostics.

All functions take batched scenes (a `Scene` with a leading axis, numpy) and plan through
`planner.plan` (the same entry point a user calls), in fixed-size chunks so each
(sampler, config) compiles once.

The paper's protocol (`table_per_scene`, `best_of_n_per_scene`, `summarise_protocol`):
every sampler plans WITHOUT the safety fallbacks and with the same N (the Frenet grid is
sized to N), over S seeds; per-scene values are kept (seeds x scenes) and every mean gets a
95 % paired-bootstrap interval over scenes (`flowplan_jax.stats`). The evaluated scenes of a
split are a seeded stratified sample over (location, file) (`sample_scenes`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax import stats
from flowplan_jax.cem import CEMConfig, run_cem
from flowplan_jax.costs import batched_planner_cost
from flowplan_jax.dynamics import initial_state_from, rollout_bicycle
from flowplan_jax.metrics import DEFAULT_COLLISION_TIMES, best_of_n_curve, planning_metrics
from flowplan_jax.planner import PlannerConfig, plan
from flowplan_jax.samplers import frenet as frenet_lib
from flowplan_jax.samplers import learned
from flowplan_jax.samplers.frenet import FrenetConfig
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


def planner_row(
    params: Any, scenes: Scene, config: PlannerConfig, *, key: jax.Array
) -> dict[str, Any]:
    """Mean metrics of `plan()`'s chosen trajectory over the scenes (one seed, `key`)."""
    per = planner_per_scene(params, scenes, config, [key])
    return _summarise({m: v[0] for m, v in per.items()})


# ----------------------------------------------------------------------------- scene choice


def sample_scenes(meta: list[dict], k: int, seed: int) -> np.ndarray:
    """Indices (sorted) of `k` scenes spread over locations and files, seeded.

    Stratified round-robin: the locations in a seeded order; each round takes one scene from
    every location that has scenes left, from that location's next file (its files in a
    seeded order, cycled), that file's next scene (in a seeded order). So locations get
    equal shares while they last, and within a location every file gives a scene before any
    gives a second. All scenes when `k` >= len(meta). Meta dicts without "location" / "file"
    count as one location / file (a plain seeded sample then).
    """
    n = len(meta)
    if k >= n:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    groups: dict[str, dict[str, list[int]]] = {}
    for i, m in enumerate(meta):
        loc = str(m.get("location", "?"))
        groups.setdefault(loc, {}).setdefault(str(m.get("file", "?")), []).append(i)
    locations = sorted(groups)
    locations = [locations[j] for j in rng.permutation(len(locations))]
    queues: dict[str, list[list[int]]] = {}
    for loc in locations:
        files = sorted(groups[loc])
        queues[loc] = [
            [groups[loc][f][j] for j in rng.permutation(len(groups[loc][f]))]
            for f in (files[j] for j in rng.permutation(len(files)))
        ]
    next_file = dict.fromkeys(locations, 0)
    picked: list[int] = []
    while len(picked) < k:
        for loc in locations:
            files = [q for q in queues[loc] if q]
            if not files or len(picked) >= k:
                continue
            queue = files[next_file[loc] % len(files)]
            next_file[loc] += 1
            picked.append(queue.pop(0))
    return np.sort(np.asarray(picked, np.int64))


def subset(scenes: Scene, idx: np.ndarray) -> Scene:
    return jax.tree_util.tree_map(lambda a: a[np.asarray(idx)], scenes)


# ----------------------------------------------------------------------------- the protocol

# Scalar per-scene metric -> table row key (collisions are nested under "collision").
_ROW_KEYS = {"jerk": "jerk", "lateral_acceleration": "lat_accel", "progress": "progress",
             "cost": "cost", "is_fallback": "fallback_rate", "num_infeasible": "infeasible"}
DETERMINISTIC = ("frenet_grid",)  # one plan per scene whatever the key


def frenet_grid_config(n: int, base: FrenetConfig = FrenetConfig()) -> FrenetConfig:
    """The Frenet grid of at most `n` samples (the sampler's own sizing function when it has
    one, else the benchmark's)."""
    sizing = getattr(frenet_lib, "frenet_grid_config_for", None)
    if sizing is None:
        from benchmarks.samples_per_budget import grid_config_for as sizing
    return sizing(n, base)


# the offset coordinate's ablation (issue 12): sampler "vae" drawn in FlowPlan's variable
OFFSET_ABLATION = "vae_offset"


def row_sampler(name: str, base: PlannerConfig = PlannerConfig(),
                prior_accel_offset: float = 0.0) -> tuple[str, PlannerConfig]:
    """(planner sampler, base config) of an evaluated row: `OFFSET_ABLATION` is sampler
    "vae" with `PlannerConfig.prior_accel_offset` (> 0 required); any other name is the
    planner's sampler of that name with `base` unchanged."""
    if name != OFFSET_ABLATION:
        return name, base
    if prior_accel_offset <= 0:
        raise ValueError(f"{OFFSET_ABLATION!r} needs an offset scale > 0 (m/s^2), got "
                         f"{prior_accel_offset}")
    return "vae", dataclasses.replace(base, sampler="vae",
                                      prior_accel_offset=prior_accel_offset)


def sampler_config(
    sampler: str, n: int, base: PlannerConfig = PlannerConfig(), *,
    include_fallbacks: bool = False, size_grid: bool = True, **kw: Any,
) -> PlannerConfig:
    """`base` for `sampler` with N = `n` (the grid sized to `n` unless `size_grid` is off)."""
    cfg = dataclasses.replace(base, sampler=sampler, num_samples=n,
                              include_fallbacks=include_fallbacks, **kw)
    if sampler == "frenet_grid" and size_grid:
        cfg = dataclasses.replace(cfg, frenet=frenet_grid_config(n, base.frenet))
    return cfg


def samples_of(config: PlannerConfig) -> int:
    """Candidates a plan samples (the grid's size for the grid)."""
    return config.frenet.grid_size if config.sampler == "frenet_grid" else config.num_samples


def seed_keys(key: jax.Array, num_seeds: int) -> list[jax.Array]:
    """Seed 0 is `key` itself (so S = 1 gives the single-seed numbers), seed s fold_in(key, s)."""
    return [key if s == 0 else jax.random.fold_in(key, s) for s in range(num_seeds)]


def _over_seeds(fn, scenes: Scene, keys: list[jax.Array], deterministic: bool) -> Any:
    """`map_chunks(fn, scenes, key)` for each key, stacked on a leading seed axis."""
    outs = [map_chunks(fn, scenes, k) for k in (keys[:1] if deterministic else keys)]
    out = jax.tree_util.tree_map(lambda *a: np.stack(a, 0), *outs)
    if deterministic and len(keys) > 1:
        out = jax.tree_util.tree_map(lambda a: np.repeat(a, len(keys), 0), out)
    return out


def planner_per_scene(
    params: Any, scenes: Scene, config: PlannerConfig, keys: list[jax.Array]
) -> dict[str, np.ndarray]:
    """Per-scene metrics of `plan()`'s chosen trajectory: {metric: (S, N scenes)}.

    Metrics: those of `metrics.planning_metrics`, "cost", "is_fallback" and, where the
    planner reports it (`Plan.num_infeasible`), "num_infeasible" (Frenet candidates
    rejected as not drivable by the bicycle).
    """

    fn = _planner_metrics_fn(config)
    return _over_seeds(lambda b, k: fn(params, b, k), scenes, keys,
                       config.sampler in DETERMINISTIC)


# The evaluation's compiled functions, one per static config: the weights are arguments, not
# constants closed over, so the same config on weights of the same shapes (seeds, a second
# flow of a sweep, a re-evaluation in the same process) reuses the executable.
@functools.lru_cache(maxsize=64)
def _planner_metrics_fn(config: PlannerConfig):
    def one(params: Any, scene: Scene, k: jax.Array) -> dict[str, jnp.ndarray]:
        p = plan(params, scene, k, config)
        m = _metrics_of(p.trajectory, scene, config)
        m["is_fallback"] = p.is_fallback
        infeasible = getattr(p, "num_infeasible", None)
        if infeasible is not None:
            m["num_infeasible"] = jnp.asarray(infeasible, jnp.float32)
        return m

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


@functools.lru_cache(maxsize=16)
def _human_metrics_fn(config: PlannerConfig):
    return jax.jit(jax.vmap(lambda s: _metrics_of(s.expert, s, config)))


@functools.lru_cache(maxsize=64)
def _best_of_n_fn(config: PlannerConfig, ns: tuple[int, ...]):
    def one(params: Any, scene: Scene, k: jax.Array) -> dict[str, jnp.ndarray]:
        p = plan(params, scene, k, config)
        res = {"cost": best_of_n_curve(p.candidate_costs, ns)}
        infeasible = getattr(p, "num_infeasible", None)
        if infeasible is not None:
            res["num_infeasible"] = jnp.asarray(infeasible, jnp.float32)[None]
        return res

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def human_per_scene(scenes: Scene, config: PlannerConfig = PlannerConfig()) -> dict:
    """The logged expert's per-scene metrics, {metric: (1, N scenes)}."""
    fn = _human_metrics_fn(config)
    return jax.tree_util.tree_map(lambda a: a[None],
                                  map_chunks(lambda b, _k: fn(b), scenes, jax.random.key(0)))


def _lists(d: dict[str, np.ndarray]) -> dict[str, list]:
    return {k: np.asarray(v, np.float64).tolist() for k, v in d.items()}


def table_per_scene(
    params: Any,
    scenes: Scene,
    *,
    num_samples: int,
    keys: list[jax.Array],
    rows: dict[str, str] = TABLE_ROWS,
    base: PlannerConfig = PlannerConfig(),
    include_fallbacks: bool = False,
    size_grid: bool = True,
) -> dict[str, dict[str, Any]]:
    """Per-scene values of the metrics table (JSON-able lists): {row: {"sampler",
    "num_samples", "values": {metric: S x N}}}; "Human" has one seed.

    The paper's protocol is the default: no fallbacks, the grid sized to `num_samples`.
    `include_fallbacks=True, size_grid=False` gives the planner's deployed setting (the two
    fallbacks in every candidate set, the default 100-point grid)."""
    out = {"Human": {"sampler": "expert", "num_samples": 0,
                     "values": _lists(human_per_scene(scenes, base))}}
    for name, sampler in rows.items():
        cfg = sampler_config(sampler, num_samples, base, include_fallbacks=include_fallbacks,
                             size_grid=size_grid)
        out[name] = {"sampler": sampler, "num_samples": samples_of(cfg),
                     "include_fallbacks": include_fallbacks,
                     "values": _lists(planner_per_scene(params, scenes, cfg, keys))}
    return out


def table_with_fallbacks_per_scene(
    params: Any,
    scenes: Scene,
    table: dict[str, dict[str, Any]],
    *,
    key: jax.Array,
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, dict[str, Any]]:
    """`table_per_scene(..., keys=[key], include_fallbacks=True, size_grid=False)` from the
    fallback-free `table` (the same rows and N, its seed 0 planned with `key`) and one
    fallback-only pass, instead of planning every row again with the fallbacks in.

    With fallbacks, `plan()` takes the argmin of the costs of [samples, fallbacks]: the
    samples' best unless a fallback costs strictly less (argmin's first index wins ties),
    and the fallbacks do not depend on the sampler or the key. So each scene's metrics are
    the fallback-free plan's where its cost is <= the best fallback's, else the
    fallback-only plan's. The grid row uses the default grid (`size_grid=False`), which
    `table` (the grid sized to N) does not hold: that row is planned fallback-free once
    more. Not valid with a tail or gradient refinement in `base` (their choice is not an
    argmin over independent candidates); those are off in the table's protocol.
    """
    if base.tail.steps or base.refine.steps:
        raise ValueError("table_with_fallbacks_per_scene: the tail and refinement must be off")
    fb_cfg = sampler_config("fallback", base.num_samples, base, include_fallbacks=True)
    fallback = planner_per_scene(params, scenes, fb_cfg, [key])
    out: dict[str, dict[str, Any]] = {}
    for name, entry in table.items():
        if entry["sampler"] == "expert":
            out[name] = entry
            continue
        cfg = sampler_config(entry["sampler"], entry["num_samples"], base, size_grid=False)
        if entry["sampler"] == "frenet_grid":
            values = planner_per_scene(params, scenes, cfg, [key])
        else:
            values = {m: np.asarray(v, np.float64)[:1] for m, v in entry["values"].items()}
        use_fb = fallback["cost"] < values["cost"]
        merged = {m: np.where(use_fb, fallback[m], v) for m, v in values.items()
                  if m in fallback and m != "num_infeasible"}
        merged["is_fallback"] = use_fb.astype(np.float64)
        if "num_infeasible" in values:  # the sampler's own rejections, fallbacks or not
            merged["num_infeasible"] = values["num_infeasible"]
        out[name] = {"sampler": entry["sampler"], "num_samples": samples_of(cfg),
                     "include_fallbacks": True, "values": _lists(merged)}
    return out


def best_of_n_per_scene(
    params: Any,
    scenes: Scene,
    sampler: str,
    ns: tuple[int, ...],
    *,
    keys: list[jax.Array],
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, Any]:
    """Per-scene best-of-n sample cost (no fallbacks) for n in `ns`: {"n" (samples used),
    "requested_n", "cost": S x N scenes x len(ns)} (JSON-able), plus "num_infeasible"
    (S x N x 1 at max n, or per n for the grid) where the planner reports it.

    Sampled: the first n of one set of max(ns) samples. The grid: the grid sized to each n
    (a different, deterministic set per n).
    """
    out: dict[str, Any] = {"requested_n": list(ns)}
    if sampler == "frenet_grid":
        costs, infeasible, used = [], [], []
        for n in ns:
            cfg = sampler_config(sampler, n, base)
            per = planner_per_scene(params, scenes, cfg, keys)
            costs.append(per["cost"])
            if "num_infeasible" in per:
                infeasible.append(per["num_infeasible"])
            used.append(samples_of(cfg))
        out["n"] = used
        out["cost"] = np.stack(costs, -1).tolist()
        if infeasible:
            out["num_infeasible"] = np.stack(infeasible, -1).tolist()
        return out
    cfg = sampler_config(sampler, max(ns), base, return_candidates=True)
    fn = _best_of_n_fn(cfg, tuple(ns))
    per = _over_seeds(lambda b, k: fn(params, b, k), scenes, keys, False)
    out["n"] = list(ns)
    out |= {k: np.asarray(v, np.float64).tolist() for k, v in per.items()}
    return out


def _row_summary(values: dict[str, Any], idx: np.ndarray | None, resamples: int,
                 seed: int) -> dict[str, Any]:
    """Means and paired-bootstrap intervals of one row's per-scene values."""
    row: dict[str, Any] = {"collision": {}}
    ci: dict[str, Any] = {"collision": {}}
    for metric, v in values.items():
        a = np.asarray(v, np.float64)
        if idx is not None:
            a = a[:, idx]
        mean, interval = stats.mean_and_ci(a, resamples, seed)
        if metric.startswith("collision_"):
            t = metric[len("collision_"):-1]
            row["collision"][t], ci["collision"][t] = mean, interval
        elif metric in _ROW_KEYS:
            row[_ROW_KEYS[metric]], ci[_ROW_KEYS[metric]] = mean, interval
    row["ci95"] = ci
    return row


def _table(per_rows: dict[str, Any], idx, resamples: int, seed: int) -> dict[str, Any]:
    table = {}
    for name, entry in per_rows.items():
        table[name] = _row_summary(entry["values"], idx, resamples, seed)
        if name != "Human":
            table[name]["sampler"] = entry["sampler"]
            table[name]["num_samples"] = entry["num_samples"]
            if "num_infeasible" in entry["values"] and entry["num_samples"]:
                table[name]["infeasible_fraction"] = (
                    table[name]["infeasible"] / entry["num_samples"]
                )
    return table


def _curves(per_bon: dict[str, Any], idx, resamples: int, seed: int) -> dict[str, Any]:
    out = {}
    for sampler, entry in per_bon.items():
        c = np.asarray(entry["cost"], np.float64)  # (S, N, K)
        if idx is not None:
            c = c[:, idx]
        vals = np.moveaxis(c, -1, 1)  # (S, K, N)
        ci = stats.paired_bootstrap_ci(vals, resamples, seed)
        out[sampler] = {"n": list(entry["n"]), "requested_n": list(entry["requested_n"]),
                        "cost": vals.mean(0).mean(-1).tolist(), "ci95": ci.tolist()}
        if "num_infeasible" in entry:
            inf = np.asarray(entry["num_infeasible"], np.float64)
            out[sampler]["num_infeasible"] = inf.mean((0, 1)).tolist()
    return out


def _differences(per: dict[str, Any], resamples: int, seed: int) -> dict[str, Any]:
    """FlowPlan minus every other sampler (paired: the same scene resamples), best-of-N at
    each requested n both have, and the table's cost."""
    out: dict[str, Any] = {"best_of_n": {}, "table": {}}
    bon = per.get("best_of_n", {})
    if "flowplan" in bon:
        fp = bon["flowplan"]
        fp_c = np.moveaxis(np.asarray(fp["cost"], np.float64), -1, 1).mean(0)  # (K, N)
        for other, entry in bon.items():
            if other == "flowplan":
                continue
            oc = np.moveaxis(np.asarray(entry["cost"], np.float64), -1, 1).mean(0)
            common = [n for n in fp["requested_n"] if n in entry["requested_n"]]
            if not common:
                continue
            a = fp_c[[fp["requested_n"].index(n) for n in common]]
            b = oc[[entry["requested_n"].index(n) for n in common]]
            out["best_of_n"][f"flowplan - {other}"] = {
                "requested_n": common, "diff": (a - b).mean(-1).tolist(),
                "ci95": stats.paired_difference_ci(a, b, resamples, seed).tolist(),
            }
    rows = per.get("table", {})
    if "FlowPlan" in rows:
        fp_cost = np.asarray(rows["FlowPlan"]["values"]["cost"], np.float64).mean(0)
        for name, entry in rows.items():
            if name == "FlowPlan":
                continue
            oc = np.asarray(entry["values"]["cost"], np.float64).mean(0)
            out["table"][f"FlowPlan - {name}"] = {
                "cost": float((fp_cost - oc).mean()),
                "ci95": stats.paired_difference_ci(fp_cost, oc, resamples, seed).tolist(),
            }
    return out


# the sample-efficiency references (issue 12): FlowPlan's best-of-n against these best-of-n_ref;
# "vae_offset" (the sigma-VAE prior with FlowPlan's offset coordinate, the ablation of that
# coordinate) is present only when FlowPlan has one (`evaluate.evaluate_models`)
SAMPLE_EFFICIENCY_REFERENCES = (("frenet_random", 1024), ("vae", 64), ("vae_offset", 64))


def smallest_from(ns: list[int], holds: list[bool]) -> int | None:
    """The smallest n (of ascending `ns`) such that `holds` is True there AND at every larger
    n; None when it does not hold at the largest n (an isolated True does not count)."""
    out = None
    for n, h in sorted(zip(ns, holds, strict=True), reverse=True):
        if not h:
            break
        out = n
    return out


def _sample_efficiency(per_bon: dict[str, Any], curves: dict[str, Any], resamples: int,
                       seed: int, references=SAMPLE_EFFICIENCY_REFERENCES) -> dict[str, Any]:
    """FlowPlan's best-of-n at every n against each reference sampler's best-of-n_ref.

    Two criteria per n: "interval_below" (FlowPlan@n's 95 % interval lies wholly below the
    reference's: upper < lower, the two unpaired intervals of "best_of_n") and
    "paired_below" (the paired-bootstrap interval of FlowPlan@n minus reference@n_ref per
    scene, same scene resamples, has upper < 0). "smallest_n_*" = the smallest n from which
    the criterion holds at every larger n too (None if it fails at the largest n). When n_ref
    is not among the reference's requested n, its largest requested n is used
    ("reference.n" is the one used, "reference.n_target" the one asked for).
    """
    out: dict[str, Any] = {}
    if "flowplan" not in per_bon:
        return out
    fp = per_bon["flowplan"]
    fp_ns = list(fp["requested_n"])
    fp_c = np.moveaxis(np.asarray(fp["cost"], np.float64), -1, 1).mean(0)  # (K, N)
    fp_ci = np.asarray(curves["flowplan"]["ci95"], np.float64)
    for sampler, n_ref in references:
        if sampler not in per_bon:
            continue
        entry = per_bon[sampler]
        req = list(entry["requested_n"])
        n_used = n_ref if n_ref in req else max(req)
        j = req.index(n_used)
        ref_c = np.moveaxis(np.asarray(entry["cost"], np.float64), -1, 1).mean(0)[j]  # (N,)
        if ref_c.shape[-1] != fp_c.shape[-1]:
            continue  # not the same scenes: no paired comparison
        ref_ci = [float(x) for x in curves[sampler]["ci95"][j]]
        b = np.broadcast_to(ref_c, fp_c.shape)
        diff_ci = np.asarray(stats.paired_difference_ci(fp_c, b, resamples, seed)).reshape(-1, 2)
        # NaN (a non-finite interval) compares False: no claim without an interval
        interval_below = [bool(fp_ci[k, 1] < ref_ci[0]) for k in range(len(fp_ns))]
        paired_below = [bool(diff_ci[k, 1] < 0.0) for k in range(len(fp_ns))]
        out[f"{sampler}@{n_ref}"] = {
            "reference": {"sampler": sampler, "n": n_used, "n_target": n_ref,
                          "samples": list(entry["n"])[j], "fallback": n_used != n_ref,
                          "cost": float(ref_c.mean()), "ci95": ref_ci},
            "flowplan_n": fp_ns,
            "flowplan_cost": fp_c.mean(-1).tolist(),
            "flowplan_ci95": fp_ci.tolist(),
            "interval_below": interval_below,
            "paired_diff": (fp_c - ref_c).mean(-1).tolist(),
            "paired_ci95": diff_ci.tolist(),
            "paired_below": paired_below,
            "smallest_n_interval_below": smallest_from(fp_ns, interval_below),
            "smallest_n_paired_below": smallest_from(fp_ns, paired_below),
        }
    return out


def _groups(meta: list[dict] | None, n: int) -> dict[str, dict[str, np.ndarray]]:
    if not meta:
        return {}
    locs: dict[str, list[int]] = {}
    lanes: dict[str, list[int]] = {}
    for i, m in enumerate(meta[:n]):
        locs.setdefault(str(m.get("location", "?")), []).append(i)
        if "lane_change" in m:
            lanes.setdefault("lane_change" if m["lane_change"] else "keep_lane", []).append(i)
    return {"by_location": {k: np.asarray(v) for k, v in sorted(locs.items())},
            "by_lane_change": {k: np.asarray(v) for k, v in sorted(lanes.items())}}


def summarise_protocol(
    per: dict[str, Any], meta: list[dict] | None = None, *, num_resamples: int = 2000,
    seed: int = 0, references: tuple[tuple[str, int], ...] = SAMPLE_EFFICIENCY_REFERENCES,
) -> dict[str, Any]:
    """results.json's protocol sections from the per-scene values (`table_per_scene`,
    `best_of_n_per_scene` outputs under "table", "table_with_fallbacks", "best_of_n").

    Returns "table", "table_with_fallbacks" (rows: means, "ci95" per metric), "best_of_n"
    ({sampler: {"n", "requested_n", "cost", "ci95"}}), "paired_differences" (FlowPlan
    minus each other sampler), "sample_efficiency" (with FlowPlan in best_of_n: its best-of-n
    against `references`, by default random Frenet's best-of-1024 and sigma-VAE's best-of-64,
    `_sample_efficiency`)
    and, with `meta` (the LABELS of the evaluated scenes, in
    order: used for reporting only), "by_location" and "by_lane_change": {group:
    {"num_scenes", "table", "best_of_n", "sample_efficiency" (with FlowPlan)}} over that
    group's scenes.
    """
    out: dict[str, Any] = {}
    for section in ("table", "table_with_fallbacks"):
        if section in per:
            out[section] = _table(per[section], None, num_resamples, seed)
    if "best_of_n" in per:
        out["best_of_n"] = _curves(per["best_of_n"], None, num_resamples, seed)
    out["paired_differences"] = _differences(per, num_resamples, seed)
    if "flowplan" in out.get("best_of_n", {}):
        out["sample_efficiency"] = _sample_efficiency(per["best_of_n"], out["best_of_n"],
                                                      num_resamples, seed, references)
    first = next(iter(per.get("table", {}).values()), None)
    n = len(first["values"]["cost"][0]) if first else 0
    if not n and per.get("best_of_n"):
        n = np.asarray(next(iter(per["best_of_n"].values()))["cost"]).shape[1]
    for name, groups in _groups(meta, n).items():
        out[name] = {}
        for group, idx in groups.items():
            curves = _curves(per.get("best_of_n", {}), idx, num_resamples, seed)
            out[name][group] = {
                "num_scenes": len(idx),
                "table": _table(per.get("table", {}), idx, num_resamples, seed),
                "best_of_n": curves,
            }
            if "flowplan" in curves:
                sub = {k: v | {"cost": np.asarray(v["cost"], np.float64)[:, idx]}
                       for k, v in per["best_of_n"].items()}
                out[name][group]["sample_efficiency"] = _sample_efficiency(
                    sub, curves, num_resamples, seed, references)
    return out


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
    temperature_mode: str = "fixed",
    temperature_samples: int = 16,
    min_cost_spread: float = 0.1,
    boundary: float = 3.0,
    boundary_weight: float = 10.0,
    base: PlannerConfig = PlannerConfig(),
) -> dict[str, dict[str, float]]:
    """log Z, reverse KL and ESS per sampler, against the target the flows are trained on.

    The target is exp(-E) with E = `candidates.normalised_energy(cost, prior costs,
    temperature, temperature_mode)` + `boundary_weight * boundary_penalty(z, boundary)`,
    the prior costs from `temperature_samples` decoded sigma-VAE prior draws of the scene,
    exactly as in training (`train.flow`), so a flow trained with a normalised temperature
    is judged against its own target. (Without the boundary term exp(-E) does not decay in
    z, since decoded controls saturate, and Z is not finite.) Two estimates per sampler:
    self-normalised, with the sampler as its own proposal (`log_z`, `reverse_kl`, `ess`),
    and against a reference log Z that does not depend on the sampler: `n` draws of the
    N(0, I) prior of the sampler's variable (`log_z_ref`; `reverse_kl_ref`, `mass` =
    Z_q / Z_ref, `ess_ref`; `diagnostics.reference_diagnostics`). "flowplan", "vae" and
    "il" share the sigma-VAE latent, so their `log_z_ref` is one number; "naf" lives in the
    unsquashed control space (its log Z is not comparable with theirs).
    """
    from flowplan_jax.candidates import boundary_penalty, normalised_energy
    from flowplan_jax.diagnostics import (
        log_partition,
        partition_diagnostics,
        reference_diagnostics,
    )
    from flowplan_jax.models.flow import standard_normal_log_prob

    vae_params = learned.SamplerParams(vae=getattr(params, "vae", None))

    def energy_fn(scene: Scene, k: jax.Array):
        def edge(z):
            return boundary_weight * boundary_penalty(z, boundary)

        if temperature_mode == "fixed" or vae_params.vae is None:
            return lambda c, z: c / temperature + edge(z)
        prior = learned.latent_ops("vae", vae_params, scene, base.bicycle)
        z0 = jax.random.normal(k, (temperature_samples, prior.dim), jnp.float32)
        c0 = _decode_cost(prior, scene, z0, base)
        return lambda c, z: normalised_energy(c, c0, temperature, temperature_mode,
                                              min_cost_spread) + edge(z)

    out = {}
    for sampler in samplers:
        if getattr(params, sampler, None) is None:
            continue

        def one(scene: Scene, k: jax.Array, sampler=sampler):
            k_q, k_ref, k_e = jax.random.split(k, 3)
            ops = learned.latent_ops(sampler, params, scene, base.bicycle)
            energy = energy_fn(scene, k_e)
            z, log_q = ops.sample(k_q, n)
            z_ref = jax.random.normal(k_ref, (n, ops.dim), jnp.float32)
            return (energy(_decode_cost(ops, scene, z, base), z), log_q,
                    energy(_decode_cost(ops, scene, z_ref, base), z_ref),
                    standard_normal_log_prob(z_ref))

        e, log_q, e_ref, log_p_ref = (
            jnp.asarray(a) for a in map_chunks(jax.jit(jax.vmap(one)), scenes, key))
        diag = partition_diagnostics(e, log_q, 1.0)
        log_z_ref = log_partition(e_ref, log_p_ref, 1.0)
        ref = reference_diagnostics(e, log_q, log_z_ref, 1.0)
        out[sampler] = {
            "log_z": diag["mean_log_z"],
            "reverse_kl": diag["mean_reverse_kl"],
            "ess": diag["mean_ess"],
            "log_z_ref": float(jnp.mean(log_z_ref)),
            "reverse_kl_ref": float(jnp.mean(ref["reverse_kl_ref"])),
            "mass": float(jnp.median(ref["mass"])),
            "ess_ref": float(jnp.mean(ref["ess_ref"])),
            "num_samples": n,
            "temperature": temperature,
            "temperature_mode": temperature_mode,
        }
    return out


def select_scenes(
    scenes: Scene, meta: list[dict] | None, k: int, seed: int
) -> tuple[Scene, list[dict] | None, np.ndarray]:
    """The `k` evaluated scenes of a split: `sample_scenes` over `meta` (the first `k` when
    there is no meta). Returns (scenes, their meta, their indices in the split)."""
    n = num_scenes(scenes)
    if meta is not None and len(meta) != n:
        raise ValueError(f"select_scenes: {len(meta)} meta dicts for {n} scenes")
    idx = sample_scenes(meta, k, seed) if meta is not None else np.arange(min(k, n))
    return subset(scenes, idx), ([meta[int(i)] for i in idx] if meta else None), idx


def split_meta(dataset: Any, split: str) -> list[dict] | None:
    """The meta dicts of a dataset split ("all": train + val + test), None if it has none."""
    names = ("train", "val", "test") if split == "all" else (split,)
    out: list[dict] = []
    for name in names:
        batch = getattr(dataset, name)
        if len(batch) and getattr(batch, "meta", None) is None:
            return None
        out += list(batch.meta) if len(batch) else []
    return out


def scene_labels(meta: list[dict] | None, idx: np.ndarray) -> list[dict]:
    """What results record of each evaluated scene (its split index and identity)."""
    keys = ("file", "location", "vehicle_id", "t0", "lane_change")
    return [{"index": int(i)} | {k: m[k] for k in keys if k in m}
            for i, m in zip(idx, meta or [{}] * len(idx), strict=True)]
