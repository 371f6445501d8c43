"""Planner latency: median wall time of one jitted `plan()` call, FlowPlan vs Frenet.

    python -m benchmarks.latency --json outputs/bench/latency.json [--checkpoint RUN]

For N in {1, 16, 64, 256, 1024, 4096} samples, one scene and a batch of 32 scenes, after warm-up:
median milliseconds per call (over at least `--min-seconds` of calls per executable), the
FLOPs per call from XLA's cost analysis, the achieved
GFLOP/s and this machine's float32 matmul GFLOP/s measured in the same run (the ceiling a
dense workload could reach here). XLA's cost analysis counts the body of a loop once, not
once per trip, so for the scanned parts (the flow's layers, the bicycle rollout, the
fallbacks) `gflop_per_call` is a lower bound and `achieved_gflops` with it. Random weights
cost the same FLOPs as trained ones, so no checkpoint is needed. The learned samplers' rows
are measured at the model sizes of each profile named by `--models` (default "fast,paper",
the row's `models` field): "fast" is what `experiments.run --profile fast` trains, the
models sized for a planning budget (chosen on the validation quality-latency curve below:
sigma-VAE split decoder, 64-unit flow conditioners, K = 4 sigmoids), "paper" the paper's
(256-unit conditioners, K = 8, the tiled decoder); Frenet rows have no models and are
measured once (`models` None). `--checkpoint` uses
trained weights and the first test scene of the data instead of a synthetic scene. Scenes
and weights are device arrays before timing (host-to-device copies are not planning).
Each row also times the same plan from `planner.make_planner` (weights compiled into the
executable, not passed per call): `median_ms_weights_compiled_in`. All rows of one (N,
batch), every sampler and model size, are timed in the same interleaved rounds, so their
ratios share the machine's state; `over_frenet_random` is a row's `median_ms` over random
Frenet's at the same (N, batch).

Quality against latency (`--curve NAME=RUN_MODELS,... --data DIR`): for each trained model
folder, the median ms of one FlowPlan `plan()` call (batch 1) and the mean best-of-N plan
cost (no fallbacks, the paper's protocol) with its 95 % bootstrap interval over a seeded
sample of `--curve-scenes` **validation** scenes, at every N of `--curve-ns`; written to
the JSON as `quality_latency: [{"model", "n", "ms", "cost", "ci95", "flow", "vae"}]`.
Model sizes are chosen on this curve, so it reads the validation split, never the test split.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import (
    device_info,
    measure_matmul_gflops,
    median_time,
    timings,
    write_json,
)
from flowplan_jax.checkpoints import init_planner_params, load_planner_params
from flowplan_jax.cli import add_debug_flag, main_guard
from flowplan_jax.data.synthetic import synthetic_scenes
from flowplan_jax.models.flow_setup import FlowArchitecture
from flowplan_jax.planner import LATENT_SAMPLERS, PlannerConfig, make_planner, plan, plan_batch
from flowplan_jax.types import observation_of

NS = (1, 16, 64, 256, 1024, 4096)
BATCHES = (1, 32)
SAMPLERS = ("flowplan", "frenet_random")
MODEL_PROFILES = ("fast", "paper")


def xla_flops(compiled: Any) -> float:
    """FLOPs of a compiled executable from XLA's cost analysis (nan if unavailable)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list | tuple):
        analysis = analysis[0] if analysis else {}
    return float((analysis or {}).get("flops", float("nan")))


def profile_params(example: Any, profile: str, flow_overrides: dict | None = None) -> Any:
    """Random weights at the model sizes of `experiments.profiles.PROFILES[profile]`: its
    FlowPlan / NAF / IL architecture fields (FlowPlan's, overridden by `flow_overrides`,
    for every flow) and its sigma-VAE config."""
    from experiments.profiles import PROFILES

    if profile not in PROFILES:
        raise ValueError(f"--models: unknown profile {profile!r}, expected some of "
                         f"{sorted(PROFILES)}")
    prof = PROFILES[profile]
    names = [f.name for f in dataclasses.fields(FlowArchitecture) if f.name != "variant"]
    arch = {k: getattr(prof.flowplan, k) for k in names} | dict(flow_overrides or {})
    return init_planner_params(example, key=jax.random.key(0), flow_config=arch,
                               vae_config=prof.vae.vae_config())


