"""Pytrees of arrays on disk as `.npz`, keyed by their tree paths.

The one array format of the project, shared by the saved models (`vae.save_vae` /
`load_vae`, `flow.save_flow_model` / `load_flow_model`) and the trainers' epoch
checkpoints (`train.checkpointing`): a file is read back into a template of the expected
structure and shapes, so a missing or reshaped array is an error naming the file and the
key. Models are read as float32; checkpoints exactly (`load_tree(..., exact=True)`: the
template's dtypes, bit for bit, so integer step counters and PRNG key data survive).

Writes are atomic (`paths.atomic_write_bytes`: unique temporary file + `os.replace`), so
an interrupted save leaves the previous file or none, never a truncated one. Every failure
to read a model file (missing, truncated, not an npz, a missing / mis-shaped array, a
non-finite weight, an unreadable JSON config) is a `ModelFileError` naming the file and
what to do.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.paths import atomic_write_bytes

__all__ = ["RETRAIN_HINT", "ModelFileError", "load_json", "load_tree", "save_tree"]

RETRAIN_HINT = (
    "retrain it: delete the model folder and rerun the command that wrote it "
    "(`python -m experiments.run --out RUN` retrains the missing models of a run; "
    "`python -m flowplan_jax.train.vae|flow --out DIR` a single one)"
)


class ModelFileError(ValueError):
    """A model file is missing, truncated or does not match the model it should hold.

    The message names the file, what is wrong with it and how to get a good one.
    """

    def __init__(self, path: str | Path, what: str, hint: str = RETRAIN_HINT):
        self.path = Path(path)
        super().__init__(f"{path}: {what}; {hint}")


def save_tree(tree: Any, path: str | Path) -> None:
    """Write every leaf of `tree` to the `.npz` file `path` (atomically)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    buf = io.BytesIO()
    np.savez(buf, **{jax.tree_util.keystr(p): np.asarray(v) for p, v in flat})
    atomic_write_bytes(path, buf.getvalue())


def load_tree(path: str | Path, template: Any, who: str, *, exact: bool = False,
              hint: str = RETRAIN_HINT) -> Any:
    """Read `path` into the structure of `template` (arrays or ShapeDtypeStructs).

    Default (models): every array comes back as a float32 jax array and a non-finite one is
    an error. `exact=True` (training checkpoints): every array must have the template
    leaf's dtype and comes back as stored, a host numpy array (integer leaves such as step
    counters and PRNG key data round-trip bit for bit); non-finite values are kept (the
    state as it was saved).

    Raises ModelFileError("{path}: {who}: ...; {hint}") for a missing, truncated or
    unreadable file and for a missing, mis-shaped (or with `exact`, mis-typed) or
    non-finite array.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, f"{who}: no such model file", hint)
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    vals = []
    try:
        with open(path, "rb") as f, np.load(f) as data:  # a bad file leaks no handle
            for p, v in flat:
                k = jax.tree_util.keystr(p)
                if k not in data.files:
                    raise ModelFileError(path, f"{who}: lacks array {k} (shape {np.shape(v)})",
                                         hint)
                arr = data[k]
                if arr.shape != np.shape(v):
                    raise ModelFileError(
                        path, f"{who}: array {k} has shape {arr.shape}, expected {np.shape(v)}"
                        " (written by a model of another size?)", hint
                    )
                if exact:
                    want = np.dtype(v.dtype if hasattr(v, "dtype") else np.asarray(v).dtype)
                    if arr.dtype != want:
                        raise ModelFileError(
                            path, f"{who}: array {k} has dtype {arr.dtype}, expected {want}",
                            hint)
                    vals.append(arr)
                    continue
                if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
                    raise ModelFileError(path, f"{who}: array {k} holds NaN or inf", hint)
                vals.append(jnp.asarray(arr, jnp.float32))
    except ModelFileError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, KeyError) as err:
        raise ModelFileError(
            path, f"{who}: cannot be read, truncated or not an .npz ({type(err).__name__}: "
            f"{err})", hint
        ) from err
    return jax.tree_util.tree_unflatten(treedef, vals)


def load_json(path: str | Path, who: str, *, hint: str = RETRAIN_HINT) -> Any:
    """`json.loads` of a model's config file (or a checkpoint's meta); ModelFileError when
    missing or unreadable."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelFileError(path, f"{who}: no such model file", hint) from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ModelFileError(path, f"{who}: cannot be read, truncated or not JSON ({err})",
                             hint) from err
