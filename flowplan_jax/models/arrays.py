"""Pytrees of arrays on disk as `.npz`, keyed by their tree paths.

Shared by the saved models (`vae.save_vae` / `load_vae`, `flow.save_flow_model` /
`load_flow_model`): a file is read back into a template of the expected structure and
shapes, so a missing or reshaped array is an error naming the file and the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def save_tree(tree: Any, path: str | Path) -> None:
    """Write every leaf of `tree` to the `.npz` file `path`."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    np.savez(path, **{jax.tree_util.keystr(p): np.asarray(v) for p, v in flat})


def load_tree(path: str | Path, template: Any, who: str) -> Any:
    """Read `path` into the structure of `template` (arrays or ShapeDtypeStructs), float32.

    Raises ValueError("{who}: {path} lacks {key} with shape ...") for a missing or
    mis-shaped array.
    """
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    with np.load(path) as data:
        vals = []
        for p, v in flat:
            k = jax.tree_util.keystr(p)
            if k not in data or data[k].shape != np.shape(v):
                raise ValueError(f"{who}: {path} lacks {k} with shape {np.shape(v)}")
            vals.append(jnp.asarray(data[k], jnp.float32))
    return jax.tree_util.tree_unflatten(treedef, vals)
