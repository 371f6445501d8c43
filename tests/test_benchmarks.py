"""Benchmark helpers that decide what is compared (not timings: those live in benchmarks/)."""

from __future__ import annotations

import jax
import pytest

from benchmarks.common import interleaved_medians
from benchmarks.latency import parse_curve_spec, xla_flops
from benchmarks.samples_per_budget import (
    NS,
    WALL_CLOCK_BUDGETS_MS,
    best_within_budget,
    config_for,
    efficiency_ratio,
    grid_config_for,
    samples_of,
    wall_clock_table,
)


@pytest.mark.parametrize("n", NS)
def test_frenet_grid_for_a_budget_fits_it_and_keeps_the_lane(n):
    cfg = grid_config_for(n)
    assert 1 <= cfg.grid_size <= n
    assert 0.0 in cfg.lateral_offsets  # keep-lane is always on the grid
    assert samples_of(config_for("frenet_grid", n)) == cfg.grid_size
    if n >= 64:
        assert cfg.grid_size >= n // 2  # a user would use most of the budget
        assert len(cfg.durations) >= 2 and len(cfg.lateral_offsets) >= 3


def test_efficiency_ratio_is_the_smallest_matching_frenet_budget():
    rows = [
        {"sampler": "frenet_random", "n": 16, "cost": 5.0},
        {"sampler": "frenet_random", "n": 64, "cost": 2.0},
        {"sampler": "frenet_random", "n": 256, "cost": 1.0},
    ]
    assert efficiency_ratio(rows, "frenet_random", 2.5) == 4.0
    assert efficiency_ratio(rows, "frenet_random", 0.5) is None


def test_xla_flops_reads_the_cost_analysis():
    import jax
    import jax.numpy as jnp

    a = jnp.ones((64, 64))
    compiled = jax.jit(jnp.matmul).lower(a, a).compile()
    flops = xla_flops(compiled)
    assert flops == pytest.approx(2 * 64**3, rel=0.1)


def _timed_rows():
    # latency grows with N, with one noisy inversion (64 measured faster than 32)
    lat = {"flowplan": {16: 0.8, 32: 3.0, 64: 2.5, 1024: 9.5},
           "frenet_grid": {16: 1.5, 64: 4.0}}
    return [{"sampler": s, "n": n, "latency_ms": ms, "cost": 100.0 / n,
             "ci95": [90.0 / n, 110.0 / n]} for s, d in lat.items() for n, ms in d.items()]


def test_best_within_budget_is_the_largest_n_that_fits():
    rows = _timed_rows()
    assert best_within_budget(rows, "flowplan", 1.0)["n"] == 16
    assert best_within_budget(rows, "flowplan", 2.0)["n"] == 16
    assert best_within_budget(rows, "flowplan", 3.0)["n"] == 64  # largest fitting, not first
    assert best_within_budget(rows, "flowplan", 10.0)["n"] == 1024
    assert best_within_budget(rows, "frenet_grid", 1.0) is None


def test_wall_clock_table_layout():
    table = wall_clock_table(_timed_rows(), ("flowplan", "frenet_grid"), WALL_CLOCK_BUDGETS_MS)
    assert table["budget_ms"] == [1.0, 2.0, 5.0, 10.0]
    fp, grid = table["flowplan"], table["frenet_grid"]
    assert fp["n"] == [16, 16, 64, 1024]
    assert fp["cost"] == [100 / 16, 100 / 16, 100 / 64, 100 / 1024]
    assert fp["ci95"][3] == [90 / 1024, 110 / 1024]
    assert grid["n"] == [None, 16, 64, 64] and grid["cost"][0] is None
    assert grid["ci95"][0] is None


def test_curve_spec_names_models_and_rejects_bad_entries(tmp_path):
    (tmp_path / "a").mkdir()
    assert parse_curve_spec(f"small={tmp_path / 'a'}") == [("small", tmp_path / "a")]
    with pytest.raises(ValueError, match="NAME=MODELS_DIR"):
        parse_curve_spec(str(tmp_path / "a"))
    with pytest.raises(ValueError, match="does not exist"):
        parse_curve_spec(f"x={tmp_path / 'missing'}")


def test_latency_random_weights_take_each_profiles_model_sizes():
    """The latency rows labelled "fast" / "paper" are planned with those profiles' model
    sizes, read off the built models (not off the profile objects again)."""
    from benchmarks.latency import profile_params
    from experiments.profiles import FAST

    fast, paper = profile_params(None, "fast"), profile_params(None, "paper")
    assert fast.flowplan.flow_config.hidden == 64 and paper.flowplan.flow_config.hidden == 256
    assert fast.flowplan.flow_config.num_components == 4
    assert paper.flowplan.flow_config.num_components == 8
    assert fast.vae.config.decoder == "split" and paper.vae.config.decoder == "tiled"
    assert fast.vae.config.decoder == FAST.vae.decoder
    # The flow's conditioner weights have the profile's width.
    widths = {leaf.shape[-1] for leaf in jax.tree_util.tree_leaves(fast.flowplan.flow_params)
              if getattr(leaf, "ndim", 0) == 2}
    assert 64 in widths and 256 not in widths
    # The horizon and history follow the observation, not the profile.
    assert fast.vae.config.horizon == paper.vae.config.horizon
    with pytest.raises(ValueError, match="--models: unknown profile 'huge'"):
        profile_params(None, "huge")


