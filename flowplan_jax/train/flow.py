"""Train the scene-conditioned flow samplers (paper "Sampling Policy", "Imitation Learning
Architecture"), and evaluate every sampler by best-of-N planner cost.

    python -m flowplan_jax.train.flow --data DIR --vae-checkpoint DIR --variant flowplan --out DIR
    python -m flowplan_jax.train.flow --data DIR --variant naf --out DIR
    python -m flowplan_jax.train.flow --data DIR --vae-checkpoint DIR --variant il --out DIR
    python -m flowplan_jax.train.flow --data DIR --vae-checkpoint DIR --eval \\
        --flowplan RUN --naf RUN --il RUN [--eval-scenes 500]

Variants (one code path; the sampling and decoding are `samplers.learned.latent_ops`, the
same functions the planner calls):

- "flowplan": z0 ~ N(0, I) -> flow(z0; c) = zN in the sigma-VAE latent (D = 5), decoded by
  the FROZEN VAE decoder, rolled out from the scene's current state with the bicycle and
  costed by the planner cost C. Reverse KL to the Boltzmann density exp(-C / temperature):

      loss = mean_{scenes, L samples} [ C(decode(zN)) / temperature + log q(zN | c)
                                        + boundary_weight * sum_d relu(|zN_d| - boundary)^2 ]

  The partition function does not depend on the parameters and is dropped (paper eq.
  "prob_density_matching_loss"); `diagnostics` estimates it. The soft boundary penalty
  keeps zN inside the region the decoder was trained on (|z| <= 3 holds 99.7 % of the VAE
  prior per coordinate); without it the target is improper wherever the decoder saturates.
  `temperature_mode` says what C / temperature means (`normalised_energy`): "fixed":
  `temperature` in cost units (1 cost unit = 1 m of progress, see `costs.CostConfig`), so
  the cost spread of a scene (tens of units between candidates) dwarfs the entropy term (a
  few nats) and reverse KL acts as an optimiser; "prior_iqr" / "prior_std" (default
  "prior_iqr"): the energy is (C - median) / (temperature * spread) with the median and the
  spread (IQR or std, floored at `min_cost_spread`) of the costs of `temperature_samples`
  decoded N(0, I) samples of the same scene, under stop_gradient: scene-independent, and
  invariant to shifting or scaling a scene's cost; at temperature 1 a plan one prior-IQR
  worse is e times less likely.
- "naf": the same with the flow directly over the 2T = 40 control dimensions, decoded by
  the tanh squash into the control bounds (`learned.controls_from_unbounded`); the boundary
  penalty keeps the flow off tanh saturation (where the cost is flat and the target
  improper).
- "il": the flow trained by maximum likelihood on the VAE encoder's mean latent of the
  expert controls, in the data -> base ("maf") direction, one parallel pass:
  loss = -mean log q(z_expert | c); sampled through the bisection inverse.
- "vae": decoded N(0, I) samples; nothing to train.

Logs per epoch (train_* from the steps, val_* on up to `eval_scenes` val scenes with
`eval_samples` samples each, fixed noise): loss, mean sample cost, best-of-L cost, entropy
estimate (-mean log q), boundary penalty (and nll for "il"); for the reverse-KL variants
also val_objective (the loss on val), val_reverse_kl, val_ess (self-normalised, from the
flow's samples), val_reverse_kl_ref, val_mass (against a log Z of the val scenes estimated
once before training from `reference_samples` N(0, I) samples, independent of the flow;
see `diagnostics`). Training stops at `epochs`, or earlier on a plateau
(`plateau_patience` > 0, `plateau_reached` on val_objective for the reverse-KL variants,
val_nll for "il"). A step with a NaN / inf loss or gradient
is skipped and counted; more than 1 % of steps fails the run with the step index
(`train.common`). An npz checkpoint every epoch (`train.checkpointing`), `--no-resume` to
start over; the final model is saved to `OUT/model` (`models.flow.save_flow_model`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax import provenance as prov
from flowplan_jax.candidates import (
    TEMPERATURE_MODES,
    VARIANTS,
    boundary_penalty,
    normalised_energy,
    sample_candidates,
    scene_costs,
)
from flowplan_jax.checkpoints import (
    load_flow_checkpoint,
    load_vae_checkpoint,
    vae_model_folder,
)
from flowplan_jax.costs import DRIVING_COST, PAPER_COST, CostConfig, batched_planner_cost
from flowplan_jax.data.dataset import load_cli_dataset
from flowplan_jax.diagnostics import (
    effective_sample_size,
    log_partition,
    partition_diagnostics,
    reference_diagnostics,
    reverse_kl,
)
from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.metrics import best_of_n_curve
from flowplan_jax.models import flow as flow_lib
from flowplan_jax.models import vae as vae_lib
from flowplan_jax.models.flow_setup import (
    FLOW_VARIANTS,
    FlowArchitecture,
    build_model,
    flow_dim,
    init_params,
)
from flowplan_jax.models.inputs import ObservationSizes
from flowplan_jax.paths import atomic_replace_dir, atomic_write_json
from flowplan_jax.samplers import learned
from flowplan_jax.train.common import (
    LoopConfig,
    OptimizerConfig,
    batched_apply,
    create_train_state,
    fit,
    make_mesh,
    make_optimizer,
    make_train_step,
)
from flowplan_jax.types import Scene

__all__ = [
    "BEST_OF_NS",
    "TRAINABLE",
    "VARIANTS",
    "FlowTrainConfig",
    "build_model",
    "evaluate_best_of_n",
    "flow_loss",
    "init_params",
    "load_vae_checkpoint",
    "main",
    "normalised_energy",
    "plateau_reached",
    "reverse_kl_objective",
    "sample_candidates",
    "scene_costs",
    "train_flow",
]

TRAINABLE = FLOW_VARIANTS
BEST_OF_NS = (1, 4, 16, 64, 256)
# `--cost NAME`: the planner cost the reverse-KL variants are trained for (default the paper's).
COSTS = {"paper": PAPER_COST, "driving": DRIVING_COST}


@dataclasses.dataclass(frozen=True)
class FlowTrainConfig(FlowArchitecture):
    """Static settings of a flow training run.

    The architecture fields are those of `models.flow_setup.FlowArchitecture` (this class
    derives from it): flow (`models.flow.FlowConfig`) `num_layers`, `hidden` x
    `num_hidden_layers` (paper 3 x 256 ELU), `num_components` K, `context_dim` C; encoder
    (`models.encoder.EncoderConfig`) `encoder_hidden`, `actor_hidden`. Objective:
    `num_samples` L per scene, `temperature` and `temperature_mode` with
    `temperature_samples`, `min_cost_spread` (see `candidates.normalised_energy`),
    `boundary` and `boundary_weight` (soft penalty, see the module docstring).
    Optimisation: `epochs` (the most), `batch_size` (scenes), AdamW `learning_rate`,
    `weight_decay`, `warmup_epochs`, `end_lr_factor`, `clip_norm`; stop on a plateau of
    the val objective (`plateau_patience` epochs without a relative
    improvement of `plateau_min_rel`; 0 = run all `epochs`). Validation: `eval_scenes`,
    `eval_samples`, `reference_samples` (prior samples per val scene for the reference
    log Z; 0 = none).
    """

    num_samples: int = 16
    temperature: float = 1.0
    temperature_mode: str = "prior_iqr"
    temperature_samples: int = 16
    min_cost_spread: float = 0.1
    boundary: float = 3.0
    boundary_weight: float = 10.0
    epochs: int = 10
    batch_size: int = 32
    learning_rate: float = 3e-4
    weight_decay: float = 0.0
    warmup_epochs: float = 0.2
    end_lr_factor: float = 0.1
    clip_norm: float = 10.0
    seed: int = 0
    keep_checkpoints: int = 2
    progress: bool = True
    eval_scenes: int = 256
    eval_samples: int = 64
    reference_samples: int = 256
    plateau_patience: int = 2
    plateau_min_rel: float = 0.02
    bicycle: BicycleConfig = BicycleConfig()
    cost: CostConfig = CostConfig()

    def __post_init__(self) -> None:
        if self.variant not in TRAINABLE:
            raise ValueError(
                f"FlowTrainConfig.variant: must be one of {TRAINABLE} (\"vae\" has nothing to "
                f"train), got {self.variant!r}"
            )
        if not self.temperature > 0:
            raise ValueError(f"FlowTrainConfig.temperature: must be > 0, got {self.temperature}")
        if self.num_samples < 1 or self.eval_samples < 1:
            raise ValueError("FlowTrainConfig.num_samples and eval_samples must be >= 1")
        if self.temperature_mode not in TEMPERATURE_MODES:
            raise ValueError(f"FlowTrainConfig.temperature_mode: must be one of "
                             f"{TEMPERATURE_MODES}, got {self.temperature_mode!r}")
        if not self.min_cost_spread > 0:
            raise ValueError("FlowTrainConfig.min_cost_spread: must be > 0, got "
                             f"{self.min_cost_spread}")
        if self.temperature_mode != "fixed" and self.temperature_samples < 2:
            raise ValueError("FlowTrainConfig.temperature_samples must be >= 2 for a "
                             "normalised temperature_mode")
        if self.plateau_patience < 0 or self.reference_samples < 0:
            raise ValueError("FlowTrainConfig.plateau_patience, reference_samples must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _sampler_params(variant: str, model: Any, vae: Any) -> learned.SamplerParams:
    return learned.SamplerParams(vae=vae, **({variant: model} if variant != "vae" else {}))


def plateau_reached(values: list[float] | np.ndarray, patience: int,
                    min_rel: float) -> bool:
    """True when the last `patience` values (lower is better) improve on the best value
    before them by at most `min_rel` * |that best| (a relative plateau). Needs more than
    `patience` values; `patience` 0 never stops. Non-finite values count as no
    improvement."""
    v = np.asarray(values, np.float64)
    if patience <= 0 or v.size <= patience:
        return False
    v = np.where(np.isfinite(v), v, np.inf)
    before, recent = v[:-patience].min(), v[-patience:].min()
    if not np.isfinite(before):
        return not np.isfinite(recent)
    return bool(before - recent <= min_rel * max(abs(before), 1e-12))


def reverse_kl_objective(
    cost: jnp.ndarray, log_q: jnp.ndarray, z: jnp.ndarray, *, temperature: float,
    boundary: float, boundary_weight: float, energy: jnp.ndarray | None = None,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """The per-batch reverse-KL loss from L samples `z` `(L, D)` with costs `(L,)` and
    log-densities `(L,)`: mean(energy + log q + w * penalty) with energy = cost /
    temperature unless given (`normalised_energy`); plus metrics."""
    pen = boundary_penalty(z, boundary)
    e = cost / temperature if energy is None else energy
    loss = jnp.mean(e + log_q + boundary_weight * pen)
    return loss, {"mean_cost": jnp.mean(cost), "best_cost": jnp.min(cost),
                  "mean_energy": jnp.mean(e), "entropy": -jnp.mean(log_q),
                  "boundary": jnp.mean(pen)}


def _energy_prior(ops, scene: Scene, config: FlowTrainConfig, vae) -> learned.LatentOps:
    """The prior whose decoded samples set a scene's energy normalisation: the sigma-VAE
    prior whenever a VAE is given, so every variant targets the same exp(-E) of a scene.
    NAF's own "prior" (N(0, I) over 2T squashed controls) is no plan distribution: its
    cost spread is in the thousands, and normalising by it left NAF's target nearly flat
    (its paper-profile table cost was ~4000)."""
    if vae is None or config.variant == "vae":
        return ops
    return learned.latent_ops("vae", learned.SamplerParams(vae=vae), scene, config.bicycle)


def _scene_energy(ops, scene: Scene, cost: jnp.ndarray, key: jax.Array,
                  config: FlowTrainConfig) -> jnp.ndarray:
    """`normalised_energy` of one scene's costs, the prior costs from
    `config.temperature_samples` decoded N(0, I) samples (drawn with `key`) of `ops`: the
    sigma-VAE prior's wherever a VAE is given (see `flow_loss`)."""
    if config.temperature_mode == "fixed":
        return cost / config.temperature
    z0 = jax.random.normal(key, (config.temperature_samples, ops.dim), jnp.float32)
    c0, _ = scene_costs(ops.decode(z0), scene, config.bicycle, config.cost)
    return normalised_energy(cost, c0, config.temperature, config.temperature_mode,
                             config.min_cost_spread)


