"""Where data is read from and where caches and outputs are written, and how: every
cache, model and result file is written atomically (unique temporary name + `os.replace`),
so an interrupted or concurrent write never leaves a partial file."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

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


# --------------------------------------------------------------------------- atomic writes


def _temp_name(path: Path) -> Path:
    """A sibling of `path` no other process or thread uses (pid + random suffix)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:12]}")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` through a unique temporary file in the same folder and an
    atomic `os.replace`: a reader sees the old file or the new one, never a part of it, and
    two writers of the same path never interleave (the last rename wins). Returns `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any, *, indent: int | None = 1) -> Path:
    """`atomic_write_text` of `json.dumps(obj)` (plus a final newline)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def atomic_replace_dir(write: Callable[[Path], Any], directory: str | Path) -> Path:
    """Build a folder atomically: `write(tmp)` fills a fresh sibling folder, which then
    takes the place of `directory` by renames.

    An interruption inside `write` leaves `directory` as it was (plus a hidden `.NAME.tmp-*`
    folder); one between the two renames leaves it missing (never half-written), which the
    loaders report as a missing model. Returns `directory`.
    """
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(directory)
    old = directory.with_name(tmp.name.replace(".tmp-", ".old-", 1))
    try:
        tmp.mkdir()
        write(tmp)
        if directory.exists():
            os.replace(directory, old)
        os.replace(tmp, directory)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
    return directory