def test_interleaved_medians_time_every_function_in_rounds():
    import time

    calls: list[str] = []

    def sleeper(name: str, seconds: float):
        def fn(x):
            calls.append(name)
            time.sleep(seconds)
            return x
        return fn

    got = interleaved_medians({"short": sleeper("short", 0.001), "long": sleeper("long", 0.02)},
                              jax.numpy.zeros(()), rounds=3, repeats=2)
    assert set(got) == {"short", "long"}
    assert 0.001 <= got["short"] < got["long"] and got["long"] >= 0.02
    # Interleaved: each round runs both (1 warm-up + 2 timed calls), short first.
    assert calls == (["short"] * 3 + ["long"] * 3) * 3
    with pytest.raises(ValueError, match="rounds"):
        interleaved_medians({"short": sleeper("short", 0.0)}, 0, rounds=0)


def test_latency_main_writes_every_sampler_row_timed_in_the_same_rounds(tmp_path):
    """`python -m benchmarks.latency` end to end at its smallest (N = 1, batch 1, one
    repeat, 50 ms of calls): the documented row layout, a row per sampler, the Frenet
    ratio, and enough calls for `--min-seconds` however few `--repeats` asked for."""
    import json
    import math

    from benchmarks.latency import main

    out = tmp_path / "latency.json"
    assert main(["--json", str(out), "--ns", "1", "--batches", "1", "--models", "fast",
                 "--repeats", "1", "--min-seconds", "0.05"]) == 0
    payload = json.loads(out.read_text())
    rows = {(r["sampler"], r["models"]): r for r in payload["rows"]}
    assert set(rows) == {("flowplan", "fast"), ("frenet_random", None)}
    calls = {r["calls"] for r in rows.values()}
    assert len(calls) == 1 and calls.pop() > 1  # the same rounds for every row
    slowest = max(r["median_ms"] for r in rows.values()) / 1e3
    assert rows[("flowplan", "fast")]["calls"] * slowest > 0.25 * 0.05
    for row in rows.values():
        assert row["n"] == 1 and row["batch"] == 1
        for key in ("median_ms", "ms_per_scene", "median_ms_weights_compiled_in"):
            assert math.isfinite(row[key]) and row[key] > 0, key
    frenet, flow = rows[("frenet_random", None)], rows[("flowplan", "fast")]
    assert frenet["over_frenet_random"] == 1.0
    assert flow["over_frenet_random"] == pytest.approx(flow["median_ms"] / frenet["median_ms"])
    assert payload["matmul_gflops"] > 0 and payload["weights"] == "random"


def test_cost_benchmark_variants_trace_with_their_flag_off_and_restore_it():
    import jax.numpy as jnp

    from benchmarks.costs import dense_obstacle, ungrouped_lanes
    from flowplan_jax import costs

    def seen(x):  # the flags as jit sees them while tracing
        return x + jnp.float32(costs._GROUPED_LANES) + 2 * jnp.float32(costs._PRUNE_OBSTACLE_ROWS)

    assert float(ungrouped_lanes(seen)(jnp.float32(0))) == 2.0
    assert float(dense_obstacle(seen)(jnp.float32(0))) == 1.0
    assert costs._GROUPED_LANES and costs._PRUNE_OBSTACLE_ROWS


def test_compile_time_summary_takes_medians_and_ratios_to_the_first_flag_set():
    from benchmarks.compile_time import summarise

    def rec(c, call=1.0):
        return {"s": {"lower_s": 1.0, "compile_s": c, "call_ms": call, "first_call_ms": 9.0}}

    rows = summarise({"A": [rec(4.0), rec(10.0), rec(6.0)], "B": [rec(3.0), rec(2.0, 5.0),
                                                                   rec(1.0, 3.0)]})
    a, b = rows
    assert (a["xla_flags"], a["compile_s"], a["compile_over_first"]) == ("A", 6.0, 1.0)
    assert (b["compile_s"], b["call_ms"], b["compile_over_first"]) == (2.0, 3.0, 0.333)
    assert a["repeats"] == b["repeats"] == 3


def test_compile_time_names_the_flags_of_a_failing_child():
    from benchmarks.compile_time import run_child

    with pytest.raises(RuntimeError, match="--xla_no_such_flag"):
        run_child("--xla_no_such_flag=1", ["frenet_random"], 4)