def flow_loss(
    params: dict, scenes: Scene, key: jax.Array, *, config: FlowTrainConfig, dim: int,
    vae: vae_lib.VAEModel | None,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """The training loss over a batch of scenes (leading axis B) and its metrics."""
    model = build_model(params, config, dim)
    sp = _sampler_params(config.variant, model, vae)
    n_scenes = scenes.actor_mask.shape[0]
    keys = jax.random.split(key, n_scenes)

    if config.variant == "il":
        def one_il(scene: Scene) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
            ctx = vae_lib.vae_context(scene)
            z_exp, _ = vae_lib.encode(vae, scene.expert_controls, ctx)
            z_exp = jax.lax.stop_gradient(z_exp)
            nll = -model.log_prob(z_exp, model.context(scene))
            return nll, {"nll": nll}

        losses, metrics = jax.vmap(one_il)(scenes)
        return jnp.mean(losses), jax.tree.map(jnp.mean, metrics)

    def one(scene: Scene, k: jax.Array) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
        ops = learned.latent_ops(config.variant, sp, scene, config.bicycle)
        k_q, k_e = (k, k) if config.temperature_mode == "fixed" else jax.random.split(k)
        z, log_q = ops.sample(k_q, config.num_samples)
        cost, _ = scene_costs(ops.decode(z), scene, config.bicycle, config.cost)
        energy = _scene_energy(_energy_prior(ops, scene, config, vae), scene, cost, k_e, config)
        return reverse_kl_objective(cost, log_q, z, temperature=config.temperature,
                                    boundary=config.boundary,
                                    boundary_weight=config.boundary_weight, energy=energy)

    losses, metrics = jax.vmap(one)(scenes, keys)
    return jnp.mean(losses), jax.tree.map(jnp.mean, metrics)


def _scenes_of(split: Any, name: str) -> Scene:
    scenes = getattr(split, "scenes", split)  # a data.scenes.SceneBatch or a batched Scene
    if not isinstance(scenes, Scene):
        raise ValueError(f"{name}: expected a SceneBatch or batched Scene, got {type(split)}")
    return jax.tree.map(np.asarray, scenes)


def _take(scenes: Scene, n: int) -> Scene:
    return jax.tree.map(lambda a: a[:n], scenes)


def _first(scenes: Scene) -> Scene:
    return jax.tree.map(lambda a: a[0], scenes)


def train_flow(
    dataset: Any,
    config: FlowTrainConfig,
    out_dir: str | Path,
    *,
    vae: vae_lib.VAEModel | None = None,
    resume: bool = True,
    mesh: Any = None,
    stop_after_epoch: int | None = None,
) -> tuple[flow_lib.ConditionalFlowModel, dict[str, list[Any]]]:
    """Train `config.variant` on `dataset.train`, validate on `dataset.val` every epoch.

    Returns (the model, also saved to `out_dir/model`; the per-epoch history).
    """
    out_dir = Path(out_dir)
    mesh = make_mesh() if mesh is None else mesh
    train = _scenes_of(dataset.train, "dataset.train")
    val = _take(_scenes_of(dataset.val, "dataset.val"), config.eval_scenes)
    horizon = train.expert_controls.shape[-2]
    dim = flow_dim(config.variant, vae, horizon, config.accel_offset)
    key_init, key_state = jax.random.split(jax.random.PRNGKey(config.seed))
    params0 = init_params(config, dim, _first(train), key=key_init)
    n = train.actor_mask.shape[0]
    steps_per_epoch = max(1, n // config.batch_size)
    optimizer = make_optimizer(OptimizerConfig(
        learning_rate=config.learning_rate, weight_decay=config.weight_decay,
        warmup_steps=int(config.warmup_epochs * steps_per_epoch),
        total_steps=config.epochs * steps_per_epoch, end_lr_factor=config.end_lr_factor,
        clip_norm=config.clip_norm,
    ))

    def loss_fn(params, model_state, batch, key):
        loss, metrics = flow_loss(params, batch, key, config=config, dim=dim, vae=vae)
        return loss, (model_state, {"loss": loss, **metrics})

    step = make_train_step(loss_fn, optimizer, mesh)
    state = create_train_state(params0, optimizer, key=key_state)
    n_val = int(val.actor_mask.shape[0])
    eval_data = {
        "scene": val,
        "key": np.asarray(jax.vmap(lambda i: jax.random.fold_in(
            jax.random.PRNGKey(config.seed + 1), i))(jnp.arange(n_val))),
    }
    if config.variant != "il" and config.reference_samples > 0:
        ref_fn = jax.jit(lambda b: _reference_log_z(b, config, dim, vae))
        eval_data["log_z_ref"] = batched_apply(ref_fn, eval_data, 64, mesh)
    eval_step = jax.jit(lambda p, b: _eval_batch(p, b, config, dim, vae))

    def eval_fn(st, epoch):
        out = batched_apply(lambda b: eval_step(st.params, b), eval_data, 64, mesh)
        return {k: float(np.mean(v)) for k, v in out.items()}

    loop = LoopConfig(epochs=config.epochs, batch_size=config.batch_size, seed=config.seed,
                      keep_checkpoints=config.keep_checkpoints, progress=config.progress)
    meta = {"trainer": "flow", "variant": config.variant, "dim": dim}
    desc = f"flow {config.variant}"
    last = config.epochs if stop_after_epoch is None else min(config.epochs, stop_after_epoch)
    monitor = "val_nll" if config.variant == "il" else "val_objective"
    plateau = False
    if config.plateau_patience <= 0:
        state, history = fit(state, step, train, loop, out_dir, mesh=mesh, eval_fn=eval_fn,
                             resume=resume, meta=meta, stop_after_epoch=last, desc=desc)
    else:  # one epoch per call (resumed from its checkpoint) until `last` or a plateau
        done, res = 0, resume
        while True:
            state, history = fit(state, step, train, loop, out_dir, mesh=mesh,
                                 eval_fn=eval_fn, resume=res, meta=meta,
                                 stop_after_epoch=min(last, done + 1), desc=desc)
            res = True
            now = len(history.get("epoch", []))
            plateau = plateau_reached(history.get(monitor, []), config.plateau_patience,
                                      config.plateau_min_rel)
            if plateau or now >= last or now <= done:
                break
            done = now
    sizes = ObservationSizes.of(_first(train))  # stored with the model: loading needs no scene
    model = jax.device_get(build_model(state.params, config, dim, sizes))
    if jax.process_index() == 0:  # several processes (flowplan_jax.distributed): one writer
        # The whole model folder at once: an interrupted save leaves the old folder or none.
        atomic_replace_dir(lambda d: flow_lib.save_flow_model(model, d), out_dir / "model")
        atomic_write_json(out_dir / "train_config.json", config.to_dict())
        atomic_write_json(out_dir / "stopping.json", {
            "epochs_run": len(history.get("epoch", [])), "max_epochs": config.epochs,
            "monitor": monitor, "stopped_on_plateau": bool(plateau),
            "plateau_patience": config.plateau_patience,
            "plateau_min_rel": config.plateau_min_rel})
    return model, history


def _val_energy(prior_ops, scene: Scene, cost: jnp.ndarray, z: jnp.ndarray, key: jax.Array,
                config: FlowTrainConfig) -> jnp.ndarray:
    """Energy of the full target at validation: `_scene_energy` (normalised by
    `prior_ops`, see `_energy_prior`) with the scene's fixed normalisation key, plus the
    boundary penalty."""
    e = _scene_energy(prior_ops, scene, cost, jax.random.fold_in(key, 1), config)
    return e + config.boundary_weight * boundary_penalty(z, config.boundary)


def _reference_log_z(batch: dict, config: FlowTrainConfig, dim: int, vae) -> jnp.ndarray:
    """Per val scene log Z of the target from `reference_samples` samples of the flow
    variable's N(0, I) (independent of the flow), `diagnostics.log_partition`."""
    def one(scene, key):
        if config.variant == "naf":  # N(0, I) over the 2T unbounded controls
            def decode(z):
                return learned.controls_from_unbounded(z, config.bicycle)
        else:  # the VAE prior (with FlowPlan's offset coordinate, if it has one)
            offset = config.accel_offset if dim > vae.config.latent_dim else 0.0
            decode = learned.flow_variable_decoder(vae, vae_lib.vae_context(scene),
                                                   config.bicycle, offset)
        ops = learned.LatentOps(dim, None, decode, flow_lib.standard_normal_log_prob)
        z0 = jax.random.normal(jax.random.fold_in(key, 2), (config.reference_samples, dim))
        c0, _ = scene_costs(ops.decode(z0), scene, config.bicycle, config.cost)
        e0 = _val_energy(_energy_prior(ops, scene, config, vae), scene, c0, z0, key, config)
        return log_partition(e0, flow_lib.standard_normal_log_prob(z0), 1.0)

    return jax.vmap(one)(batch["scene"], batch["key"])


def _eval_batch(params, batch, config, dim, vae):
    """Per-scene validation metrics with `eval_samples` samples (the scene's fixed key):
    mean / best cost, entropy, and for the reverse-KL variants objective, reverse_kl, ess
    (+ reverse_kl_ref, mass against `log_z_ref`); nll of the expert latent for "il"."""
    model = build_model(params, config, dim)
    sp = _sampler_params(config.variant, model, vae)
    log_z_ref = batch.get("log_z_ref")

    def one(scene, k, lz):
        ops = learned.latent_ops(config.variant, sp, scene, config.bicycle)
        z, log_q = ops.sample(k, config.eval_samples)
        cost, _ = scene_costs(ops.decode(z), scene, config.bicycle, config.cost)
        out = {"mean_cost": jnp.mean(cost), "best_cost": jnp.min(cost),
               "entropy": -jnp.mean(log_q)}
        if config.variant == "il":
            z_exp, _ = vae_lib.encode(vae, scene.expert_controls, vae_lib.vae_context(scene))
            out["nll"] = -model.log_prob(z_exp, model.context(scene))
            return out
        e = _val_energy(_energy_prior(ops, scene, config, vae), scene, cost, z, k, config)
        out.update(objective=jnp.mean(e + log_q), reverse_kl=reverse_kl(e, log_q, 1.0),
                   ess=effective_sample_size(e, log_q, 1.0))
        if lz is not None:
            ref = reference_diagnostics(e, log_q, lz, 1.0)
            out.update(reverse_kl_ref=ref["reverse_kl_ref"], mass=ref["mass"])
        return out

    if log_z_ref is None:
        return jax.vmap(lambda s, k: one(s, k, None))(batch["scene"], batch["key"])
    return jax.vmap(one)(batch["scene"], batch["key"], log_z_ref)


# ----------------------------------------------------------------------------- evaluation


def evaluate_best_of_n(
    samplers: dict[str, learned.SamplerParams | None],
    scenes: Scene,
    *,
    key: jax.Array,
    ns: tuple[int, ...] = BEST_OF_NS,
    bicycle: BicycleConfig = BicycleConfig(),
    cost: CostConfig = CostConfig(),
    temperature: float = 1.0,
    chunk: int = 8,
) -> tuple[dict[str, list[float]], dict[str, dict[str, float]]]:
    """Mean over `scenes` (batched) of the best-of-n planner cost, for each n in `ns`.

    `samplers` maps a name in VARIANTS (with its `SamplerParams`) or "frenet" (value None:
    `samplers.frenet.frenet_candidates`, random mode: polynomial samples re-rolled through
    the bicycle from their recovered controls, costed as re-rolled) to its params.
    Every sampler draws max(ns) candidates per scene; best-of-n is the minimum over the
    first n (`metrics.best_of_n_curve`).

    Returns ({name: [mean best-of-n for n in ns]}, {name: mean log Z_hat, reverse-KL and
    ESS of `diagnostics` at `temperature`, from the same samples; not for "frenet", which
    has no density}).
    """
    from flowplan_jax.samplers.frenet import FrenetConfig, frenet_candidates

    n_max = max(ns)
    num = scenes.actor_mask.shape[0]
    table: dict[str, list[float]] = {}
    diag: dict[str, dict[str, float]] = {}
    for name, sp in samplers.items():
        if name == "frenet":
            def one(scene, k):
                traj = frenet_candidates(scene, k, n_max, FrenetConfig(), bicycle).trajectories
                c = batched_planner_cost(traj, scene, cost)[0]
                return best_of_n_curve(c, ns), c, jnp.zeros_like(c)
        else:
            def one(scene, k, name=name, sp=sp):
                controls, log_q, _ = sample_candidates(name, sp, scene, key=k, n=n_max,
                                                       bicycle=bicycle)
                c = scene_costs(controls, scene, bicycle, cost)[0]
                return best_of_n_curve(c, ns), c, log_q

        fn = jax.jit(jax.vmap(one))
        curves, costs, log_qs = [], [], []
        for start in range(0, num, chunk):
            idx = np.minimum(np.arange(start, start + chunk), num - 1)
            batch = jax.tree.map(lambda a, idx=idx: a[idx], scenes)
            keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(idx))
            keep = min(chunk, num - start)
            cv, c, lq = (np.asarray(x)[:keep] for x in fn(batch, keys))
            curves.append(cv)
            costs.append(c)
            log_qs.append(lq)
        table[name] = np.concatenate(curves).mean(0).astype(float).tolist()
        if name != "frenet":
            d = partition_diagnostics(jnp.asarray(np.concatenate(costs)),
                                      jnp.asarray(np.concatenate(log_qs)), temperature)
            diag[name] = {k: v for k, v in d.items() if k.startswith("mean_")}
    return table, diag


def format_table(table: dict[str, list[float]], ns: tuple[int, ...] = BEST_OF_NS) -> str:
    """A plain-text table: one row per sampler, one column per n."""
    head = "sampler    " + "".join(f"{'N=' + str(n):>10}" for n in ns)
    rows = [head] + [f"{name:<11}" + "".join(f"{v:>10.3f}" for v in vals)
                     for name, vals in table.items()]
    return "\n".join(rows)


# ----------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowplan_jax.train.flow", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="NGSIM CommonRoad folder (default: paths)")
    p.add_argument("--vae-checkpoint", default=None, help="sigma-VAE run or model folder")
    p.add_argument("--variant", default="flowplan", choices=TRAINABLE)
    p.add_argument("--out", default=None, help="run folder (training)")
    p.add_argument("--epochs", type=int, default=FlowTrainConfig.epochs)
    p.add_argument("--batch-size", type=int, default=FlowTrainConfig.batch_size)
    p.add_argument("--num-samples", type=int, default=FlowTrainConfig.num_samples)
    p.add_argument("--temperature", type=float, default=FlowTrainConfig.temperature)
    p.add_argument("--temperature-mode", default=FlowTrainConfig.temperature_mode,
                   choices=TEMPERATURE_MODES)
    p.add_argument("--accel-offset", type=float, default=FlowTrainConfig.accel_offset,
                   help="flowplan: m/s^2 per unit of an extra latent coordinate added to "
                        "every decoded acceleration (0 = none)")
    p.add_argument("--min-cost-spread", type=float, default=FlowTrainConfig.min_cost_spread,
                   help="floor of a scene's prior cost spread in the normalised energy "
                        "(cost units)")
    p.add_argument("--plateau-patience", type=int, default=FlowTrainConfig.plateau_patience,
                   help="stop after this many epochs without a relative improvement of "
                        "--plateau-min-rel of the val objective (0: run all --epochs)")
    p.add_argument("--plateau-min-rel", type=float, default=FlowTrainConfig.plateau_min_rel)
    p.add_argument("--train-eval-scenes", type=int, default=FlowTrainConfig.eval_scenes,
                   help="val scenes evaluated after every epoch")
    p.add_argument("--lr", type=float, default=FlowTrainConfig.learning_rate)
    p.add_argument("--hidden", type=int, default=FlowTrainConfig.hidden)
    p.add_argument("--num-layers", type=int, default=FlowTrainConfig.num_layers)
    p.add_argument("--num-components", type=int, default=FlowTrainConfig.num_components,
                   help="sigmoids K per deep sigmoidal flow layer")
    p.add_argument("--cost", default="paper", choices=tuple(COSTS),
                   help="planner cost the flow is trained for (and, with --eval, the cost "
                        "of the best-of-N table): the paper's (costs.PAPER_COST) or the "
                        "closed-loop driving cost (costs.DRIVING_COST); use the one the "
                        "planner that samples from the flow will plan with")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-files", type=int, default=None)
    p.add_argument("--synthetic", type=int, default=0, help="N synthetic train scenes instead")
    p.add_argument("--no-resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--eval", action="store_true", help="best-of-N table on the val split")
    p.add_argument("--flowplan", default=None, help="(eval) flowplan run folder")
    p.add_argument("--naf", default=None, help="(eval) naf run folder")
    p.add_argument("--il", default=None, help="(eval) il run folder")
    p.add_argument("--eval-scenes", type=int, default=256, help="(eval) first N val scenes")
    p.add_argument("--no-frenet", action="store_true", help="(eval) skip the Frenet row")
    args = p.parse_args(argv)

    dataset = load_cli_dataset(args.data, args.max_files, args.synthetic)
    vae = None if args.vae_checkpoint is None else load_vae_checkpoint(args.vae_checkpoint)
    if args.eval:
        return _main_eval(args, dataset, vae)
    if args.out is None:
        p.error("--out is required for training")
    cfg = FlowTrainConfig(variant=args.variant, epochs=args.epochs, batch_size=args.batch_size,
                          num_samples=args.num_samples, temperature=args.temperature,
                          temperature_mode=args.temperature_mode,
                          min_cost_spread=args.min_cost_spread,
                          accel_offset=args.accel_offset,
                          plateau_patience=args.plateau_patience,
                          plateau_min_rel=args.plateau_min_rel,
                          eval_scenes=args.train_eval_scenes, learning_rate=args.lr,
                          hidden=args.hidden,
                          num_layers=args.num_layers, num_components=args.num_components,
                          seed=args.seed, cost=COSTS[args.cost],
                          progress=not args.no_progress)
    t0 = time.perf_counter()
    _, history = train_flow(dataset, cfg, args.out, vae=vae, resume=not args.no_resume)
    wall = time.perf_counter() - t0
    # The same record `experiments.run` writes: config hash, the VAE's model hash upstream.
    vae_model = None if args.vae_checkpoint is None else vae_model_folder(args.vae_checkpoint)
    if Path(args.out, "model").is_dir():
        prov.write(Path(args.out, "model"), args.variant, prov.config_hash(cfg),
                   None if vae_model is None else prov.model_hash(vae_model),
                   getattr(dataset, "data_hash", None))
    summary = {"variant": args.variant, "wall_time_s": round(wall, 1),
               "train_time_s_total": float(np.sum(history.get("train_time_s", [0.0]))),
               "num_train": int(np.shape(_scenes_of(dataset.train, "train").actor_mask)[0]),
               **{k: v[-1] for k, v in history.items() if k.startswith(("train_", "val_"))}}
    Path(args.out, "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    return 0


def _main_eval(args: argparse.Namespace, dataset: Any, vae: Any) -> int:
    val = _take(_scenes_of(dataset.val, "dataset.val"), args.eval_scenes)
    example = _first(val)
    samplers: dict[str, Any] = {}
    models = {}
    for name in ("flowplan", "naf", "il"):
        run = getattr(args, name)
        if run is not None:
            models[name] = load_flow_checkpoint(run, example)
    if "flowplan" in models:
        samplers["flowplan"] = learned.SamplerParams(vae=vae, flowplan=models["flowplan"])
    if vae is not None:
        samplers["vae"] = learned.SamplerParams(vae=vae)
    if "naf" in models:
        samplers["naf"] = learned.SamplerParams(naf=models["naf"])
    if "il" in models:
        samplers["il"] = learned.SamplerParams(vae=vae, il=models["il"])
    if not args.no_frenet:
        samplers["frenet"] = None
    t0 = time.perf_counter()
    table, diag = evaluate_best_of_n(samplers, val, key=jax.random.PRNGKey(args.seed + 7),
                                     temperature=args.temperature, cost=COSTS[args.cost])
    print(f"mean best-of-N planner cost ({args.cost}) on {val.actor_mask.shape[0]} val scenes "
          f"({time.perf_counter() - t0:.0f} s)")
    print(format_table(table))
    print(f"partition-function diagnostics (temperature {args.temperature}, n = "
          f"{max(BEST_OF_NS)}): " + json.dumps(diag))
    print(json.dumps({"cost": args.cost, "ns": list(BEST_OF_NS),
                      "num_scenes": int(val.actor_mask.shape[0]),
                      "table": table, "diagnostics": diag}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
