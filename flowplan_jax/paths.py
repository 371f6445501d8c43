"""Where data is read from and where caches and outputs are written."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_ENV = "FLOWPLAN_DATA"
CACHE_ENV = "FLOWPLAN_CACHE"


def default_data_dir() -> Path:
    """The NGSIM CommonRoad folder: `$FLOWPLAN_DATA`, else `../shared/data/ngsim-commonroad`."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env).expanduser().resolve()
    return (REPO_ROOT / ".." / "shared" / "data" / "ngsim-commonroad").resolve()


def cache_dir() -> Path:
    """A writable cache folder: `$FLOWPLAN_CACHE`, else `~/.cache/flowplan-jax` (created)."""
    env = os.environ.get(CACHE_ENV)
    path = Path(env).expanduser() if env else Path.home() / ".cache" / "flowplan-jax"
    path.mkdir(parents=True, exist_ok=True)
    return path
