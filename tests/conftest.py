"""Shared test configuration.

Tests run on the CPU; the real-data folder comes from `$FLOWPLAN_DATA` (default
`../shared/data/ngsim-commonroad`). Tests that need it fail (not skip) when it is missing.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite is mostly XLA compilation of programs that then run for milliseconds: LLVM at
# -O0 compiles them 20-30 % faster (measured on the planner, training and closed-loop
# tests). Float semantics do not change (XLA:CPU does not enable fast-math either way);
# benchmarks never run under it. XLA:CPU's MLIR fusion emitters compile the planner
# 1.4-1.8x slower than the classic elemental emitters (`python -m benchmarks.compile_time`,
# one repeat at -O0 on a loaded 2-core host: frenet_random 9.5 -> 6.9 s, flowplan 5.9 ->
# 3.3 s; the quick profile's run took 804 s without, beside a compile benchmark, 340 s
# with), so the tests use the classic ones. An XLA_FLAGS that sets either itself wins.
for _flag, _value in (("xla_backend_optimization_level", "0"),
                      ("xla_cpu_use_fusion_emitters", "false")):
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + f" --{_flag}={_value}").strip()

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from flowplan_jax.paths import default_data_dir  # noqa: E402


@pytest.fixture(scope="session")
def data_dir() -> Path:
    path = default_data_dir()
    if not path.is_dir() or not any(path.glob("*.xml")):
        pytest.fail(
            f"NGSIM CommonRoad data not found at {path}: set FLOWPLAN_DATA to the folder "
            "holding the USA_*.xml files (default ../shared/data/ngsim-commonroad)."
        )
    return path


JAX_CACHE_ENV = "FLOWPLAN_TEST_JAX_CACHE"


def pytest_configure(config: pytest.Config) -> None:
    # The persistent XLA compilation cache is opt-in (`FLOWPLAN_TEST_JAX_CACHE=1`): a CI run
    # starts cold, so it only pays the writes there, and jaxlib 0.10.2 once segfaulted in
    # `executable.serialize()` while writing an entry, which took an xdist worker down.
    if os.environ.get(JAX_CACHE_ENV, "") not in ("1", "true", "yes"):
        return
    import jax

    from flowplan_jax.paths import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    # `-n auto` (pyproject addopts): one worker per core, at most 4. The tests are mostly
    # XLA compilation, which is single-threaded: on a 2-core machine, cold caches, the
    # suite took 1450 s on two workers against about 1850 s on one (1038 s with -O0
    # above). The cap of 4 is a guess, not a measurement: each worker builds its own
    # fixtures (datasets, the quick profile's run) and holds several GB.
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, 4))


# Longest-first scheduling: xdist hands out whole files (`--dist loadfile`) in collection
# order (`--no-loadscope-reorder` in pyproject: its default order, most tests first, left
# the quick profile's ~8-minute file to start last and run alone at the end). These files
# hold the longest fixtures and tests (`--durations` of a clean-clone `.ci/run`), so they
# start first and the short files fill the other worker around them.
SLOW_FILES_FIRST = (
    "test_experiments.py", "test_provenance.py", "test_evaluation_fallbacks.py",
    "test_samplers_learned_offset.py", "test_train_vae.py", "test_evaluation_partition.py",
    "test_flow_sweep.py", "test_vae_coverage.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: rest keep order
