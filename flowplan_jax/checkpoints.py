"""Planner parameters on disk: the layout of a trained run and how to load or initialise it.

A run folder (written by `python -m experiments.run`) holds one sub-folder per model:

    RUN/vae/model/        sigma-VAE       (`models.vae.save_vae`)
    RUN/flowplan/model/   FlowPlan flow   (`models.flow.save_flow_model`)
    RUN/naf/model/        NAF flow over the controls
    RUN/il/model/         imitation-learning flow

(`RUN/NAME/` itself is the trainer's run folder: orbax checkpoints and metrics.jsonl.)

`load_planner_params(RUN, example_scene)` reads whichever of them exist into a
`samplers.learned.SamplerParams`; a sampler whose model is missing fails in `plan()` with a
message naming the missing field.

Writes are atomic: the trainers write each `model/` folder into a temporary sibling and
rename it into place (`save_model_dir`), the arrays themselves go through a temporary file
and `os.replace` (`models.arrays.save_tree`), and orbax writes every epoch checkpoint into a
`<step>.orbax-checkpoint-tmp-*` folder that it renames when the step is complete (a folder
left behind by an interruption is ignored on resume). A model folder that is missing,
truncated or does not fit raises `ModelFileError` (a `ValueError`) naming the file and the
command that retrains it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from flowplan_jax.models import flow as flow_lib
from flowplan_jax.models import vae as vae_lib
from flowplan_jax.models.arrays import RETRAIN_HINT, ModelFileError
from flowplan_jax.paths import atomic_replace_dir
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.types import Scene

__all__ = [
    "MODEL_DIRS",
    "ModelFileError",
    "init_planner_params",
    "load_model",
    "load_planner_params",
    "model_dir",
    "save_model_dir",
    "saved_models",
]

MODEL_DIRS = {"vae": "vae", "flowplan": "flowplan", "naf": "naf", "il": "il"}


def model_dir(run_dir: str | Path, name: str) -> Path:
    """Where model `name` (a key of `MODEL_DIRS`) of a run lives."""
    if name not in MODEL_DIRS:
        raise ValueError(f"model_dir: unknown model {name!r}, expected one of {tuple(MODEL_DIRS)}")
    return Path(run_dir) / MODEL_DIRS[name] / "model"


def saved_models(run_dir: str | Path) -> list[str]:
    """Names of the models present in a run folder."""
    marker = {"vae": "vae_config.json"}
    return [
        n
        for n in MODEL_DIRS
        if (model_dir(run_dir, n) / marker.get(n, "flow_config.json")).is_file()
    ]


def load_planner_params(run_dir: str | Path, example_scene: Scene) -> SamplerParams:
    """Load every model saved in `run_dir`; `example_scene` (unbatched) fixes encoder shapes.

    Raises ValueError when the folder does not exist or holds no model at all.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"load_planner_params: checkpoint folder {run_dir} does not exist")
    present = saved_models(run_dir)
    if not present:
        raise ValueError(
            f"load_planner_params: {run_dir} holds none of {tuple(MODEL_DIRS)} "
            "(train with `python -m experiments.run --out DIR`)"
        )
    kwargs = {}
    for name in present:
        path = model_dir(run_dir, name)
        kwargs[name] = load_model(path, None if name == "vae" else example_scene)
    return SamplerParams(**kwargs)


def save_model_dir(save: Callable[[Path], Any], directory: str | Path) -> Path:
    """Write a model folder atomically: `save(tmp)` (e.g. `lambda d: save_vae(model, d)`)
    fills a temporary sibling that then replaces `directory` (`paths.atomic_replace_dir`)."""
    return atomic_replace_dir(save, directory)


def load_model(directory: str | Path, example_scene: Scene | None = None) -> Any:
    """`load_vae(directory)` (`example_scene` None) or `load_flow_model(directory,
    example_scene)`, every failure as a `ModelFileError` naming the folder's file."""
    directory = Path(directory)
    vae = example_scene is None
    cfg = directory / ("vae_config.json" if vae else "flow_config.json")
    who = "load_vae" if vae else "load_flow_model"
    try:
        if vae:
            return vae_lib.load_vae(directory)
        return flow_lib.load_flow_model(directory, example_scene)
    except ModelFileError:
        raise
    except FileNotFoundError as err:
        raise ModelFileError(err.filename or cfg, f"{who}: no such model file") from err
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        # A truncated / foreign JSON config (JSONDecodeError, unknown or missing fields)
        # or a missing file reported by the model's own loader.
        text = " ".join(str(err).split())
        where = cfg if str(directory) not in text else directory
        raise ModelFileError(
            where, f"{who}: does not hold a readable model ({type(err).__name__}: {text})",
            RETRAIN_HINT,
        ) from err


def init_planner_params(
    example_scene: Scene,
    *,
    key: jax.Array,
    latent_dim: int = 5,
    flow_config: dict | None = None,
) -> SamplerParams:
    """Randomly initialised weights of every sampler (for latency benchmarks and tests).

    A random network costs the same FLOPs as a trained one. The VAE gets identity
    normalisation statistics; `flow_config` overrides `train.flow.FlowTrainConfig` fields.
    """
    from flowplan_jax.train.flow import FlowTrainConfig, build_model, flow_dim, init_params

    k_vae, k_fp, k_naf, k_il = jax.random.split(key, 4)
    horizon = example_scene.expert_controls.shape[-2]
    norm = vae_lib.Normalizer(
        x_mean=np.zeros(2, np.float32),
        x_std=np.ones(2, np.float32),
        c_mean=np.zeros(3, np.float32),
        c_std=np.ones(3, np.float32),
    )
    vae = vae_lib.init_vae(vae_lib.VAEConfig(latent_dim=latent_dim), norm, key=k_vae)
    models = {}
    for variant, k in (("flowplan", k_fp), ("naf", k_naf), ("il", k_il)):
        cfg = FlowTrainConfig(variant=variant, **(flow_config or {}))
        dim = flow_dim(variant, vae, horizon)
        models[variant] = build_model(init_params(cfg, dim, example_scene, key=k), cfg, dim)
    return SamplerParams(vae=vae, **models)
