"""Planner parameters on disk: the layout of a trained run and how to load or initialise it.

A run folder (written by `python -m experiments.run`) holds one sub-folder per model:

    RUN/vae/model/        sigma-VAE       (`models.vae.save_vae`)
    RUN/flowplan/model/   FlowPlan flow   (`models.flow.save_flow_model`)
    RUN/naf/model/        NAF flow over the controls
    RUN/il/model/         imitation-learning flow

(`RUN/NAME/` itself is the trainer's run folder: `checkpoints/<epoch>/` and metrics.jsonl.)
Models and epoch checkpoints have one format (`models.arrays`): a pytree as an `.npz` keyed
by tree path plus JSON, `model/*_arrays.npz` + `*_config.json` here and
`checkpoints/<epoch>/state.npz` + `meta.json` for the trainers (`train.checkpointing`).

`load_planner_params(RUN)` reads the models of the samplers it is asked for (default
"flowplan": the sigma-VAE and the FlowPlan flow) into a `samplers.learned.SamplerParams`,
with no example scene: every flow model stores the observation sizes its encoder was built
for (`models.inputs.ObservationSizes`, in `flow_config.json`), and the parameter templates
the arrays are read into come from `jax.eval_shape`. Only the named samplers' models are
read; one that is missing is a `ModelFileError` naming the file.

Writes are atomic: the trainers write each `model/` folder into a temporary sibling and
rename it into place (`save_model_dir`), the arrays themselves go through a temporary file
and `os.replace` (`models.arrays.save_tree`), and every epoch checkpoint is written into a
hidden temporary sibling of its `<step>/` folder and renamed when complete (a folder left
behind by an interruption is ignored on resume). A model folder that is missing,
truncated or does not fit raises `ModelFileError` (a `ValueError`) naming the file and the
command that retrains it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from flowplan_jax.models import flow as flow_lib
from flowplan_jax.models import vae as vae_lib
from flowplan_jax.models.arrays import RETRAIN_HINT, ModelFileError
from flowplan_jax.models.flow_setup import FlowArchitecture, build_model, flow_dim, init_params
from flowplan_jax.models.inputs import ObservationSizes
from flowplan_jax.paths import atomic_replace_dir
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.types import Observation, Scene

__all__ = [
    "MODEL_DIRS",
    "SAMPLER_MODELS",
    "ModelFileError",
    "flow_model_folder",
    "init_planner_params",
    "load_flow_checkpoint",
    "load_model",
    "load_planner_params",
    "load_vae_checkpoint",
    "model_dir",
    "save_model_dir",
    "saved_models",
    "vae_model_folder",
]

MODEL_DIRS = {"vae": "vae", "flowplan": "flowplan", "naf": "naf", "il": "il"}
# The models each sampler reads (the Frenet samplers and the fallbacks read none).
SAMPLER_MODELS = {
    "flowplan": ("vae", "flowplan"),
    "vae": ("vae",),
    "naf": ("naf",),
    "il": ("vae", "il"),
    "frenet_grid": (),
    "frenet_random": (),
    "fallback": (),
}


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


def load_planner_params(
    run_dir: str | Path,
    samplers: Sequence[str] | str | Scene | Observation | None = ("flowplan",),
    *,
    example_scene: Scene | Observation | None = None,
) -> SamplerParams:
    """The trained weights of `samplers` from a run folder, for `planner.plan`.

    Args:
      run_dir: the run's model folder (`RUN/{vae,flowplan,naf,il}/model`).
      samplers: sampler names (`SAMPLER_MODELS`; one name or a sequence); only their
        models are read. None or "all": every model present. (For old call sites a Scene
        or Observation here means `example_scene=` it and "all".)
      example_scene: only for model folders written before the input sizes were stored
        with the model: one unbatched scene that fixes the encoder's input shapes.

    Returns:
      `SamplerParams` with the named samplers' models (other fields None).

    Raises:
      ValueError when the folder does not exist, holds no model, or a name is unknown;
      `ModelFileError` (a ValueError) naming the file when a needed model is missing or bad.
    """
    if isinstance(samplers, (Scene, Observation)):
        example_scene, samplers = samplers, None
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"load_planner_params: checkpoint folder {run_dir} does not exist")
    present = saved_models(run_dir)
    if samplers is None or samplers == "all":
        if not present:
            raise ValueError(
                f"load_planner_params: {run_dir} holds none of {tuple(MODEL_DIRS)} "
                "(train with `python -m experiments.run --out DIR`)"
            )
        names = present
    else:
        samplers = (samplers,) if isinstance(samplers, str) else tuple(samplers)
        unknown = [s for s in samplers if s not in SAMPLER_MODELS]
        if unknown:
            raise ValueError(
                f"load_planner_params: unknown samplers {unknown}, expected some of "
                f"{tuple(SAMPLER_MODELS)} (or \"all\")"
            )
        names = [m for m in MODEL_DIRS if any(m in SAMPLER_MODELS[s] for s in samplers)]
    return SamplerParams(**{
        name: load_model(model_dir(run_dir, name), example_scene) for name in names
    })


def save_model_dir(save: Callable[[Path], Any], directory: str | Path) -> Path:
    """Write a model folder atomically: `save(tmp)` (e.g. `lambda d: save_vae(model, d)`)
    fills a temporary sibling that then replaces `directory` (`paths.atomic_replace_dir`)."""
    return atomic_replace_dir(save, directory)


def vae_model_folder(path: str | Path) -> Path:
    """The model folder of a sigma-VAE training run folder (`RUN/model`) or of a model
    folder itself."""
    path = Path(path)
    return path / "model" if (path / "model" / "vae_config.json").is_file() else path


def flow_model_folder(path: str | Path) -> Path:
    """The model folder of a flow training run folder (`RUN/model`) or of a model folder
    itself."""
    path = Path(path)
    return path / "model" if (path / "model").is_dir() else path


def load_vae_checkpoint(path: str | Path) -> vae_lib.VAEModel:
    """A sigma-VAE from a VAE training run folder (`RUN/model`) or a model folder itself."""
    return vae_lib.load_vae(vae_model_folder(path))


def load_flow_checkpoint(
    path: str | Path, example_scene: Scene | Observation | None = None
) -> flow_lib.ConditionalFlowModel:
    """A flow model from a flow training run folder (`RUN/model`) or a model folder itself
    (`example_scene` only for folders without stored input sizes)."""
    return flow_lib.load_flow_model(flow_model_folder(path), example_scene)


def load_model(directory: str | Path, example_scene: Scene | Observation | None = None) -> Any:
    """The model in `directory`: a sigma-VAE (`vae_config.json`, `load_vae`) or a flow
    model (`load_flow_model`; `example_scene` only for folders without stored input
    sizes), every failure as a `ModelFileError` naming the folder's file."""
    directory = Path(directory)
    vae = (directory / "vae_config.json").is_file() or (
        not (directory / "flow_config.json").is_file() and directory.parent.name == "vae"
    )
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
    example_scene: Scene | Observation | None = None,
    *,
    key: jax.Array,
    latent_dim: int = 5,
    flow_config: dict | None = None,
    vae_config: vae_lib.VAEConfig | None = None,
    sizes: ObservationSizes | None = None,
) -> SamplerParams:
    """Randomly initialised weights of every sampler (for latency benchmarks and tests).

    A random network costs the same FLOPs as a trained one. The VAE gets identity
    normalisation statistics; `flow_config` overrides `models.flow_setup.FlowArchitecture`
    fields (the architecture fields of the trainer's `FlowTrainConfig`; `accel_offset` goes
    to FlowPlan only); `vae_config` is the
    sigma-VAE's config (default `VAEConfig(latent_dim=latent_dim)`; its horizon and history
    are set to the observation's, and its `latent_dim` wins over `latent_dim`). The
    observation sizes come from `example_scene` (one unbatched Scene or Observation) or `sizes`
    (default `ObservationSizes()`) and are stored with the flow models.
    """
    if example_scene is not None:
        sizes = ObservationSizes.of(example_scene)
    sizes = ObservationSizes() if sizes is None else sizes
    example = sizes.zeros()
    k_vae, k_fp, k_naf, k_il = jax.random.split(key, 4)
    if vae_config is None:
        vae_config = vae_lib.VAEConfig(latent_dim=latent_dim)
    vae_cfg = dataclasses.replace(vae_config, horizon=sizes.horizon_steps,
                                  history=sizes.history_steps)
    norm = vae_lib.Normalizer(
        x_mean=np.zeros(2, np.float32),
        x_std=np.ones(2, np.float32),
        c_mean=np.zeros(vae_cfg.context_channels, np.float32),
        c_std=np.ones(vae_cfg.context_channels, np.float32),
    )
    vae = vae_lib.init_vae(vae_cfg, norm, key=k_vae)
    models = {}
    for variant, k in (("flowplan", k_fp), ("naf", k_naf), ("il", k_il)):
        overrides = dict(flow_config or {})
        if variant != "flowplan":  # the acceleration offset is FlowPlan's alone
            overrides.pop("accel_offset", None)
        arch = FlowArchitecture.from_overrides(variant, overrides)
        dim = flow_dim(variant, vae, sizes.horizon_steps, arch.accel_offset)
        models[variant] = build_model(init_params(arch, dim, example, key=k), arch, dim, sizes)
    return SamplerParams(vae=vae, **models)
