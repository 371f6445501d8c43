"""Shared test configuration.

Tests run on the CPU; the real-data folder comes from `$FLOWPLAN_DATA` (default
`../shared/data/ngsim-commonroad`). Tests that need it fail (not skip) when it is missing.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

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


def pytest_configure(config: pytest.Config) -> None:
    # Compiled XLA programs are cached on disk between runs (the first run compiles).
    import jax

    from flowplan_jax.paths import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