def _compiled_plans(params: Any, scenes: Any, sampler: str, n: int, batch: int):
    """The two executables of one row and their arguments: `plan()` with the weights as
    arguments (what `plan_jit` does) and the same plan from `make_planner` (the weights
    constants of the executable)."""
    config = PlannerConfig(sampler=sampler, num_samples=n)
    key = jax.random.key(0)
    # Device arrays, as the docstring promises: random-weight params hold a few NumPy
    # leaves (the sigma-VAE's normalisation), which would be copied in on every call.
    params = jax.device_put(params)
    # The scene is put on the device once, as a caller's JAX arrays would be: copying a
    # NumPy scene in on every call measured ~0.1 ms at N = 16 that is not planning. What is
    # passed is the Observation, what a car has (a whole Scene would also hand over its
    # labels on every call, unread).
    scenes = observation_of(scenes)
    if batch == 1:
        scene = jax.device_put(jax.tree_util.tree_map(lambda x: x[0], scenes))
        fn = jax.jit(lambda p, s, k: plan(p, s, k, config).cost)
    else:
        scene = jax.device_put(jax.tree_util.tree_map(lambda x: x[:batch], scenes))
        fn = jax.jit(lambda p, s, k: plan_batch(p, s, k, config).cost)
    args = (params, scene, key)
    compiled = fn.lower(*args).compile()
    planner = make_planner(params, config, batched=batch > 1)
    baked = jax.jit(lambda s, k: planner(s, k).cost).lower(scene, key).compile()
    return (compiled, args), (baked, (scene, key))


ROUNDS = 5


