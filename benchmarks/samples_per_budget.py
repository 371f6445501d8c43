"""What a sample and a millisecond buy: FlowPlan and sigma-VAE against polynomial Frenet sampling.

    python -m benchmarks.samples_per_budget --checkpoint OUT/models --data DIR \\
        --json outputs/bench/samples_per_budget.json [--scenes 64]

For sample budgets N in {1, 2, 4, ..., 1024}: the mean best-of cost, collision rate at 2 s
(against the actors' logged futures) and progress of the plan that `plan()` returns, for
FlowPlan, sigma-VAE, random Frenet and grid Frenet. Everyone plans on the same test scenes
with the same cost and the same two safety fallbacks. The Frenet grid at budget N is the
grid a user would pick for that budget (`samplers.frenet.frenet_grid_config_for`: the 3
lane options, as many in-lane offsets (odd, so the lane centre is included) and target
speeds as fit, 1-3 durations, over the same ranges as the random mode). Frenet candidates
are re-rolled through the bicycle before costing (inside `plan()`); each Frenet row also
reports `infeasible_share`, the share of its samples whose re-roll leaves the polynomial
(`frenet_candidates`).

Wall-clock budgets: the median latency of one jitted single-scene `plan()` call (batch 1,
this machine) is measured for every (sampler, N), all of them in interleaved rounds after
the costs (`benchmarks.common.interleaved_medians`, `--repeats` calls each), so that a slow
spell of a shared machine falls on every sampler alike; for a budget of B ms a sampler gets the
largest measured N whose median fits in B (`best_within_budget`: the largest, not the
cheapest, so no selection on noisy costs). `wall_clock` in the JSON holds, for B in 1, 2, 5
and 10 ms, each sampler's N and mean plan cost with its 95 % paired-bootstrap interval over
the scenes (`flowplan_jax.stats`; the same resamples for every sampler and N):
`{"budget_ms": [...], SAMPLER: {"n": [...], "cost": [...], "ci95": [[lo, hi], ...]}}`, None
where no measured N fits. `by_budget_ms` has the older per-budget rows (up to 100 ms).
The sample-efficiency ratio is the smallest Frenet N whose mean best cost is at most
FlowPlan's at N = 16, divided by 16 (None when no measured N matches it).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import (
    device_info,
    interleaved_medians,
    measure_matmul_gflops,
    write_json,
)
from experiments import evaluation as ev
from flowplan_jax import stats
from flowplan_jax.checkpoints import init_planner_params, load_planner_params
from flowplan_jax.cli import add_debug_flag, main_guard
from flowplan_jax.planner import PlannerConfig, plan
from flowplan_jax.samplers.frenet import FrenetConfig, frenet_candidates, frenet_grid_config_for

NS = tuple(2**k for k in range(11))
BUDGETS_MS = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
WALL_CLOCK_BUDGETS_MS = (1.0, 2.0, 5.0, 10.0)
SAMPLERS = ("flowplan", "vae", "frenet_random", "frenet_grid")
REFERENCE_N = 16


def grid_config_for(n: int, base: FrenetConfig = FrenetConfig()) -> FrenetConfig:
    """The Frenet grid with at most `n` samples (`samplers.frenet.frenet_grid_config_for`)."""
    return frenet_grid_config_for(n, base)


def config_for(sampler: str, n: int) -> PlannerConfig:
    if sampler == "frenet_grid":
        return PlannerConfig(sampler=sampler, frenet=grid_config_for(n))
    return PlannerConfig(sampler=sampler, num_samples=n)


def samples_of(config: PlannerConfig) -> int:
    return config.frenet.grid_size if config.sampler == "frenet_grid" else config.num_samples


def plan_cost_fn(config: PlannerConfig) -> Callable[[Any, Any, jax.Array], jax.Array]:
    """A jitted `plan()` (params, scene, key) -> its cost, the call whose latency is timed."""
    return jax.jit(lambda p, s, k: plan(p, s, k, config).cost)


def latencies_ms(
    params: Any, scene: Any, configs: dict[Any, PlannerConfig], repeats: int
) -> dict[Any, float]:
    """Median ms of one `plan()` call per config (name -> config), timed in interleaved
    rounds of 2 calls (`repeats` calls each in all)."""
    fns = {name: plan_cost_fn(cfg) for name, cfg in configs.items()}
    medians = interleaved_medians(fns, params, scene, jax.random.key(0),
                                  rounds=max(repeats // 2, 1), repeats=2)
    return {name: 1e3 * sec for name, sec in medians.items()}


def best_within_budget(rows: list[dict], sampler: str, budget_ms: float) -> dict | None:
    """The row of `sampler` with the largest N whose median latency fits `budget_ms`."""
    fits = [r for r in rows if r["sampler"] == sampler and r["latency_ms"] <= budget_ms]
    return max(fits, key=lambda r: r["n"]) if fits else None


def wall_clock_table(
    rows: list[dict], samplers: tuple[str, ...], budgets_ms: tuple[float, ...]
) -> dict[str, Any]:
    """{"budget_ms": [...], SAMPLER: {"n", "cost", "ci95"}} from rows with "latency_ms",
    "cost" and "ci95" (None entries where no N fits the budget)."""
    out: dict[str, Any] = {"budget_ms": list(budgets_ms)}
    for sampler in samplers:
        best = [best_within_budget(rows, sampler, b) for b in budgets_ms]
        out[sampler] = {
            "n": [r["n"] if r else None for r in best],
            "cost": [r["cost"] if r else None for r in best],
            "ci95": [r["ci95"] if r else None for r in best],
        }
    return out


def infeasible_share(scenes: Any, config: PlannerConfig, key: jax.Array) -> float:
    """Share of the Frenet samples of `config` whose bicycle re-roll leaves the polynomial
    by more than the tolerance (`frenet_candidates`), over the batched `scenes`."""
    grid = config.sampler == "frenet_grid"

    def one(scene, k):
        c = frenet_candidates(scene, k, config.num_samples, config.frenet, config.bicycle,
                              grid=grid)
        return jnp.sum(~c.feasible & c.valid), jnp.sum(c.valid)

    num = jax.tree_util.tree_leaves(scenes)[0].shape[0]
    bad, total = jax.jit(jax.vmap(one))(scenes, jax.random.split(key, num))
    return float(np.sum(bad) / max(int(np.sum(total)), 1))


def efficiency_ratio(rows: list[dict], frenet: str, reference: float) -> float | None:
    ok = [r["n"] for r in rows if r["sampler"] == frenet and r["cost"] <= reference]
    return min(ok) / REFERENCE_N if ok else None


@main_guard
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="OUT/models of a run (default: random weights, timing only)")
    parser.add_argument("--data", type=Path, default=None, help="default: synthetic scenes")
    parser.add_argument("--json", type=Path, default=Path("outputs/bench/samples_per_budget.json"))
    parser.add_argument("--scenes", type=int, default=64)
    parser.add_argument("--ns", type=str, default=",".join(map(str, NS)))
    parser.add_argument("--samplers", type=str, default=",".join(SAMPLERS))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    ns = tuple(int(v) for v in args.ns.split(","))
    samplers = tuple(args.samplers.split(","))
    if REFERENCE_N not in ns:
        parser.error(f"--ns must include the reference N = {REFERENCE_N}")

    from experiments.evaluate import data_summary, load_split
    from experiments.profiles import PAPER

    dataset, scenes = load_split(args.data, PAPER, "test")
    # a seeded sample spread over locations and files (not the first scenes of one map)
    scenes = ev.select_scenes(scenes, ev.split_meta(dataset, "test"), args.scenes, args.seed)[0]
    example = jax.tree_util.tree_map(lambda a: jnp.asarray(a[0]), scenes)
    if args.checkpoint is not None:
        params = load_planner_params(args.checkpoint, example)
    else:
        params = init_planner_params(example, key=jax.random.key(args.seed))
    key = jax.random.key(args.seed + 1000)
    matmul = measure_matmul_gflops()
    rows: list[dict] = []
    configs: dict[int, PlannerConfig] = {}
    for sampler in samplers:
        for n in ns:
            cfg = config_for(sampler, n)
            per = ev.planner_per_scene(params, scenes, cfg, [key])  # {metric: (1, scenes)}
            out = {
                "sampler": sampler,
                "n": samples_of(cfg),
                "requested_n": n,
                "cost": float(np.mean(per["cost"])),
                "ci95": stats.paired_bootstrap_ci(per["cost"][0], seed=args.seed).tolist(),
                "collision_2s": float(np.mean(per["collision_2.0s"])),
                "progress": float(np.mean(per["progress"])),
                "fallback_rate": float(np.mean(per["is_fallback"])),
            }
            if sampler.startswith("frenet"):
                out["infeasible_share"] = infeasible_share(scenes, cfg, key)
            if "num_infeasible" in per:
                out["num_infeasible"] = float(np.mean(per["num_infeasible"]))
            rows.append(out)
            configs[len(rows) - 1] = cfg
            print(f"{sampler:14s} N={out['n']:5d} cost={out['cost']:8.3f} "
                  f"coll2s={out['collision_2s']:.3f} progress={out['progress']:6.2f} "
                  f"fallback={out['fallback_rate']:.2f}", flush=True)
    print(f"timing {len(rows)} plan() configs in interleaved rounds ...", flush=True)
    for i, ms in latencies_ms(params, example, configs, args.repeats).items():
        rows[i]["latency_ms"] = ms
        print(f"{rows[i]['sampler']:14s} N={rows[i]['n']:5d} {ms:8.2f} ms", flush=True)
    by_budget = {}
    for sampler in samplers:
        by_budget[sampler] = []
        for budget in BUDGETS_MS:
            best = best_within_budget(rows, sampler, budget)
            by_budget[sampler].append({
                "budget_ms": budget,
                "n": best["n"] if best else None,
                "cost": best["cost"] if best else None,
                "collision_2s": best["collision_2s"] if best else None,
                "progress": best["progress"] if best else None,
            })
    ratios = {}
    ref = [r for r in rows if r["sampler"] == "flowplan" and r["requested_n"] == REFERENCE_N]
    if ref:
        for frenet in ("frenet_random", "frenet_grid"):
            ratios[frenet] = efficiency_ratio(rows, frenet, ref[0]["cost"])
    payload = {
        "rows": rows,
        "by_budget_ms": by_budget,
        "wall_clock": wall_clock_table(rows, samplers, WALL_CLOCK_BUDGETS_MS),
        "sample_efficiency_vs_flowplan_at_16": ratios,
        "matmul_gflops": matmul,
        "device": device_info(),
        "weights": "trained" if args.checkpoint else "random",
        "data": data_summary(dataset) | {"scenes": ev.num_scenes(scenes)},
    }
    write_json(args.json, payload)
    plot(payload, args.json.with_suffix(".png"))
    print(f"sample efficiency (Frenet N / 16 to match FlowPlan@16): {ratios}")
    print(f"wrote {args.json} and {args.json.with_suffix('.png')}")
    return 0


def plot(payload: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for sampler in dict.fromkeys(r["sampler"] for r in payload["rows"]):
        mine = [r for r in payload["rows"] if r["sampler"] == sampler]
        ax1.plot([r["n"] for r in mine], [r["cost"] for r in mine], "o-", label=sampler)
        ax2.plot([r["latency_ms"] for r in mine], [r["cost"] for r in mine], "o-", label=sampler)
    for ax, xl in ((ax1, "samples N"), (ax2, "median plan() latency (ms, one scene)")):
        ax.set_xscale("log")
        ax.set_xlabel(xl)
        ax.set_ylabel("mean plan cost (fallbacks included)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"samples per budget ({payload['weights']} weights, "
                 f"{payload['device']['device']})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
