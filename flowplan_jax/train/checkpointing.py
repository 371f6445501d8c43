"""Epoch checkpoints of the trainers, in the format of the exported models.

One format for every array file of the project (`models.arrays`): a pytree as an `.npz`
keyed by tree path, read back into a template of the expected structure, plus JSON. A run
folder's checkpoints are

    RUN/checkpoints/<step>/state.npz   the whole `TrainState` (`save_tree`)
    RUN/checkpoints/<step>/meta.json   the run description of `fit` and the epoch

with `<step>` the number of completed epochs. Each step folder is written into a hidden
temporary sibling and renamed into place (`paths.atomic_replace_dir`), so a step folder is
complete or absent; a temporary folder left by an interruption (`.<step>.tmp-*`) is not a
step and is ignored by `steps` / `latest_step`. `save` keeps the last `keep` steps.

The state is read back exactly (`load_tree(..., exact=True)`): every array must have the
template's shape and dtype, so float leaves and integer leaves (step counters, the
optimizer's count, PRNG key data) round-trip bit for bit. Typed PRNG keys
(`jax.random.key`) are stored as their `key_data` and rewrapped with the template's
implementation. A checkpoint that is missing a file, truncated or does not fit the state
(another model size) raises `ModelFileError` naming the file, "cannot resume from this
checkpoint" and how to start over.

Several processes: only the primary one calls `save` (`fit` does the gating and the
barriers); every process calls `read_meta` / `load_state` on resume, so the run folder must
be on a filesystem they all share.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.models.arrays import ModelFileError, load_json, load_tree, save_tree
from flowplan_jax.paths import atomic_replace_dir, atomic_write_json

__all__ = [
    "META_FILE",
    "STATE_FILE",
    "latest_step",
    "load_state",
    "read_meta",
    "save",
    "step_dir",
    "steps",
]

STATE_FILE = "state.npz"
META_FILE = "meta.json"
RESUME_WHO = "fit: cannot resume from this checkpoint"


def _hint(root: Path) -> str:
    return f"start over: resume=False (--no-resume) or delete {root}"


def step_dir(root: str | Path, step: int) -> Path:
    """The folder of checkpoint `step` under `root` (RUN/checkpoints)."""
    return Path(root) / str(int(step))


def steps(root: str | Path) -> list[int]:
    """The complete steps under `root`, ascending ([] when there is none): folders named by
    a number only, so temporary folders of an interrupted save are not listed."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir()
                  if p.is_dir() and p.name.isascii() and p.name.isdigit())


def latest_step(root: str | Path) -> int | None:
    """The newest complete step under `root`, None if none."""
    found = steps(root)
    return found[-1] if found else None


def _is_key(x: Any) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_host(x: Any) -> np.ndarray:
    """A leaf as a host array: key data for a typed key; the local copy of a replicated
    array that spans other processes' devices."""
    if _is_key(x):
        x = jax.random.key_data(x)
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if not x.is_fully_replicated:
            raise ValueError("checkpointing.save: the state must be replicated, got an array "
                             f"of shape {x.shape} sharded as {x.sharding}")
        x = x.addressable_data(0)
    return np.asarray(jax.device_get(x))


def save(root: str | Path, step: int, state: Any, meta: dict[str, Any], *,
         keep: int) -> Path:
    """Write checkpoint `step` (`state.npz` + `meta.json`) atomically, then delete all but
    the newest `keep` steps. Returns the step folder. Call it from one process only."""
    if keep < 1:
        raise ValueError(f"checkpointing.save: keep must be >= 1, got {keep}")
    root = Path(root)
    host = jax.tree.map(_to_host, state)

    def write(tmp: Path) -> None:
        save_tree(host, tmp / STATE_FILE)
        atomic_write_json(tmp / META_FILE, meta)

    folder = atomic_replace_dir(write, step_dir(root, step))
    for old in steps(root)[:-keep]:
        shutil.rmtree(step_dir(root, old), ignore_errors=True)
    return folder


def _check_folder(root: Path, step: int) -> Path:
    folder = step_dir(root, step)
    if not (folder / STATE_FILE).exists() and (folder / "state").is_dir():
        raise ModelFileError(folder, f"{RESUME_WHO}: an orbax checkpoint of an earlier "
                             "version, which this version does not read", _hint(root))
    return folder


def read_meta(root: str | Path, step: int) -> dict[str, Any]:
    """The `meta.json` of checkpoint `step` (ModelFileError when missing or unreadable)."""
    root = Path(root)
    folder = _check_folder(root, step)
    meta = load_json(folder / META_FILE, RESUME_WHO, hint=_hint(root))
    if not isinstance(meta, dict) or "epoch" not in meta:
        raise ModelFileError(folder / META_FILE, f"{RESUME_WHO}: no epoch recorded",
                             _hint(root))
    return meta


def load_state(root: str | Path, step: int, template: Any) -> Any:
    """The state of checkpoint `step`, in the structure of `template` (the run's initial
    state): host numpy arrays of the template's shapes and dtypes, typed PRNG keys as typed
    keys. ModelFileError naming the file when it is missing, truncated or does not fit."""
    root = Path(root)
    folder = _check_folder(root, step)
    host_template = jax.tree.map(
        lambda x: jax.eval_shape(jax.random.key_data, x) if _is_key(x) else x, template)
    loaded = load_tree(folder / STATE_FILE, host_template, RESUME_WHO, exact=True,
                       hint=_hint(root))
    return jax.tree.map(
        lambda t, a: jax.random.wrap_key_data(a, impl=jax.random.key_impl(t)) if _is_key(t)
        else a, template, loaded)