def bench_group(
    entries: list[tuple[str, str | None, Any]],
    scenes: Any,
    n: int,
    batch: int,
    repeats: int,
    min_seconds: float = 0.0,
) -> list[dict]:
    """One row per `(sampler, models, params)` entry at (n, batch): median ms per call and
    FLOPs per call.

    Every entry's two executables (`median_ms`: weights as arguments;
    `median_ms_weights_compiled_in`: from `make_planner`) are timed in the same interleaved
    rounds, call block for call block, so all of them see the same machine state: on a
    shared host whose speed drifts over seconds, rows measured one after the other can
    differ by 2x for reasons unrelated to either sampler. `over_frenet_random` is a row's
    `median_ms` over random Frenet's from those rounds (None without a Frenet entry).

    Each executable gets at least `repeats` timed calls, and at least `min_seconds` of
    them (estimated from the slowest executable's first calls): 10 calls of a 1 ms plan
    are 10 ms of a host whose speed drifts over seconds, too short a window for a median.
    The row's `calls` field says how many.
    """
    plans = [_compiled_plans(params, scenes, sampler, n, batch) for sampler, _, params in entries]
    times: list[tuple[list[float], list[float]]] = [([], []) for _ in entries]
    rounds = max(1, min(repeats, ROUNDS))
    per_round = max(1, repeats // rounds)
    if min_seconds > 0:
        slowest = max(min(timings(c, *a, repeats=2, warmup=1)) for (c, a), _ in plans)
        per_round = max(per_round, math.ceil(min_seconds / rounds / max(slowest, 1e-6)))
    for _ in range(rounds):
        for ((compiled, args), (baked, baked_args)), (argument, compiled_in) in zip(
            plans, times, strict=True
        ):
            argument += timings(compiled, *args, repeats=per_round, warmup=1)
            compiled_in += timings(baked, *baked_args, repeats=per_round, warmup=1)
    rows = []
    for (sampler, models, _), ((compiled, _), _), (argument, compiled_in) in zip(
        entries, plans, times, strict=True
    ):
        seconds = statistics.median(argument)
        flops = xla_flops(compiled)
        rows.append({
            "models": models,
            "sampler": sampler,
            "n": n,
            "batch": batch,
            "median_ms": 1e3 * seconds,
            "ms_per_scene": 1e3 * seconds / batch,
            "median_ms_weights_compiled_in": 1e3 * statistics.median(compiled_in),
            "calls": len(argument),
            "gflop_per_call": flops / 1e9,
            "achieved_gflops": flops / 1e9 / seconds,
        })
    frenet = [r for r in rows if r["sampler"] == "frenet_random"]
    for row in rows:
        row["over_frenet_random"] = (row["median_ms"] / frenet[0]["median_ms"]) if frenet \
            else None
    return rows


def _model_sizes(params: Any) -> tuple[dict, dict]:
    flow = params.flowplan.flow_config
    vae = params.vae.config
    return (
        {"num_layers": flow.num_layers, "hidden": flow.hidden,
         "num_hidden_layers": flow.num_hidden_layers, "num_components": flow.num_components},
        {"decoder": vae.decoder, "hidden": vae.hidden, "conv_channels": list(vae.conv_channels)},
    )


def parse_curve_spec(spec: str) -> list[tuple[str, Path]]:
    """"NAME=MODELS_DIR,..." -> [(name, folder)]; every folder must exist."""
    out = []
    for item in spec.split(","):
        name, _, folder = item.partition("=")
        if not name or not folder:
            raise ValueError(f"--curve: expected NAME=MODELS_DIR, got {item!r}")
        if not Path(folder).is_dir():
            raise ValueError(f"--curve: model folder {folder} of {name!r} does not exist")
        out.append((name, Path(folder)))
    return out


def quality_latency_curve(
    spec: str, data: Path, ns: tuple[int, ...], num_scenes: int, repeats: int, seed: int = 0
) -> list[dict]:
    """Rows `{"model", "n", "ms", "cost", "ci95", "flow", "vae"}` for `spec` = "NAME=DIR,...".

    Every model plans the same seeded sample of validation scenes with the same key.
    """
    from experiments import evaluation as ev
    from experiments.evaluate import load_split
    from experiments.profiles import PAPER
    from flowplan_jax import stats

    models = parse_curve_spec(spec)
    dataset, scenes = load_split(data, PAPER, "val")
    scenes = ev.select_scenes(scenes, ev.split_meta(dataset, "val"), num_scenes, seed)[0]
    example = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), scenes)
    key = jax.random.key(seed + 1000)
    out = []
    for name, folder in models:
        params = load_planner_params(folder, samplers=("flowplan",))
        flow_sizes, vae_sizes = _model_sizes(params)
        for n in ns:
            config = PlannerConfig(sampler="flowplan", num_samples=n, include_fallbacks=False)
            per = ev.planner_per_scene(params, scenes, config, [key])
            fn = jax.jit(lambda p, s, k, c=config: plan(p, s, k, c).cost)
            ms = 1e3 * median_time(fn, params, example, key, repeats=repeats)
            row = {
                "model": name, "n": n, "ms": ms,
                "cost": float(np.mean(per["cost"])),
                "ci95": stats.paired_bootstrap_ci(per["cost"][0], seed=seed).tolist(),
                "flow": flow_sizes, "vae": vae_sizes,
            }
            out.append(row)
            print(f"curve {name:12s} n={n:5d} {ms:8.2f} ms  best-of-N cost {row['cost']:8.3f} "
                  f"[{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]", flush=True)
    return out


