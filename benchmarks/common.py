"""Shared benchmark helpers: wall-clock medians and this machine's float32 matmul rate.

Every benchmark reports its timings next to `measure_matmul_gflops()` measured in the same
run, so numbers from different (or differently loaded) machines can be compared.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp


def timings(fn: Callable[..., Any], *args: Any, repeats: int = 20, warmup: int = 2) -> list[float]:
    """Wall-clock seconds of `repeats` calls `fn(*args)` (outputs blocked on), after
    `warmup` calls (at least one: it absorbs compilation when `fn` is jitted)."""
    if repeats < 1:
        raise ValueError(f"timings: repeats must be >= 1, got {repeats}")
    for _ in range(max(warmup, 1)):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return times


def median_time(fn: Callable[..., Any], *args: Any, repeats: int = 20, warmup: int = 2) -> float:
    """Median wall-clock seconds of `fn(*args)` (outputs blocked on), after `warmup` calls.

    `fn` should already be jitted; the warm-up calls absorb compilation.
    """
    return statistics.median(timings(fn, *args, repeats=repeats, warmup=warmup))


def interleaved_medians(
    fns: dict[str, Callable[..., Any]], *args: Any, rounds: int = 6, repeats: int = 5
) -> dict[str, float]:
    """Median wall-clock seconds of each of `fns` (name -> jitted fn of `args`), measured in
    `rounds` interleaved rounds of `repeats` calls each: on a shared machine whose speed
    drifts over seconds, every function then sees the same slow and fast spells, so their
    ratios are comparable where back-to-back medians are not."""
    if rounds < 1 or repeats < 1:
        raise ValueError(f"interleaved_medians: rounds and repeats must be >= 1, got "
                         f"{rounds} and {repeats}")
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            times[name] += timings(fn, *args, repeats=repeats, warmup=1)
    return {name: statistics.median(t) for name, t in times.items()}


def load_average() -> float | None:
    """The 1-minute load average (None where the OS has none): timings on a machine
    shared with other jobs are only comparable at similar load."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def measure_matmul_gflops(size: int = 1024, repeats: int = 10) -> float:
    """float32 `(size, size) @ (size, size)` rate of the default device, GFLOP/s (median)."""
    key_a, key_b = jax.random.split(jax.random.key(0))
    a = jax.random.normal(key_a, (size, size), jnp.float32)
    b = jax.random.normal(key_b, (size, size), jnp.float32)
    matmul = jax.jit(jnp.matmul)
    seconds = median_time(matmul, a, b, repeats=repeats)
    return 2.0 * size**3 / seconds / 1e9


def device_info() -> dict[str, Any]:
    """A short description of where the benchmark ran."""
    dev = jax.devices()[0]
    return {
        "platform": dev.platform,
        "device": str(getattr(dev, "device_kind", dev)),
        "num_devices": jax.device_count(),
        "machine": platform.machine(),
        "jax": jax.__version__,
    }


def write_json(path: str | Path, payload: dict[str, Any]) -> None:
    """Write `payload` as indented JSON, creating the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")
