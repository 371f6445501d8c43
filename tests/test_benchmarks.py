"""Benchmark helpers that decide what is compared (not timings: those live in benchmarks/)."""

from __future__ import annotations

import pytest

from benchmarks.latency import xla_flops
from benchmarks.samples_per_budget import (
    NS,
    config_for,
    efficiency_ratio,
    grid_config_for,
    samples_of,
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