@main_guard
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, default=Path("outputs/bench/latency.json"))
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--data", type=Path, default=None, help="scenes for --checkpoint")
    parser.add_argument("--ns", type=str, default=",".join(map(str, NS)))
    parser.add_argument("--batches", type=str, default=",".join(map(str, BATCHES)))
    parser.add_argument("--samplers", type=str, default=",".join(SAMPLERS))
    parser.add_argument("--models", type=str, default=",".join(MODEL_PROFILES),
                        help="profiles whose model sizes the random weights take "
                             "(ignored with --checkpoint)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--min-seconds", type=float, default=0.5,
                        help="timed calls per executable and (N, batch): at least this many "
                             "seconds' worth, and at least --repeats")
    parser.add_argument("--curve", type=str, default=None,
                        help="NAME=MODELS_DIR,...: quality-latency curve (needs --data)")
    parser.add_argument("--curve-ns", type=str, default="16,64,1024")
    parser.add_argument("--curve-scenes", type=int, default=128)
    parser.add_argument("--flow-layers", type=int, default=None,
                        help="random-weight flows with this many DSF layers")
    parser.add_argument("--flow-hidden", type=int, default=None,
                        help="random-weight flows with this conditioner width")
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    flow_config = {}
    if args.flow_layers is not None:
        flow_config["num_layers"] = args.flow_layers
    if args.flow_hidden is not None:
        flow_config["hidden"] = args.flow_hidden
    ns = tuple(int(v) for v in args.ns.split(","))
    batches = tuple(int(v) for v in args.batches.split(","))
    samplers = tuple(args.samplers.split(","))

    scenes = synthetic_scenes(max(batches), seed=0)
    scenes = getattr(scenes, "scenes", scenes)
    example = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), scenes)
    if args.checkpoint is not None:
        if args.data is not None:
            from flowplan_jax.data.dataset import DatasetConfig, load_dataset

            test = load_dataset(args.data, DatasetConfig()).test
            scenes = getattr(test, "scenes", test)
            example = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), scenes)
        model_sets = {"trained": load_planner_params(args.checkpoint, example)}
    else:
        model_sets = {name: profile_params(example, name, flow_config)
                      for name in args.models.split(",")}

    matmul = measure_matmul_gflops()
    # Every sampler (and model size) of one (n, batch) is timed in the same interleaved
    # rounds (`bench_group`); the rows are listed sampler by sampler as before.
    entries = []
    for sampler in samplers:
        sets = model_sets if sampler in LATENT_SAMPLERS else {None: next(iter(model_sets.values()))}
        entries += [(sampler, models, params) for models, params in sets.items()]
    by_entry: dict[int, list[dict]] = {i: [] for i in range(len(entries))}
    for batch in batches:
        for n in ns:
            # Big batched configurations are slow on a CPU: fewer repeats there.
            reps = max(3, args.repeats // (4 if batch * n >= 32 * 1024 else 1))
            for i, row in enumerate(bench_group(entries, scenes, n, batch, reps,
                                                args.min_seconds)):
                by_entry[i].append(row)
                ratio = row["over_frenet_random"]
                print(
                    f"{row['sampler']:14s} {row['models'] or '':7s} n={n:5d} batch={batch:3d}  "
                    f"{row['median_ms']:9.2f} ms/call  "
                    f"({row['median_ms_weights_compiled_in']:7.2f} compiled-in)  "
                    f"{row['ms_per_scene']:8.2f} ms/scene  "
                    f"{row['gflop_per_call']:8.3f} GFLOP  "
                    f"{row['achieved_gflops']:7.2f} GFLOP/s"
                    + (f"  {ratio:5.2f}x Frenet" if ratio is not None else ""),
                    flush=True,
                )
    rows = [row for i in range(len(entries)) for row in by_entry[i]]
    curve = []
    if args.curve:
        if args.data is None:
            parser.error("--curve needs --data (validation scenes)")
        ns_curve = tuple(int(v) for v in args.curve_ns.split(","))
        curve = quality_latency_curve(args.curve, args.data, ns_curve, args.curve_scenes,
                                      args.repeats)
    payload = {
        "rows": rows,
        "quality_latency": curve,
        "matmul_gflops": matmul,
        "device": device_info(),
        "weights": "trained" if args.checkpoint else "random",
        "models": list(model_sets),
        "flow_config_overrides": flow_config,
        "flops_note": "XLA cost analysis counts each loop body once: a lower bound for scans",
        "config": dataclasses.asdict(PlannerConfig()) | {"samplers": samplers},
    }
    print(f"matmul: {matmul:.1f} GFLOP/s")
    write_json(args.json, payload)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
